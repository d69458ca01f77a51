"""Scale-out on a CPU: torchrun with 2 gloo processes trains as one process does, only rank 0 writes, resume works
with the same or another number of ranks, and --amp bf16 and --compile run."""
import os
import shutil
import subprocess
import sys

import pytest
import torch

from conftest import REPO, assert_same_weights, only_run_dir, run_inline

SCRIPT = REPO / "dit1dlnet_pusht.py"
# A tiny DiT1dLnet (d/8 = 8 channels in 4 GroupNorm groups: no bias sits alone in its group, where its gradient
# would be exactly zero and Adam would move it on rounding noise alone) with a learning rate large enough that the
# weights move: 4 Adam steps at 1e-2 move them by up to about 0.04.
FLAGS = ["--batch-size", "8", "--total-steps", "4", "--eval-every", "2", "--eval-episodes", "1", "--num-envs", "1",
         "--max-episode-steps", "8", "--num-threads", "1", "--log-every", "1", "--d-model", "64", "--n-heads", "4",
         "--n-dit-blocks", "1", "--n-res-blocks", "1", "--n-groups", "4", "--learning-rate", "1e-2",
         "--lr-warmup-steps", "0", "--save-model", "--seed", "3"]
# N ranks sum their slices' gradients in another order than one process does, so the weights agree up to float32
# rounding that Adam's normalisation carries into each update: measured at most 2e-5 here, 2000 times below how far
# the weights move. A run whose ranks drew their own batches, or trained on the same half twice, differs by about
# the movement itself.
TOLERANCE = 1e-3


def torchrun(args: list, cwd, nproc: int = 2, timeout: int = 300) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(nproc), "--master-port",
           str(29500 + os.getpid() % 1000), str(SCRIPT), *map(str, args)]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"})


def python(args: list, cwd) -> subprocess.CompletedProcess:
    """A plain run (one process, no torchrun), in this process (conftest.run_inline)."""
    return run_inline(SCRIPT.stem, args, cwd, tiny=False)


def with_flags(flags: list, **changes) -> list:
    """flags with some values replaced, e.g. with_flags(FLAGS, total_steps=1)."""
    flags = list(flags)
    for name, value in changes.items():
        flags[flags.index("--" + name.replace("_", "-")) + 1] = str(value)
    return flags


def checkpoint(folder):
    return torch.load(only_run_dir(folder) / "checkpoint.pt", weights_only=False)


def max_difference(a: dict, b: dict) -> float:
    return max((a[k] - b[k]).abs().max().item() for k in a)


@pytest.fixture(scope="module")
def runs(small_zarr, tmp_path_factory):
    """The same tiny run in one process and on two ranks, and the initial weights (a 1-step run at learning rate
    0: AdamW then changes nothing)."""
    folders = {name: tmp_path_factory.mktemp(name) for name in ("one", "two", "init")}
    flags = FLAGS + ["--dataset-path", small_zarr, "--keep-checkpoints"]
    one = python(flags, folders["one"])
    two = torchrun(flags, folders["two"])
    init = python(with_flags(flags, total_steps=1, eval_every=1, learning_rate=0), folders["init"])
    for proc in (one, two, init):
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return folders, one, two


def test_two_ranks_train_as_one_process_and_only_rank_0_writes(runs):
    folders, one, two = runs
    assert "2 ranks" in two.stdout and two.stdout.count("summary: LAST") == 1  # rank 0 prints, once
    run_dir = only_run_dir(folders["two"])  # one run folder, written by rank 0 alone: one TensorBoard file
    names = sorted(p.name for p in run_dir.iterdir())
    assert names[:4] == ["checkpoint.pt", "checkpoint_2.pt", "checkpoint_4.pt", "eval.json"] and len(names) == 5
    assert names[4].startswith("events.out.tfevents.")
    a, b, start = checkpoint(folders["one"]), checkpoint(folders["two"]), checkpoint(folders["init"])
    moved = max_difference(a["model"], start["model"])
    assert moved > 0.02, moved  # the comparison means something: the weights did move
    assert max_difference(a["model"], b["model"]) < TOLERANCE
    assert max_difference(a["ema"], b["ema"]) < TOLERANCE
    assert torch.equal(a["rng"]["generator"], b["rng"]["generator"])  # the same global draws, in the same order


def test_resume_under_torchrun_with_the_same_and_another_number_of_ranks(runs, small_zarr, tmp_path):
    folders, _, _ = runs
    uninterrupted = checkpoint(folders["two"])
    for nproc in (2, 1):
        home = tmp_path / f"resume_{nproc}"
        shutil.copytree(folders["two"], home)
        run_dir = only_run_dir(home)
        middle = home / "interrupted_at_2.pt"
        shutil.copyfile(run_dir / "checkpoint_2.pt", middle)
        flags = FLAGS + ["--dataset-path", small_zarr, "--resume", middle]
        proc = torchrun(flags, home) if nproc == 2 else python(flags, home)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "resumed" in proc.stdout
        resumed = torch.load(run_dir / "checkpoint.pt", weights_only=False)
        assert resumed["step"] == 4
        if nproc == 2:  # the same ranks repeat the same sums: bit-identical
            assert_same_weights(uninterrupted, resumed)
        else:
            assert max_difference(uninterrupted["model"], resumed["model"]) < TOLERANCE


def test_a_batch_that_does_not_split_and_eval_only_are_refused_under_torchrun(small_zarr, tmp_path):
    proc = torchrun(FLAGS + ["--dataset-path", small_zarr, "--batch-size", "7"], tmp_path)
    assert proc.returncode != 0
    assert proc.stderr.count("error: --batch-size 7 does not split into 2 equal slices") == 1  # rank 0 says it
    proc = torchrun(["--eval-only", "--checkpoint", SCRIPT], tmp_path)
    assert proc.returncode != 0 and "error: --eval-only runs in one process" in proc.stderr
    assert not (tmp_path / "runs").exists()


def test_amp_bf16_and_compile_run_on_a_cpu(runs, small_zarr, tmp_path):
    folders, _, _ = runs
    fp32 = checkpoint(folders["one"])
    results = {}
    for name, extra in (("bf16", ["--amp", "bf16"]), ("compiled", ["--compile", "--compile-backend", "aot_eager"])):
        home = tmp_path / name
        home.mkdir()
        proc = python(FLAGS + ["--dataset-path", small_zarr, *extra], home)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        results[name] = checkpoint(home)
    assert results["bf16"]["args"]["amp"] == "bf16" and results["compiled"]["args"]["compile"] is True
    # bf16 autocast changes the arithmetic (so it is on), but trains the same network to nearby weights
    difference = max_difference(fp32["model"], results["bf16"]["model"])
    assert 1e-5 < difference < 0.05, difference
    # compiling changes how, not what, is computed
    assert max_difference(fp32["model"], results["compiled"]["model"]) < 1e-4
