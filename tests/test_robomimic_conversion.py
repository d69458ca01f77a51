"""scripts/convert_robomimic_to_absolute.py: its delta-to-absolute conversion against robosuite's own delta
controller and against the absolute actions the generator recorded (which then replay to success), and its command
line: in place, --output, --overwrite and one clean line for bad input."""
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import robosuite
from scipy.spatial.transform import Rotation

from conftest import REPO, assert_clean_error, load_script, run_inline
from test_robomimic import reset_to_demo

TOOL = REPO / "scripts" / "convert_robomimic_to_absolute.py"


@pytest.fixture(scope="module")
def tool():
    return load_script(TOOL.stem, TOOL)


@pytest.fixture(scope="module")
def rm():
    return load_script("dit1dlnet_robomimic")


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def run_here(*args) -> subprocess.CompletedProcess:
    """The tool in this process (conftest.run_inline): it saves the seconds of torch's import in each run."""
    return run_inline(TOOL.stem, list(args), cwd=REPO, tiny=False, script_dir=TOOL.parent)


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def matrices(rotvecs: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3). Rotations are compared as matrices: the axis-angle of the same rotation flips sign where
    the angle wraps at pi, and a gripper pointing down sits near there."""
    return Rotation.from_rotvec(rotvecs).as_matrix()


def delta_only_copy(src: Path, dst: Path, damage=None) -> Path:
    """A copy like robomimic's own files: delta `actions` and `states`, no actions_abs; then `damage` applied."""
    shutil.copyfile(src, dst)
    with h5py.File(dst, "a") as f:
        for name in [k for k in f["data"] if k.startswith("demo_")]:
            del f[f"data/{name}/actions_abs"]
        if damage is not None:
            damage(f)
    return dst


def test_conversion_matches_robosuites_delta_controller(tool):
    """delta_to_absolute gives the world-frame goal that robosuite's default controller (OSC_POSE, delta, base frame,
    with which robomimic recorded its datasets) sets from the same state and delta action: on Lift, and on
    TwoArmTransport, whose robot bases are turned by +-90 degrees. The deltas go beyond +-1 to cover clipping."""
    from robosuite.controllers import load_composite_controller_config

    for env_name, robots in (("Lift", "Panda"), ("TwoArmTransport", ["Panda", "Panda"])):
        kwargs = dict(robots=robots, has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                      ignore_done=True)
        delta_config = load_composite_controller_config(controller="BASIC", robot="Panda")  # robosuite's default
        delta_env = robosuite.make(env_name, **kwargs, controller_configs=delta_config)
        abs_env = tool.make_env({"env_name": env_name, "type": 1, "env_kwargs": kwargs})
        rng = np.random.default_rng(0)
        try:
            states = []
            delta_env.reset()  # one reset: TwoArmTransport's takes seconds
            for _ in range(3):
                for _ in range(3):  # move on to another pose
                    delta_env.step(rng.uniform(-1, 1, size=delta_env.action_dim))
                states.append(delta_env.sim.get_state().flatten())
            states = np.stack(states)  # (3, S)
            deltas = rng.uniform(-1.5, 1.5, size=(len(states), 7 * len(delta_env.robots)))
            ours = tool.delta_to_absolute(abs_env, states, deltas)  # (3, 7R)
            assert ours.shape == deltas.shape
            for t, state in enumerate(states):
                delta_env.sim.set_state_from_flattened(state)
                delta_env.sim.forward()
                for r, robot in enumerate(delta_env.robots):
                    controller = robot.part_controllers["right"]
                    controller.update(force=True)
                    controller.reset_goal()
                    controller.set_goal(deltas[t, 7 * r:7 * r + 6])
                    world_pos = controller.origin_pos + controller.origin_ori @ controller.goal_pos
                    world_rot = controller.origin_ori @ controller.goal_ori
                    np.testing.assert_allclose(ours[t, 7 * r:7 * r + 3], world_pos, atol=1e-6)
                    np.testing.assert_allclose(matrices(ours[t:t + 1, 7 * r + 3:7 * r + 6])[0], world_rot,
                                               atol=1e-6)
                    assert ours[t, 7 * r + 6] == deltas[t, 7 * r + 6]  # the gripper command is unchanged
        finally:
            delta_env.close()
            abs_env.close()


def test_converted_file_matches_the_recorded_absolute_actions_and_replays(rm, lift_hdf5, tmp_path):
    """The generator records each command twice, as actions_abs and as the delta `actions` the default controller
    needs to reach it. Converted back in place by the command line, actions_abs is the recorded one wherever the
    delta was not clipped, the other datasets are untouched, the datasets say they were converted, and the
    converted actions replay to success on the absolute controller."""
    path = delta_only_copy(lift_hdf5, tmp_path / "delta_only.hdf5")
    proc = run(path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "wrote actions_abs of 2 demos" in proc.stdout
    with h5py.File(lift_hdf5, "r") as recorded, h5py.File(path, "r") as converted:
        env_args = json.loads(recorded["data"].attrs["env_args"])
        assert converted["data"].attrs["actions_abs_source"].startswith("converted from actions along states")
        demos = sorted(k for k in recorded["data"] if k.startswith("demo_"))
        assert len(demos) == 2
        for name in demos:
            want, got = recorded[f"data/{name}"], converted[f"data/{name}"]
            for key in ("actions", "states"):
                np.testing.assert_array_equal(got[key][()], want[key][()])
            assert got["actions_abs"].attrs["actions_abs_source"].startswith("converted from actions along states")
            deltas, expected, actual = want["actions"][()], want["actions_abs"][()], got["actions_abs"][()]
            assert actual.shape == expected.shape == (len(deltas), 7)
            unclipped = np.all(np.abs(deltas[:, :6]) < 1 - 1e-6, axis=1)
            assert unclipped.mean() > 0.5, unclipped.mean()  # else the comparison says little
            np.testing.assert_allclose(actual[unclipped, :3], expected[unclipped, :3], atol=1e-6)
            np.testing.assert_allclose(matrices(actual[unclipped, 3:6]), matrices(expected[unclipped, 3:6]),
                                       atol=1e-6)
            np.testing.assert_array_equal(actual[:, 6], expected[:, 6])
        env = rm.make_env(env_args)
        try:
            for name in demos:
                demo = converted[f"data/{name}"]
                reset_to_demo(env, demo.attrs["model_file"], demo["states"][0])
                for action in demo["actions_abs"][()]:
                    env.step(action)
                assert env._check_success(), name
        finally:
            env.close()


def test_output_leaves_the_input_alone_and_a_converted_file_is_refused_without_overwrite(lift_hdf5, tmp_path):
    """--output writes a converted copy and leaves FILE as it was; a file that has actions_abs is refused with one
    line and left as it was, and --overwrite replaces its actions_abs with the conversion."""
    path = delta_only_copy(lift_hdf5, tmp_path / "delta_only.hdf5")
    before = sha256(path)
    out = tmp_path / "converted.hdf5"
    proc = run_here(path, "--output", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert sha256(path) == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary file left behind
    with h5py.File(out, "r") as f:
        assert all("actions_abs" in f[f"data/demo_{i}"] for i in range(2))
        converted = f["data/demo_0/actions_abs"][()]

    converted_sha = sha256(out)
    proc = run_here(out)
    assert proc.returncode == 2
    assert_clean_error(proc, str(out), "'data/demo_0/actions_abs'", "--overwrite")
    assert sha256(out) == converted_sha

    # the generator's own file has actions_abs without the attribute; --overwrite converts it like a delta-only one
    recorded = shutil.copyfile(lift_hdf5, tmp_path / "recorded.hdf5")
    proc = run_here(recorded, "--overwrite")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with h5py.File(recorded, "r") as f:
        assert "actions_abs_source" in f["data/demo_0/actions_abs"].attrs
        np.testing.assert_array_equal(f["data/demo_0/actions_abs"][()], converted)


def _wide_states(f):
    """States of a model with one more degree of freedom than robosuite's Lift."""
    states = f["data/demo_1/states"][()]
    del f["data/demo_1/states"]
    f["data/demo_1/states"] = np.concatenate([states, np.zeros((len(states), 1))], axis=1)


def _short_states(f):
    states = f["data/demo_0/states"][()]
    del f["data/demo_0/states"]
    f["data/demo_0/states"] = states[:-1]


@pytest.mark.parametrize("damage,fragments", [
    ("not-hdf5", ["not an HDF5 file"]),
    (lambda f: f["data/demo_1"].__delitem__("states"), ["'data/demo_1/states'", "simulator states"]),
    (lambda f: f["data/demo_0"].__delitem__("actions"), ["'data/demo_0/actions'", "delta actions"]),
    (lambda f: f["data"].attrs.__delitem__("env_args"), ["'env_args'", "not a robomimic dataset"]),
    (lambda f: [f["data"].__delitem__(k) for k in list(f["data"]) if k.startswith("demo_")], ["demo_<i>"]),
    (_short_states, ["'data/demo_0/states'", "shape", "one simulator state per action"]),
    (_wide_states, ["'data/demo_1/states'", "columns", "another model"]),
], ids=["not-hdf5", "no-states", "no-actions", "no-env-args", "no-demos", "states-rows", "states-of-another-model"])
def test_bad_input_is_one_clean_line(lift_hdf5, tmp_path, damage, fragments):
    """Each problem with the input file ends with exit status 2 and one 'error:' line naming it, no traceback, and
    the file as it was."""
    if damage == "not-hdf5":
        path = tmp_path / "bogus.hdf5"
        path.write_text("not an hdf5 file")
    else:
        path = delta_only_copy(lift_hdf5, tmp_path / "damaged.hdf5", damage)
    before = sha256(path)
    proc = run(path) if damage == "not-hdf5" else run_here(path)  # a real process at least once
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert_clean_error(proc, str(path), *fragments)
    assert sha256(path) == before
