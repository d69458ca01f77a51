"""scripts/generate_robomimic_demos.py end to end: two scripted Lift demos into a temporary file, the robomimic
HDF5 structure, replay through --validate, reproducibility, and a clean error for a file with a missing key."""
import contextlib
import functools
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from conftest import load_script, run_inline

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "generate_robomimic_demos.py"
LOW_DIM_KEYS = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def run(*args, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=env)


def run_here(*args) -> subprocess.CompletedProcess:
    """The generator in this process (conftest.run_inline), for the checks that need no process of their own."""
    return run_inline(SCRIPT.stem, list(args), cwd=REPO, tiny=False, script_dir=SCRIPT.parent)


def generate(path: Path, seed: int = 0) -> subprocess.CompletedProcess:
    proc = run("--task", "lift", "--num-demos", "2", "--seed", seed, "--out", path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


@pytest.fixture(scope="module")
def lift_file(lift_hdf5) -> Path:
    """conftest's two Lift demos: `--task lift --num-demos 2` at the default seed 0, as generate() writes them."""
    return lift_hdf5


def test_structure(lift_file):
    with h5py.File(lift_file, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        kwargs = env_args["env_kwargs"]
        assert kwargs["robots"] == "Panda" and kwargs["control_freq"] == 20
        assert kwargs["controller_configs"]["body_parts"]["right"]["input_type"] == "absolute"
        assert 0 < data.attrs["expert_success_rate"] <= 1 and data.attrs["attempts"] >= 2
        failed = json.loads(data.attrs["failed_attempts"])  # one record per attempt that was not kept
        assert len(failed) == data.attrs["attempts"] - 2
        demos = sorted(k for k in data if k.startswith("demo_"))
        assert demos == ["demo_0", "demo_1"]
        total = 0
        for name in demos:
            g = data[name]
            T = int(g.attrs["num_samples"])
            total += T
            assert T > 10 and "<mujoco" in g.attrs["model_file"]
            assert g["states"].ndim == 2 and g["states"].shape[0] == T
            assert g["actions"].shape == (T, 7) and g["actions_abs"].shape == (T, 7)
            assert g["rewards"].shape == (T,) and g["dones"].shape == (T,)
            assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
            assert g["rewards"][-1] == 1  # the sparse reward: the episode ends solved
            # Delta actions are normalised to [-1, 1]; gripper commands are -1 (open) or +1 (closed).
            assert np.abs(g["actions"][()]).max() <= 1 + 1e-9
            assert set(np.unique(g["actions_abs"][:, 6])) <= {-1.0, 1.0}
            for which in ("obs", "next_obs"):
                for key in LOW_DIM_KEYS:
                    assert g[f"{which}/{key}"].shape[0] == T, (which, key)
            assert g["obs/robot0_eef_pos"].shape == (T, 3) and g["obs/robot0_eef_quat"].shape == (T, 4)
            # next_obs[t] is obs[t + 1].
            np.testing.assert_allclose(g["next_obs/object"][:-1], g["obs/object"][1:])
        assert data.attrs["total"] == total
        train, valid = [list(f[f"mask/{k}"][()]) for k in ("train", "valid")]
        assert sorted(train + valid) == [b"demo_0", b"demo_1"] and len(valid) == 1


def test_validate_replays_to_success(lift_file):
    proc = run_here("--validate", lift_file)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "replay success rate 1.000 (2/2)" in proc.stdout, proc.stdout


def test_validate_fails_when_a_replay_fails(lift_file, tmp_path):
    """A file whose recorded actions no longer reach success (here: demo_1's gripper never closes) exits non-zero."""
    broken = tmp_path / "broken.hdf5"
    shutil.copy(lift_file, broken)
    with h5py.File(broken, "a") as f:
        actions = f["data/demo_1/actions_abs"]
        damaged = actions[()]
        damaged[:, 6] = -1.0  # gripper open throughout
        actions[...] = damaged
    proc = run_here("--validate", broken)
    assert proc.returncode != 0, proc.stdout
    assert "replay success rate 0.500 (1/2)" in proc.stdout, proc.stdout
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "1 of 2 demos no longer succeed" in errors[0], proc.stderr


def test_a_short_dataset_is_not_put_where_the_scripts_look(tmp_path):
    """Fewer successful demos than --num-demos: exit 1, and the file lands beside the requested path as
    *.partial.hdf5, so that a training script never picks up the short dataset by itself."""
    out = tmp_path / "lift" / "ph" / "low_dim_v15.hdf5"
    proc = run_here("--task", "lift", "--num-demos", "3", "--max-attempts", "1", "--out", out)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert not out.exists()
    partial = out.with_suffix(".partial.hdf5")
    with h5py.File(partial, "r") as f:
        assert len([k for k in f["data"] if k.startswith("demo_")]) == 1
    assert "only 1 of 3 demos succeeded" in proc.stderr and str(partial) in proc.stderr


def test_same_seed_same_file(lift_file, tmp_path):
    again = tmp_path / "again.hdf5"
    generate(again)
    with h5py.File(lift_file, "r") as a, h5py.File(again, "r") as b:
        for name in ("demo_0", "demo_1"):
            np.testing.assert_array_equal(a[f"data/{name}/states"][()], b[f"data/{name}/states"][()])
            np.testing.assert_array_equal(a[f"data/{name}/actions_abs"][()], b[f"data/{name}/actions_abs"][()])


@pytest.mark.parametrize("key", ["data/demo_1/actions_abs", "data/demo_0/obs/robot0_eef_pos", "mask/valid"])
def test_missing_key_is_a_clean_error(lift_file, tmp_path, key):
    broken = tmp_path / "broken.hdf5"
    shutil.copy(lift_file, broken)
    with h5py.File(broken, "a") as f:
        del f[key]
    proc = run_here("--validate", broken)
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and key in errors[0], proc.stderr


def test_missing_file_is_a_clean_error(tmp_path):
    proc = run_here("--validate", tmp_path / "nope.hdf5")
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert [line for line in proc.stderr.splitlines() if line.startswith("error:")], proc.stderr


def test_lowest_point_of_the_resting_hammer_is_the_bin_floor():
    """The transport expert lowers the hammer until its lowest point reaches the target bin's floor. At reset the
    hammer lies in the start bin, so MuJoCo's contact solution is the reference: its lowest point must sit on that
    bin's floor (the top face of the base geom), within the contact margin, and a lifted copy must read higher."""
    g = load_script("generate_robomimic_demos", SCRIPT)
    task = g.TASKS["transport"]
    env = g.make_env(task.env_name, g.env_kwargs_for(task), seed=0)
    env.reset()
    for _ in range(20):  # let the hammer settle on the floor
        env.sim.step()
    env.sim.forward()
    tr, sim = env.transport, env.sim
    base = sim.model.geom_name2id(tr.start_bin.base_geoms[0])
    floor = sim.data.geom_xpos[base][2] + sim.model.geom_size[base][2]
    low = g.lowest_point(sim, tr.payload_body_id)
    assert abs(low - floor) < 0.003, (low, floor)
    joint = sim.model.body_jntadr[tr.payload_body_id]
    qpos = sim.model.jnt_qposadr[joint]
    sim.data.qpos[qpos + 2] += 0.05  # the free joint's z
    sim.forward()
    assert abs(g.lowest_point(sim, tr.payload_body_id) - (low + 0.05)) < 1e-6


def lift_env(g, seed: int = 0):
    task = g.TASKS["lift"]
    env = g.make_env(task.env_name, g.env_kwargs_for(task), seed=seed)
    env.reset()
    return env


def drive(env, plan) -> list:
    """Step the env with every action of a one-arm plan; return the actions."""
    actions = []
    for a in plan:
        env.step(a)
        actions.append(a)
    return actions


def test_checked_grasp_keeps_a_real_grip_and_retries_a_miss():
    """checked_grasp must accept a grip only when it holds: the physical reference is that the cube rises with the
    hand afterwards. Aimed 6 cm beside the cube it must notice the miss, open and close again for each of its
    tries, and leave the cube on the table."""
    g = load_script("generate_robomimic_demos", SCRIPT)
    env = lift_env(g)
    cube_id = env.cube_body_id
    arm = g.Arm(env, 0, g.PROFICIENT, np.random.default_rng(0), 1.0)
    cube = lambda: env.sim.data.body_xpos[cube_id].copy() - [0, 0, 0.005]  # noqa: E731
    rot = g.down(g.nearest_yaw(g.body_yaw(env, cube_id), np.pi / 2))
    drive(env, arm.move(cube() + [0, 0, 0.08], rot, g.OPEN, steps=25))
    z0 = env.sim.data.body_xpos[cube_id][2]  # resting on the table
    grasp = drive(env, g.checked_grasp(env, arm, 0, env.cube, cube))
    closings = sum(1 for a, b in zip(grasp, grasp[1:]) if a[-1] == g.OPEN and b[-1] == g.CLOSED)
    assert closings == 1, closings
    drive(env, arm.move(arm.pos + [0, 0, 0.10], steps=20))
    drive(env, arm.hold(10))
    assert env.sim.data.body_xpos[cube_id][2] - z0 > 0.08

    env = lift_env(g)
    arm = g.Arm(env, 0, g.PROFICIENT, np.random.default_rng(0), 1.0)
    beside = lambda: env.sim.data.body_xpos[cube_id].copy() + [0.06, 0, 0.0]  # noqa: E731
    drive(env, arm.move(beside() + [0, 0, 0.08], rot, g.OPEN, steps=25))
    z0 = env.sim.data.body_xpos[cube_id][2]
    grasp = drive(env, g.checked_grasp(env, arm, 0, env.cube, beside, tries=3))
    closings = sum(1 for a, b in zip(grasp, grasp[1:]) if a[-1] == g.OPEN and b[-1] == g.CLOSED)
    assert closings == 3, closings
    assert grasp[-1][-1] == g.OPEN  # it let go after the last miss
    assert abs(env.sim.data.body_xpos[cube_id][2] - z0) < 0.005


def test_task_scaling_of_the_mh_operators():
    """Task.mh_pace scales an mh operator's extra slowness and its chances of a pause or a regrasp, Task.mh_noise
    its hand noise. With both at 0 the worst operator must act exactly like the proficient one (same env seed, same
    operator rng); with both at 1 it must not."""
    g = load_script("generate_robomimic_demos", SCRIPT)

    def actions(op, pace: float, noise: float):
        task = g.Task("Lift", g.expert_lift, 400, mh_pace=pace, mh_noise=noise)
        env = g.make_env(task.env_name, g.env_kwargs_for(task), seed=3)
        ep = g.rollout(env, task, op, np.random.default_rng(7))
        assert ep is not None
        return np.array(ep["actions_abs"])

    proficient = actions(g.PROFICIENT, 1.0, 1.0)
    scaled_away = actions(g.OPERATORS["worse"], 0.0, 0.0)
    assert scaled_away.shape == proficient.shape
    np.testing.assert_allclose(scaled_away, proficient, atol=1e-12)
    full = actions(g.OPERATORS["worse"], 1.0, 1.0)
    assert len(full) > len(proficient)


@functools.lru_cache(maxsize=None)
def expert_episode(task_name: str):
    """One proficient episode from the env's first initial state (seed 0), and the env it ended in."""
    g = load_script("generate_robomimic_demos", SCRIPT)
    task = g.TASKS[task_name]
    env = g.make_env(task.env_name, g.env_kwargs_for(task), seed=0)
    return g.rollout(env, task, g.PROFICIENT, np.random.default_rng(1)), env


@contextlib.contextmanager
def at_state(env, state):
    """The (cached, shared) env put in a recorded state for reading, and put back in the state it was in."""
    now = env.sim.get_state().flatten()
    env.sim.set_state_from_flattened(state)
    env.sim.forward()
    try:
        yield env.sim
    finally:
        env.sim.set_state_from_flattened(now)
        env.sim.forward()


@pytest.mark.parametrize("task_name", ["transport", "tool_hang"])
def test_the_two_long_experts_solve_an_episode(task_name):
    """The transport and tool_hang experts, run once from the env's first initial state (seed 0), must end in the
    env's own success check within the 700 steps an evaluation episode allows; the recorded episode must be as long
    as its actions and end with done = 1."""
    ep, env = expert_episode(task_name)
    assert ep is not None, f"{task_name}: the expert failed from seed 0's first state"
    assert env._check_success()
    assert len(ep["actions"]) <= 700 and len(ep["states"]) == len(ep["actions"])
    assert ep["dones"][-1] == 1 and sum(ep["dones"]) >= 1


def test_transport_trash_grasp_tilts_towards_robot1_and_keeps_its_wrist_off_the_limit():
    """robot1 reaches low and close to its own base for the trash cube. Its recorded command at the first close must
    be tilted 15 degrees from straight down, the fingertips towards robot1's base, about a horizontal closing axis
    that is normal to a pair of the cube's faces; and the observation's robot1_joint_pos must keep joint 6 short of
    the Panda's documented 3.7525 rad limit from reset until robot1 has let go of the cube."""
    ep, env = expert_episode("transport")
    assert ep is not None
    actions_abs = np.array(ep["actions_abs"])
    grip1 = actions_abs[:, 13]
    closes = np.flatnonzero((grip1[1:] > 0) & (grip1[:-1] < 0)) + 1
    opens = np.flatnonzero((grip1[1:] < 0) & (grip1[:-1] > 0)) + 1
    close, release = int(closes[0]), int(opens[0])
    rot = Rotation.from_rotvec(actions_abs[close, 10:13]).as_matrix()
    closing, approach = rot[:, 0], rot[:, 2]
    assert np.degrees(np.arccos(-approach[2])) == pytest.approx(15.0, abs=0.01)
    tr = env.transport
    with at_state(env, ep["states"][close]) as sim:
        base = sim.data.body_xpos[sim.model.body_name2id(env.robots[1].robot_model.root_body)]
        inwards = (base - sim.data.body_xpos[tr.trash_body_id])[:2]
        faces = sim.data.body_xmat[tr.trash_body_id].reshape(3, 3)[:2, :2].T.copy()  # the cube's x and y face normals
    tip = approach[:2] / np.linalg.norm(approach[:2])
    assert np.degrees(np.arccos(tip @ inwards / np.linalg.norm(inwards))) < 45.01  # towards the base
    assert abs(closing[2]) < 1e-9
    assert np.abs(faces @ closing[:2]).max() == pytest.approx(1.0, abs=1e-6)
    wrist = np.array([o["robot1_joint_pos"][5] for o in ep["next_obs"][:release]])
    assert wrist.max() < 3.7525 - 0.01, wrist.max()


def test_transport_hammer_goes_down_head_first_and_is_let_go_at_the_floor():
    """On the way over the target bin robot1 turns its hand 45 degrees about the closing axis, fingertips towards
    its base, so the hammer's head dips and it does not lie level across the bin. At robot1's last opening of the
    hand in the expert's real episode: the recorded command is 45 degrees from straight down, tipped towards robot1's
    base; the hammer's head (its body's +z end) is more than 30 degrees below the handle; its lowest point is within
    2 cm of the bin floor (the walls are 15 cm high); and robot1's wrist was never at its joint limit."""
    ep, env = expert_episode("transport")
    assert ep is not None
    actions_abs = np.array(ep["actions_abs"])
    grip1 = actions_abs[:, 13]
    release = int(np.flatnonzero((grip1[1:] < 0) & (grip1[:-1] > 0))[-1]) + 1
    rot = Rotation.from_rotvec(actions_abs[release, 10:13]).as_matrix()
    assert np.degrees(np.arccos(-rot[2, 2])) == pytest.approx(45.0, abs=0.01)
    assert abs(rot[2, 0]) < 1e-9  # turned about the horizontal closing axis
    tr = env.transport
    with at_state(env, ep["states"][release]) as sim:
        base = sim.data.body_xpos[sim.model.body_name2id(env.robots[1].robot_model.root_body)]
        to_base = (base - sim.data.site_xpos[env.robots[1].eef_site_id["right"]])[:2]
        head = sim.data.body_xmat[tr.payload_body_id].reshape(3, 3)[:, 2].copy()
        floor_geom = tr.target_bin_base_geom_ids[0]
        floor = sim.data.geom_xpos[floor_geom][2] + sim.model.geom_size[floor_geom][2]
        corners = []  # the corners of the hammer's collision boxes, computed here, not with the generator's code
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        for gid in np.flatnonzero((sim.model.geom_bodyid == tr.payload_body_id) & (sim.model.geom_contype > 0)):
            if sim.model.geom_type[gid] == 6:
                box = sim.data.geom_xmat[gid].reshape(3, 3)
                corners += list(sim.data.geom_xpos[gid] + (signs * sim.model.geom_size[gid]) @ box.T)
    assert rot[:2, 2] @ to_base > 0
    assert np.degrees(np.arcsin(-head[2])) > 30, head
    assert -0.015 < min(c[2] for c in corners) - floor < 0.02
    wrist = np.array([o["robot1_joint_pos"][5] for o in ep["next_obs"]])
    assert wrist.max() < 3.7525 - 0.01, wrist.max()


def test_transport_progress_reads_the_sub_tasks_of_a_real_episode():
    """benchmarks/transport_progress.py reads how far a transport episode got from its observation. On the expert's
    real episode: nothing is done at reset, everything at the end (where the env's own success check holds), and
    the sub-tasks first show done in the order the expert's plan does them (lid off, hammer out of the start bin,
    hammer across the gap, hammer in the target bin; the trash cube before the hammer lands)."""
    progress = load_script("transport_progress", REPO / "benchmarks" / "transport_progress.py")
    ep, env = expert_episode("transport")
    assert ep is not None and env._check_success()
    seen = [progress.stages(o["object"]) for o in [ep["obs"][0], *ep["next_obs"]]]
    assert not any(seen[0].values()), seen[0]
    assert all(seen[-1].values()), seen[-1]
    first = {s: next(t for t, d in enumerate(seen) if d[s]) for s in progress.STAGES}
    assert 0 < first["lid_off"] < first["hammer_out"] < first["hammer_across"] < first["hammer_binned"], first
    assert first["trash_binned"] < first["hammer_binned"], first
    with pytest.raises(ValueError, match="41-value object state"):
        progress.stages(ep["obs"][0]["object"][:20])


def test_a_failed_attempt_is_recorded_with_how_it_failed():
    """rollout returns None for an unsolved attempt and records why: out of steps (Lift's expert cut off after 5
    steps) or a plan that ended unsolved (an expert that only holds still for 12 steps)."""
    g = load_script("generate_robomimic_demos", SCRIPT)
    task = g.TASKS["lift"]
    env = g.make_env(task.env_name, g.env_kwargs_for(task), seed=0)
    failures = []
    assert g.rollout(env, replace(task, max_steps=5), g.PROFICIENT, np.random.default_rng(0), failures) is None

    def idle(env, arms):
        yield from arms[0].hold(12)

    worse = g.OPERATORS["worse"]
    assert g.rollout(env, replace(task, expert=idle), worse, np.random.default_rng(0), failures) is None
    assert failures == [{"operator": "proficient", "steps": 5, "ran_out_of_steps": True},
                        {"operator": "worse", "steps": 12, "ran_out_of_steps": False}]


def test_transport_expert_attempts_watches_without_changing_the_attempt():
    """scripts/transport_expert_attempts.py runs the generator's rollout with a step watcher: the watched attempt
    must be the unwatched one (same length, kept), and the steps at which it saw each sub-task, and those at which
    each arm's wrist was at its joint limit, must be those read from the episode's recorded observations."""
    tool = load_script("transport_expert_attempts", REPO / "scripts" / "transport_expert_attempts.py")
    ep, _ = expert_episode("transport")
    task = tool.gen.TASKS["transport"]
    env = tool.gen.make_env(task.env_name, tool.gen.env_kwargs_for(task), seed=0)
    record = tool.attempt(env, task, tool.gen.PROFICIENT, np.random.default_rng(1))
    assert record["kept"] and record["failure"] is None and record["steps"] == len(ep["actions"])
    seen = [tool.progress.stages(o["object"]) for o in ep["next_obs"]]
    assert record["first"] == {s: next(t + 1 for t, d in enumerate(seen) if d[s]) for s in tool.progress.STAGES}
    # the wrist watch against the recorded observations and the Panda's documented joint-6 limit (3.7525 rad)
    for arm in range(2):
        at_limit = [t + 1 for t, o in enumerate(ep["next_obs"]) if o[f"robot{arm}_joint_pos"][5] > 3.7525 - 0.01]
        assert record["wrist_at_limit"][arm] == {"steps": len(at_limit), "last": at_limit[-1] if at_limit else None}
    assert env.step.__name__ == "step"  # the watcher is taken off again
    # the release height, read live, against transport_demo_margins.py's reading of the recorded state
    states, actions_abs = np.array(ep["states"]), np.array(ep["actions_abs"])
    assert record["last_release_height"] == tool.margins.demo_margins(env, states, actions_abs,
                                                                      ep["model_file"])["release_height"]
    assert tool.transport_task() == task  # --mh-pace / --mh-noise replace only what they name
    assert tool.transport_task(mh_pace=0.15) == replace(task, mh_pace=0.15)
    assert tool.transport_task(mh_noise=0.35) == replace(task, mh_noise=0.35)


def test_transport_demo_margins_reads_a_real_episode():
    """scripts/transport_demo_margins.py reads a demo's recorded states. On the expert's real episode its readings
    must match the ones taken another way: the gripper closes against the fingers' own closing in the recorded
    observation (the finger gap falling through 6 cm), robot1's wrist at its hammer close and its steps at the
    joint limit against the observation's robot1_joint_pos and the Panda's documented joint-6 limit (3.7525 rad),
    and the release height must lie between the bin's floor and its walls' top (0.15 m)."""
    tool = load_script("transport_demo_margins", REPO / "scripts" / "transport_demo_margins.py")
    ep, _ = expert_episode("transport")
    task = tool.gen.TASKS["transport"]
    env = tool.gen.make_env(task.env_name, tool.gen.env_kwargs_for(task))
    actions_abs = np.array(ep["actions_abs"])
    row = tool.demo_margins(env, np.array(ep["states"]), actions_abs, ep["model_file"])
    obs = {k: np.stack([o[k] for o in ep["obs"]]) for k in ("robot0_gripper_qpos", "robot1_gripper_qpos",
                                                              "robot1_joint_pos")}
    for arm in range(2):
        gap = obs[f"robot{arm}_gripper_qpos"] @ np.array([1.0, -1.0])
        assert row["closes"][arm] == int(((gap[1:] < 0.06) & (gap[:-1] >= 0.06)).sum()), (arm, row)
    robot1_close = int(np.flatnonzero((actions_abs[1:, 13] > 0) & (actions_abs[:-1, 13] < 0))[-1]) + 1
    assert row["wrist_close"] == pytest.approx(obs["robot1_joint_pos"][robot1_close, 5], abs=1e-4)
    assert row["limit_steps"][1] == int((obs["robot1_joint_pos"][:, 5] > 3.7525 - 0.01).sum())
    assert -0.01 < row["release_height"] < 0.15, row
    assert row["steps"] == len(ep["actions"])
