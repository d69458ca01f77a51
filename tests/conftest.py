"""Shared helpers: the real Push-T data when ../shared/data has it, a small generated replay buffer otherwise, and
two generated robomimic Lift demos."""
import importlib.util
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

# In-process tests train and sample tiny networks: one torch thread, as the subprocess runs get with --num-threads 1.
# With two OpenMP threads, every parallel region waits for both to be scheduled at once, and beside a training run
# on a 2-core machine the UNet's learning test slowed from seconds to about 48 s per step (libgomp's barrier in
# oneDNN's convolution backward).
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]

# pytest.ini runs the files in two worker processes, handing out whole files in collection order: the longest go first
# (by their share of a one-process run), so that the two workers end together.
LONGEST_FIRST = ("test_kitchen.py", "test_robomimic.py", "test_gpu_check.py", "test_paper_grid.py",
                 "test_robomimic_generator.py",
                 "test_benchmarks.py", "test_runs.py", "test_learning.py", "test_robomimic_conversion.py")


def pytest_collection_modifyitems(config, items):
    if "PYTEST_XDIST_WORKER" not in os.environ:  # one process (-o addopts=, as mutation_check.py): as given
        return
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its own order


REAL_PUSHT = next((p for p in (REPO / "data" / "pusht" / "pusht_cchi_v7_replay.zarr",
                               REPO.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr") if p.exists()),
                  None)
needs_real_pusht = pytest.mark.skipif(REAL_PUSHT is None,
                                      reason="needs the real Push-T dataset in data/ or ../shared/data")

SCRIPTS = ("dit1dlnet_pusht", "diffusion_policy_unet", "diffusion_bc")

# Tiny flags shared by every subprocess run: 4 steps, 2 short evaluation episodes...
TINY = ["--batch-size", "8", "--total-steps", "4", "--eval-every", "2", "--eval-episodes", "2", "--num-envs", "2",
        "--max-episode-steps", "16", "--num-threads", "1", "--log-every", "1"]
# ...and each network at a tiny width.
NET_TINY = {
    "dit1dlnet_pusht": ["--d-model", "32", "--n-heads", "4", "--n-dit-blocks", "1", "--n-res-blocks", "1",
                        "--n-groups", "4"],
    "diffusion_policy_unet": ["--down-dims", "16", "32", "64", "--step-embed-dim", "32", "--obs-embed-dim", "32",
                              "--n-groups", "4"],
    "diffusion_bc": ["--embed-dim", "16", "--hidden-dim", "32", "--diffusion-steps", "5", "--extra-sample-steps",
                     "2"],
    "bc_rnn": ["--rnn-hidden-dim", "16"],
}


def load_script(name: str, path=None):
    """Import a top-level script (or the file at `path`) as a module; its main code sits behind
    `if __name__ == "__main__"`."""
    spec = importlib.util.spec_from_file_location(name, path or REPO / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_script(name: str, args: list, cwd, tiny: bool = True, timeout: int = 300,
               script_dir=REPO) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(Path(script_dir) / f"{name}.py"), *((TINY + NET_TINY[name]) if tiny else []),
           *map(str, args)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def run_inline(name: str, args: list, cwd, tiny: bool = True, script_dir=REPO,
               env: dict = None) -> subprocess.CompletedProcess:
    """run_script's twin inside this process, for the runs that need no process of their own (bad input, short
    Push-T runs whose facts are checked on their files): `python script.py args` from `cwd` with `env` added to
    os.environ, run as __main__, with the exit status, stdout and stderr it would have as a subprocess (an uncaught
    exception exits 1 with its traceback on stderr, as Python's own handler prints it). It saves 3-5 s of imports
    per run. The RNG states, the environment, the working directory and sys.argv are put back afterwards, and the
    TensorBoard writers a failed run left open are closed in its folder (as a process's exit would), so a run leaves
    no trace on the tests after it."""
    import contextlib
    import io
    import random
    import runpy
    import traceback

    import torch.utils.tensorboard as tensorboard

    opened = []

    class SummaryWriter(tensorboard.SummaryWriter):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            opened.append(self)

    path = Path(script_dir) / f"{name}.py"
    argv = [str(path), *((TINY + NET_TINY[name]) if tiny else []), *map(str, args)]
    out, err = io.StringIO(), io.StringIO()
    saved = (sys.argv, os.getcwd(), random.getstate(), np.random.get_state(), torch.get_rng_state(),
             torch.get_num_threads(), torch.backends.cudnn.deterministic, dict(os.environ),
             {signum: signal.getsignal(signum) for signum in (signal.SIGTERM, signal.SIGUSR1)},
             (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32))
    code = 0
    try:
        tensorboard.SummaryWriter = SummaryWriter  # what the script imports
        sys.argv = argv
        os.environ.update({k: str(v) for k, v in (env or {}).items()})
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(str(path), run_name="__main__")
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
                if exc.code is not None and not isinstance(exc.code, int):
                    print(exc.code, file=sys.stderr)
            except BaseException:  # noqa: BLE001  (what Python prints for an uncaught exception)
                traceback.print_exc()
                code = 1
    finally:
        for writer in opened:
            writer.close()
        tensorboard.SummaryWriter = SummaryWriter.__mro__[1]
        sys.argv = saved[0]
        os.chdir(saved[1])
        random.setstate(saved[2])
        np.random.set_state(saved[3])
        torch.set_rng_state(saved[4])
        torch.set_num_threads(saved[5])
        torch.backends.cudnn.deterministic = saved[6]
        os.environ.clear()
        os.environ.update(saved[7])
        for signum, handler in saved[8].items():  # the script's SIGTERM/SIGUSR1 handlers
            signal.signal(signum, handler)
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved[9]
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def make_importable(monkeypatch, name: str, module):
    """Let `module` be imported by `name` (for this test): env workers are started by reference to its env_worker."""
    monkeypatch.syspath_prepend(str(REPO))
    monkeypatch.setitem(sys.modules, name, module)
    return module


def assert_same_pusht_scores(a: list, b: list):
    """Two Push-T runs of the same policy from the same states scored the same episodes: equal to 1e-12, not bit for
    bit. gym-pusht's coverage builds the T from `block.shapes`, a Python set of pymunk shapes whose iteration order
    follows their memory addresses, and the intersection area sums the two bars in that order; so the same pose can
    score one ulp apart in two processes (after `reset_to_state` [100, 100, 260.66357758, 272.9496561, 0.27410391]:
    0.36657341989136355 or 0.3665734198913636). A change in the actions moves a score far more than 1e-12."""
    assert len(a) == len(b) and a == pytest.approx(b, rel=0, abs=1e-12), (a, b)


def only_run_dir(cwd) -> Path:
    """The one run folder that a command made under cwd/runs."""
    runs = sorted(Path(cwd, "runs").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


def assert_clean_error(proc: subprocess.CompletedProcess, *fragments: str):
    """A bad input ends with a non-zero exit and one 'error:' line naming the problem, with no traceback."""
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


def content_sha256(arrays) -> str:
    """The documented content hash of a run's data, written out here with hashlib: for each array in order, its
    numpy dtype string, a space, its shape tuple, a NUL byte, then its C-order bytes."""
    import hashlib

    digest = hashlib.sha256()
    for a in arrays:
        a = np.asarray(a)
        digest.update(f"{a.dtype.str} {tuple(a.shape)}".encode() + b"\0" + a.tobytes(order="C"))
    return digest.hexdigest()


def assert_same_weights(expected: dict, actual: dict):
    """Two checkpoints hold bit-identical model and EMA weights (what an uninterrupted and a resumed run must share)."""
    import torch

    for part in ("model", "ema"):
        assert expected[part].keys() == actual[part].keys(), part
        for name, tensor in expected[part].items():
            assert torch.equal(tensor, actual[part][name]), (part, name)


def write_pusht_zarr(path, state, action, keypoint, episode_ends, chunk_rows=64):
    """Write a replay buffer in the layout of pusht_cchi_v7_replay.zarr (zarr v2, data/ and meta/)."""
    import zarr

    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for key, value in (("data/state", state), ("data/action", action), ("data/keypoint", keypoint),
                       ("data/n_contacts", np.zeros((len(state), 1), np.float32))):
        array = root.create_array(key, shape=value.shape, chunks=(chunk_rows, *value.shape[1:]), dtype="f4")
        array[:] = value
    ends = root.create_array("meta/episode_ends", shape=(len(episode_ends),), chunks=(len(episode_ends),), dtype="i8")
    ends[:] = episode_ends


def generate_pusht_fixture(path, num_episodes: int = 6, length: int = 40, seed: int = 0):
    """Roll gym-pusht with a scripted agent that sweeps towards the block, recording what the dataset records."""
    import gymnasium as gym

    pusht = load_script("dit1dlnet_pusht")
    rng = np.random.default_rng(seed)
    states, actions = [], []
    env = gym.make("gym_pusht/PushT-v0", obs_type="state").unwrapped
    for episode in range(num_episodes):
        state, _ = env.reset(seed=seed + episode)
        for _ in range(length):
            target = state[2:4] + rng.normal(0, 30, size=2)
            action = np.clip(target, 0, 512).astype(np.float32)
            states.append(state.astype(np.float32))
            actions.append(action)
            state, *_ = env.step(action)
    env.close()
    state = np.stack(states)
    keypoint = pusht.block_keypoints(state[:, 2:5].astype(np.float64)).astype(np.float32)
    ends = np.arange(1, num_episodes + 1) * length
    write_pusht_zarr(path, state, np.stack(actions), keypoint, ends)


@pytest.fixture(scope="session")
def pusht_zarr(tmp_path_factory):
    """The real dataset when present; otherwise a small generated one with the same layout."""
    if REAL_PUSHT is not None:
        return str(REAL_PUSHT)
    path = tmp_path_factory.mktemp("fixture") / "pusht_fixture.zarr"
    generate_pusht_fixture(path)
    return str(path)


@pytest.fixture(scope="session")
def small_zarr(tmp_path_factory):
    """Always the small generated replay buffer: tests that damage a dataset copy this one."""
    path = tmp_path_factory.mktemp("small") / "pusht_small.zarr"
    generate_pusht_fixture(path, num_episodes=4, length=30)
    return str(path)


@pytest.fixture(scope="session")
def pusht():
    return load_script("dit1dlnet_pusht")


@pytest.fixture(scope="session")
def lift_hdf5(tmp_path_factory) -> Path:
    """Two scripted Lift demos in the robomimic layout, with actions_abs (scripts/generate_robomimic_demos.py)."""
    path = tmp_path_factory.mktemp("robomimic") / "low_dim_v15.hdf5"
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "generate_robomimic_demos.py"), "--task", "lift",
                           "--num-demos", "2", "--out", str(path)], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return path
