"""dit1dlnet_robomimic.py: rotation and action conversions, the dataset loader and its checks, observations and a
replay in robosuite against two generated Lift demos, and subprocess runs with tiny flags (train, save, resume,
eval-only, bad input)."""
import json
import os
import shutil
import subprocess
from pathlib import Path

import h5py  # required packages are imported, not importorskip-ed: a broken install fails loudly
import numpy as np
import pytest
import robosuite
import torch

from conftest import (NET_TINY, REPO, assert_clean_error, assert_same_weights, load_script, make_importable,
                      only_run_dir, run_inline, run_script)

SCRIPT = "dit1dlnet_robomimic"
# Every script of the robomimic family: DiT1dLnet and the two baselines.
ROBOMIMIC_SCRIPTS = (SCRIPT, "diffusion_policy_unet_robomimic", "diffusion_bc_robomimic")
NETWORK_NAME = {SCRIPT: "DiT1dLnet", "diffusion_policy_unet_robomimic": "ConditionalUnet1D",
                "diffusion_bc_robomimic": "DiffusionBCNet"}
LIFT_KEYS = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
# Tiny flags for every subprocess run: 4 steps, one 10-step episode, and each network as tiny as for Push-T, with
# 3 DDPM steps (DiffusionBC's tiny flags set 5).
TINY = ["--batch-size", "8", "--total-steps", "4", "--eval-every", "2", "--eval-episodes", "1", "--num-envs", "1",
        "--max-episode-steps", "10", "--num-threads", "1", "--log-every", "1"]
TINY_NET = {SCRIPT: [*NET_TINY["dit1dlnet_pusht"], "--diffusion-steps", "3"],
            "diffusion_policy_unet_robomimic": [*NET_TINY["diffusion_policy_unet"], "--diffusion-steps", "3"],
            "diffusion_bc_robomimic": NET_TINY["diffusion_bc"]}
each_script = pytest.mark.parametrize("script", ROBOMIMIC_SCRIPTS)
# policy action dims on Lift: [pos, rotation 6D, gripper], or DiffusionBC's default 7-dim delta actions
ACTION_DIM = {SCRIPT: 10, "diffusion_policy_unet_robomimic": 10, "diffusion_bc_robomimic": 7}
ACTION_SPACE = {SCRIPT: "absolute", "diffusion_policy_unet_robomimic": "absolute", "diffusion_bc_robomimic": "delta"}


def run(args: list, cwd, tiny: bool = True, script: str = SCRIPT, inline: bool = False,
        **kwargs) -> subprocess.CompletedProcess:
    """The script as a subprocess, or in this process (conftest.run_inline) for a run that stops at bad input."""
    return (run_inline if inline else run_script)(script, [*((TINY + TINY_NET[script]) if tiny else []), *args], cwd,
                                                  tiny=False, **kwargs)


@pytest.fixture(scope="session")
def rm():
    return load_script(SCRIPT)


# ------------------------------------------------------------------------------------------------------- rotations
def random_rotvecs(n: int, seed: int = 0) -> np.ndarray:
    """Random axes with angles spread over [0, pi], plus the edge cases: 0, tiny, just below pi and exactly pi."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, n - 5), [0.0, 1e-9, 1e-4, np.pi - 1e-6, np.pi]])
    return axes * angles[:, None]


def test_axis_angle_to_matrix_matches_scipy(rm):
    from scipy.spatial.transform import Rotation

    rotvec = random_rotvecs(200)
    matrix = rm.axis_angle_to_matrix(rotvec)
    np.testing.assert_allclose(matrix, Rotation.from_rotvec(rotvec).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(matrix @ np.swapaxes(matrix, -1, -2), np.broadcast_to(np.eye(3), matrix.shape),
                               atol=1e-12)


def test_rotation_round_trips(rm):
    rotvec = random_rotvecs(200)
    matrix = rm.axis_angle_to_matrix(rotvec)
    back = rm.matrix_to_axis_angle(matrix)
    # axis-angle is unique below pi; at pi, r and -r are the same rotation
    below_pi = np.linalg.norm(rotvec, axis=1) < np.pi - 1e-3
    np.testing.assert_allclose(back[below_pi], rotvec[below_pi], atol=1e-9)
    np.testing.assert_allclose(rm.axis_angle_to_matrix(back), matrix, atol=1e-9)
    rot6d = rm.matrix_to_rotation_6d(matrix)
    np.testing.assert_array_equal(rot6d[:, :3], matrix[:, :, 0])  # the first two columns (Zhou et al.)
    np.testing.assert_allclose(rm.rotation_6d_to_matrix(rot6d), matrix, atol=1e-12)
    # any predicted 6 numbers give a proper rotation, and a noisy 6D stays close to its rotation
    noisy = rm.rotation_6d_to_matrix(rot6d + np.random.default_rng(1).normal(0, 1e-3, rot6d.shape))
    np.testing.assert_allclose(noisy @ np.swapaxes(noisy, -1, -2), np.broadcast_to(np.eye(3), noisy.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(noisy), 1.0, atol=1e-12)
    assert np.abs(noisy - matrix).max() < 1e-2


def test_action_conversion_round_trip_two_arms(rm):
    rng = np.random.default_rng(2)
    rotvec = random_rotvecs(60).reshape(30, 2, 3)
    env_action = np.concatenate([rng.normal(size=(30, 2, 3)), rotvec, rng.choice([-1.0, 1.0], (30, 2, 1))], axis=-1)
    env_action = env_action.reshape(30, 14)  # transport: 2 arms x [pos, axis-angle, gripper]
    policy_action = rm.env_to_policy_action(env_action)
    assert policy_action.shape == (30, 20)
    back = rm.policy_to_env_action(policy_action[:, None])[:, 0]  # (N, 1, 20) chunks convert the same way
    assert back.shape == (30, 14)
    for arm in range(2):
        cols = slice(7 * arm, 7 * arm + 7)
        np.testing.assert_allclose(back[:, cols][:, [0, 1, 2, 6]], env_action[:, cols][:, [0, 1, 2, 6]], atol=1e-12)
        np.testing.assert_allclose(rm.axis_angle_to_matrix(back[:, cols][:, 3:6]),
                                   rm.axis_angle_to_matrix(env_action[:, cols][:, 3:6]), atol=1e-9)


# -------------------------------------------------------------------------------------------------- configuration
def test_defaults_env_ids_and_step_limits(rm):
    args = rm.Args()
    assert args.env_id == "lift-ph" and args.diffusion_steps == 50 and args.eval_episodes == 50
    assert args.eval_seed == 100_000 and args.max_episode_steps is None
    limits = {env_id: rm.max_episode_steps_of(rm.Args(env_id=env_id)) for env_id in rm.ENV_IDS}
    assert limits == {"lift-ph": 400, "lift-mh": 500, "can-ph": 400, "can-mh": 500, "square-ph": 400,
                      "square-mh": 500, "transport-ph": 700, "transport-mh": 700, "tool_hang-ph": 700}
    assert rm.max_episode_steps_of(rm.Args(env_id="can-mh", max_episode_steps=10)) == 10
    assert rm.obs_keys_of(args) == LIFT_KEYS
    assert rm.obs_keys_of(rm.Args(env_id="transport-mh")) == LIFT_KEYS + [k.replace("robot0", "robot1")
                                                                         for k in LIFT_KEYS[1:]]
    assert rm.obs_keys_of(rm.Args(obs_keys=["object"])) == ["object"]
    with pytest.raises(rm.UserError, match="--env-id kitchen"):
        rm.check_args(rm.Args(env_id="kitchen"))


def test_default_network_is_13_99m_on_lift_ph(rm):
    # Lift-ph: obs 19 x 2 steps, action 10, horizon 16 -> 13.99M (Table 4 of the paper: 13.48M)
    model = rm.build_model(rm.Args(), 19, 10)
    assert sum(p.numel() for p in model.parameters()) == pytest.approx(13.99e6, abs=0.005e6)


# ---------------------------------------------------------------------------------------------------------- data
def test_loader_matches_the_file(rm, lift_hdf5):
    data = rm.load_robomimic_hdf5(str(lift_hdf5), "lift-ph", LIFT_KEYS)
    with h5py.File(lift_hdf5, "r") as f:
        demos = [f["data"][f"demo_{i}"] for i in range(2)]
        obs = np.concatenate([np.concatenate([d["obs"][k][()] for k in LIFT_KEYS], axis=1) for d in demos])
        actions_abs = np.concatenate([d["actions_abs"][()] for d in demos])
        ends = np.cumsum([d.attrs["num_samples"] for d in demos])
        assert data["env_args"] == json.loads(f["data"].attrs["env_args"])
    assert data["obs"].shape == (len(obs), 19) and data["action"].shape == (len(obs), 10)
    np.testing.assert_array_equal(data["episode_ends"], ends)
    np.testing.assert_allclose(data["obs"], obs, atol=1e-6)
    back = rm.policy_to_env_action(data["action"].astype(np.float64))
    np.testing.assert_allclose(back[:, [0, 1, 2, 6]], actions_abs[:, [0, 1, 2, 6]], atol=1e-6)
    np.testing.assert_allclose(rm.axis_angle_to_matrix(back[:, 3:6]), rm.axis_angle_to_matrix(actions_abs[:, 3:6]),
                               atol=1e-5)


def damaged_copy(src: Path, dst: Path, damage) -> Path:
    shutil.copyfile(src, dst)
    with h5py.File(dst, "a") as f:
        damage(f)
    return dst


def _set_env_args(f, **changes):
    env_args = json.loads(f["data"].attrs["env_args"])
    env_args.update(changes)
    f["data"].attrs["env_args"] = json.dumps(env_args)


def _narrow_actions(f):
    actions = f["data/demo_0/actions_abs"][()]
    del f["data/demo_0/actions_abs"]
    f["data/demo_0/actions_abs"] = actions[:, :6]


def _short_obs(f):
    obs = f["data/demo_1/obs/robot0_eef_pos"][()]
    del f["data/demo_1/obs/robot0_eef_pos"]
    f["data/demo_1/obs/robot0_eef_pos"] = obs[:-1]


def _nan_obs(f):
    f["data/demo_0/obs/object"][3, 0] = np.nan


def _delta_only(f, keep_states=True):
    """A file like robomimic's own: delta `actions` and `states`, no actions_abs."""
    for name in [k for k in f["data"] if k.startswith("demo_")]:
        del f[f"data/{name}/actions_abs"]
        if not keep_states:
            del f[f"data/{name}/states"]


def _short_states(f):
    _delta_only(f)
    states = f["data/demo_0/states"][()]
    del f["data/demo_0/states"]
    f["data/demo_0/states"] = states[:-1]


@pytest.mark.parametrize("damage,fragments", [
    (lambda f: [f["data/demo_0"].__delitem__(k) for k in ("actions_abs", "actions")],
     ["'data/demo_0/actions_abs'", "'actions' and 'states'", "absolute",
      "generate_robomimic_demos.py --task lift --quality ph"]),
    (lambda f: _delta_only(f, keep_states=False), ["'data/demo_0/actions_abs'", "'actions' and 'states'"]),
    (_short_states, ["'data/demo_0/states'", "shape", "one simulator state per action"]),
    (lambda f: f["data/demo_1/obs"].__delitem__("object"), ["'data/demo_1/obs/object'"]),
    (lambda f: f["data"].attrs.__delitem__("env_args"), ["'env_args'"]),
    (lambda f: f["data"].attrs.__setitem__("env_args", "{not json"), ["'env_args'", "not JSON"]),
    (lambda f: _set_env_args(f, env_name="PickPlaceCan"), ["PickPlaceCan", "--env-id lift-ph", "Lift"]),
    (lambda f: f["data"].attrs.__setitem__("env_args", json.dumps({"env_name": "Lift", "type": 1})),
     ["'env_kwargs'"]),
    (_narrow_actions, ["'data/demo_0/actions_abs'", "shape", "(T, 7)"]),
    (_short_obs, ["'data/demo_1/obs/robot0_eef_pos'", "shape"]),
    (_nan_obs, ["'data/demo_0/obs/object'", "NaN"]),
    (lambda f: [f["data"].__delitem__(k) for k in list(f["data"]) if k.startswith("demo_")], ["demo_<i>"]),
], ids=["no-actions", "delta-without-states", "states-rows", "no-obs-key", "no-env-args", "env-args-not-json",
        "other-env", "no-env-kwargs", "actions-shape", "obs-rows", "nan", "no-demos"])
def test_malformed_file_names_the_problem(rm, lift_hdf5, tmp_path, damage, fragments):
    path = damaged_copy(lift_hdf5, tmp_path / "damaged.hdf5", damage)
    with pytest.raises(rm.UserError) as exc:
        rm.load_robomimic_hdf5(str(path), "lift-ph", LIFT_KEYS)
    message = str(exc.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


def test_delta_conversion_matches_robosuites_delta_controller(rm):
    """delta_to_absolute_actions gives the world-frame target that robosuite's default controller (OSC_POSE, delta,
    base frame, as robomimic's datasets were recorded) computes from the same state and delta action: on Lift, and
    on TwoArmTransport, whose robot bases are turned by +-90 degrees. The deltas go beyond +-1 to cover clipping."""
    from robosuite.controllers import load_composite_controller_config

    for env_name, robots in (("Lift", "Panda"), ("TwoArmTransport", ["Panda", "Panda"])):
        kwargs = dict(robots=robots, has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                      ignore_done=True)
        delta_config = load_composite_controller_config(controller="BASIC", robot="Panda")  # robosuite's default
        delta_env = robosuite.make(env_name, **kwargs, controller_configs=delta_config)
        abs_env = rm.make_env({"env_name": env_name, "type": 1, "env_kwargs": kwargs})
        abs_env.reset()
        rng = np.random.default_rng(0)
        try:
            for _ in range(3):
                delta_env.reset()
                for _ in range(3):  # move away from the reset pose
                    delta_env.step(rng.uniform(-1, 1, size=delta_env.action_dim))
                state = delta_env.sim.get_state().flatten()
                deltas = rng.uniform(-1.5, 1.5, size=(1, 7 * len(delta_env.robots)))
                ours = rm.delta_to_absolute_actions(abs_env, state[None], deltas)[0]
                delta_env.sim.set_state_from_flattened(state)
                delta_env.sim.forward()
                for r, robot in enumerate(delta_env.robots):
                    controller = robot.part_controllers["right"]
                    controller.update(force=True)
                    controller.reset_goal()
                    controller.set_goal(deltas[0, 7 * r:7 * r + 6])
                    world_pos = controller.origin_pos + controller.origin_ori @ controller.goal_pos
                    world_rot = controller.origin_ori @ controller.goal_ori
                    np.testing.assert_allclose(ours[7 * r:7 * r + 3], world_pos, atol=1e-6)
                    np.testing.assert_allclose(rm.axis_angle_to_matrix(ours[7 * r + 3:7 * r + 6]), world_rot,
                                               atol=1e-6)
                    assert ours[7 * r + 6] == deltas[0, 7 * r + 6]  # the gripper command is unchanged
        finally:
            delta_env.close()
            abs_env.close()


def test_file_with_only_delta_actions_is_converted(rm, lift_hdf5, tmp_path):
    """Without actions_abs (robomimic's own files), the loader converts the delta `actions` along the `states`: the
    result is the recorded absolute command wherever the delta was not clipped, and replays to success."""
    path = damaged_copy(lift_hdf5, tmp_path / "delta_only.hdf5", _delta_only)
    converted = rm.load_robomimic_hdf5(str(path), "lift-ph", LIFT_KEYS)
    recorded = rm.load_robomimic_hdf5(str(lift_hdf5), "lift-ph", LIFT_KEYS)
    np.testing.assert_array_equal(converted["obs"], recorded["obs"])
    np.testing.assert_array_equal(converted["episode_ends"], recorded["episode_ends"])
    with h5py.File(lift_hdf5, "r") as f:
        deltas = np.concatenate([f[f"data/demo_{i}/actions"][()] for i in range(2)])
        env_args = json.loads(f["data"].attrs["env_args"])
        states, model_file = f["data/demo_0/states"][()], f["data/demo_0"].attrs["model_file"]
    unclipped = np.all(np.abs(deltas[:, :6]) < 1 - 1e-6, axis=1)
    assert unclipped.mean() > 0.5, unclipped.mean()
    np.testing.assert_allclose(converted["action"][unclipped], recorded["action"][unclipped], atol=1e-5)
    env = rm.make_env(env_args)
    try:
        reset_to_demo(env, model_file, states[0])
        for action in rm.policy_to_env_action(converted["action"][:recorded["episode_ends"][0]].astype(np.float64)):
            env.step(action)
        assert env._check_success()
    finally:
        env.close()


def test_dataset_identity_is_the_absolute_path_and_the_size(rm, lift_hdf5, monkeypatch):
    """A run names the file it learned from by its absolute path and its size in bytes, also when given a relative
    path (benchmarks/dataset_hash.py hashes the content)."""
    monkeypatch.chdir(lift_hdf5.parent)
    assert rm.dataset_identity(lift_hdf5.name) == {"path": str(lift_hdf5.resolve()),
                                                   "bytes": os.path.getsize(lift_hdf5)}


def test_missing_key_is_one_clean_error_line(lift_hdf5, tmp_path):
    path = damaged_copy(lift_hdf5, tmp_path / "damaged.hdf5", lambda f: f["data/demo_1/obs"].__delitem__("object"))
    proc = run(["--dataset-path", path], cwd=tmp_path, inline=True)
    assert_clean_error(proc, str(path), "'data/demo_1/obs/object'")
    assert not (tmp_path / "runs").exists()
    bogus = tmp_path / "bogus.hdf5"
    bogus.write_text("not an hdf5 file")
    assert_clean_error(run(["--dataset-path", bogus, "--env-id", "can-ph"], cwd=tmp_path, inline=True),
                       "bogus.hdf5", "HDF5")


@each_script
def test_no_dataset_anywhere_and_download_fails(script, tmp_path):
    """A copy of the script with no data/ or ../shared/data beside it, and an unreachable download URL."""
    home = tmp_path / "project"
    home.mkdir()
    shutil.copyfile(REPO / f"{script}.py", home / f"{script}.py")
    proc = run(["--env-id", "square-mh", "--dataset-url", "http://127.0.0.1:9/v1.5"], cwd=home, script=script,
               script_dir=home, inline=True)
    assert_clean_error(proc, "no robomimic dataset found", "data/robomimic/square/mh/low_dim_v15.hdf5",
                       "shared/data/robomimic/square/mh/low_dim_v15.hdf5",
                       "http://127.0.0.1:9/v1.5/square/mh/low_dim_v15.hdf5",
                       "python scripts/generate_robomimic_demos.py --task square --quality mh --num-demos 200",
                       "--dataset-path")
    assert not (home / "runs").exists() and not (home / "data").exists()


# --------------------------------------------------------------------------------------------------- environment
def reset_to_demo(env, model_file: str, state: np.ndarray):
    """Put a robosuite env in a recorded state exactly: its model (object sizes and colors), then the sim state.

    The OSC nullspace target, the joint configuration at reset, is not part of the sim state; without resetting it
    to the recorded joints, replays drift by about 1e-2.
    """
    env.reset()
    env.reset_from_xml_string(model_file)
    env.sim.reset()
    env.sim.set_state_from_flattened(state)
    env.sim.forward()
    for robot in env.robots:
        for arm in robot.arms:
            controller = robot.part_controllers[arm]
            controller.update_initial_joints(env.sim.data.qpos[controller.qpos_index])


def test_observation_and_replay_in_robosuite(rm, lift_hdf5):
    """The env built from env_args gives the dataset's observations, and the recorded actions_abs, converted to the
    policy's 10 dims and back, replay to success along the recorded states."""
    with h5py.File(lift_hdf5, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        demo = f["data/demo_0"]
        states, actions, model_file = demo["states"][()], demo["actions_abs"][()], demo.attrs["model_file"]
        obs = np.concatenate([demo["obs"][k][()] for k in LIFT_KEYS], axis=1)
    env = rm.make_env(env_args)
    try:
        reset_to_demo(env, model_file, states[0])
        np.testing.assert_allclose(rm.obs_to_vector(env._get_observations(force_update=True), LIFT_KEYS), obs[0],
                                   atol=1e-5)
        replayed = rm.policy_to_env_action(rm.env_to_policy_action(actions))
        worst_qpos, worst_obs = 0.0, 0.0
        for t, action in enumerate(replayed):
            step_obs, _, _, _ = env.step(action)
            if t + 1 < len(states):
                qpos = env.sim.get_state().flatten()[1:1 + env.sim.model.nq]
                worst_qpos = max(worst_qpos, np.abs(qpos - states[t + 1, 1:1 + env.sim.model.nq]).max())
                worst_obs = max(worst_obs, np.abs(rm.obs_to_vector(step_obs, LIFT_KEYS) - obs[t + 1]).max())
        assert env._check_success()
        assert worst_qpos < 1e-3 and worst_obs < 1e-2, (worst_qpos, worst_obs)
        # episode seeds: the same seed gives the same start, another seed another one
        starts = []
        for seed in (7, 7, 8):
            rm.seed_env(env, seed)
            starts.append(rm.obs_to_vector(env.reset(), LIFT_KEYS))
        np.testing.assert_array_equal(starts[0], starts[1])
        assert np.abs(starts[0] - starts[2]).max() > 1e-3
    finally:
        env.close()


def test_a_simulator_error_ends_its_episode_as_a_failure(rm):
    seeds = [100000, 100001, 100002]
    obs = np.zeros((3, 2), dtype=np.float32)
    done, success, errors = np.zeros(3, dtype=bool), np.zeros(3, dtype=bool), {}
    ok = {"obs": np.ones(2, dtype=np.float32), "success": False, "frame": None, "error": None, "render_error": None}
    replies = {0: ok, 1: {**ok, "obs": None, "error": "MujocoException: unstable"}, 2: {**ok, "success": True}}
    assert rm.take_replies(replies, seeds, obs, done, success, {}, errors) == 2
    assert done.tolist() == [False, True, True] and success.tolist() == [False, False, True]
    assert errors == {"100001": "MujocoException: unstable"}
    np.testing.assert_array_equal(obs[[0, 2]], 1.0)


@pytest.fixture
def importable_rm(rm, monkeypatch):
    return make_importable(monkeypatch, SCRIPT, rm)


@pytest.fixture
def two_lift_envs(importable_rm, lift_hdf5):
    """Two Lift env processes, each reset once (so each has built its env)."""
    with h5py.File(lift_hdf5, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
    envs = importable_rm.RobosuiteVectorEnv(2, env_args, LIFT_KEYS)
    try:
        replies = envs.reset({0: 100000, 1: 100001}, set())
        assert [r["error"] for r in replies.values()] == [None, None]
        yield envs
    finally:
        envs.close()


ABOVE_THE_TABLE = np.array([-0.1, 0.0, 1.0, np.pi, 0.0, 0.0, -1.0])  # an absolute action: gripper down, open


def test_a_killed_env_process_fails_its_episode_and_is_restarted(two_lift_envs):
    """An env process killed mid-episode (as the out-of-memory killer does) ends that episode with an error that
    suggests --num-envs; the other env goes on, and the restarted worker takes the next episode."""
    envs = two_lift_envs
    envs.procs[1].kill()
    envs.procs[1].join()
    replies = envs.step({0: ABOVE_THE_TABLE, 1: ABOVE_THE_TABLE}, set())
    assert replies[0]["error"] is None and replies[0]["obs"].shape == (19,)
    assert "the env process stopped" in replies[1]["error"] and "--num-envs" in replies[1]["error"]
    assert envs.procs[1].is_alive()
    replies = envs.reset({1: 100002}, set())
    assert replies[1]["error"] is None and replies[1]["obs"].shape == (19,)


def test_a_hung_env_process_times_out_fails_its_episode_and_is_restarted(two_lift_envs):
    """A worker that stops answering (here: stopped with SIGSTOP) is given up after REPLY_TIMEOUT_S, restarted, and
    its episode fails, instead of hanging the training run."""
    import signal

    envs = two_lift_envs
    assert envs.REPLY_TIMEOUT_S >= 60  # the default leaves a slow reset (which builds the env) alone
    envs.REPLY_TIMEOUT_S = 3  # a step takes milliseconds
    hung = envs.procs[1]
    os.kill(hung.pid, signal.SIGSTOP)
    replies = envs.step({0: ABOVE_THE_TABLE, 1: ABOVE_THE_TABLE}, set())
    assert replies[0]["error"] is None
    assert "no reply within 3 s" in replies[1]["error"]
    assert envs.procs[1] is not hung and envs.procs[1].is_alive()
    hung.join(timeout=10)
    assert not hung.is_alive()  # the stopped worker was killed, not left behind
    envs.REPLY_TIMEOUT_S = 300  # the restarted worker builds its env at this reset
    replies = envs.reset({1: 100002}, set())
    assert replies[1]["error"] is None and replies[1]["obs"].shape == (19,)


def test_an_evaluation_where_every_episode_errors_fails_loudly(importable_rm):
    """A systematic failure (here: an env that cannot be built) must not become a 0.0 success rate."""
    rm = importable_rm
    args = rm.Args(eval_episodes=2, num_envs=2, max_episode_steps=5, horizon=4, obs_steps=2, action_steps=2,
                   diffusion_steps=2)
    env_args = {"env_name": "NoSuchRobosuiteEnv", "type": 1, "env_kwargs": {"robots": "Panda"}}
    model = rm.DiT1dLnet(19, 10, 4, 2, d_model=32, n_heads=4, n_dit_blocks=1, n_res_blocks=1, n_groups=4)
    normalizer = {"obs": rm.Normalizer(-torch.ones(19), torch.ones(19)),
                  "action": rm.Normalizer(-torch.ones(10), torch.ones(10))}
    with pytest.raises(rm.UserError, match="all 2 evaluation episodes ended in a simulator error"):
        rm.evaluate(model, normalizer, rm.DDPM(2, "cpu"), env_args, args, torch.device("cpu"))


# ------------------------------------------------------------------------------------------------------------ runs
@each_script
def test_train_save_resume_matches_uninterrupted_run_and_eval_only(rm, script, lift_hdf5, tmp_path):
    flags = ["--env-id", "lift-ph", "--dataset-path", lift_hdf5, "--seed", "5", "--save-model"]
    proc = run(flags + ["--keep-checkpoints"], cwd=tmp_path, script=script)
    assert proc.returncode == 0, proc.stderr
    assert f"{NETWORK_NAME[script]}: " in proc.stdout and f"(obs 2x19, action {ACTION_DIM[script]}, " in proc.stdout
    assert "summary: LAST score=" in proc.stdout
    run_dir = only_run_dir(tmp_path)
    assert run_dir.name.startswith(f"lift-ph__{script}__5__")
    report = json.loads((run_dir / "eval.json").read_text())
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    for evaluation in report["evaluations"]:
        assert evaluation["seeds"] == [100000] and len(evaluation["successes"]) == 1
        assert evaluation["success_rate"] == float(evaluation["successes"][0]) == evaluation["score"]
        assert evaluation["errors"] == {}
    assert report["summary"]["last_step"] == 4
    final = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert final["step"] == 4 and final["env_args"]["env_name"] == "Lift"
    assert final["args"]["max_episode_steps"] == 10 and final["args"]["num_envs"] == 1
    for key in ("model", "ema", "optimizer", "lr_scheduler", "step", "rng", "normalizer", "args", "env_args"):
        assert key in final
    # the normalizer statistics in the checkpoint are those of the training frames (the policy's actions), and
    # rebuild the same scaling; DiffusionBC's windows hold the observations and then its one action
    data = rm.load_robomimic_hdf5(str(lift_hdf5), "lift-ph", LIFT_KEYS, ACTION_SPACE[script])
    saved_args = final["args"]
    window = saved_args["horizon"] + (saved_args["obs_steps"] - 1 if script == "diffusion_bc_robomimic" else 0)
    windows = rm.make_windows(data["episode_ends"], np.arange(2), window, saved_args["obs_steps"] - 1,
                              saved_args["action_steps"] - 1)
    assert final["normalizer"]["action"]["low"].numel() == ACTION_DIM[script]
    for key in ("obs", "action"):
        fitted = rm.Normalizer.fit(torch.as_tensor(data[key][np.unique(windows)]))
        saved = final["normalizer"][key]
        assert torch.equal(saved["low"], fitted.low) and torch.equal(saved["high"], fitted.high)
        rebuilt = rm.Normalizer(saved["low"], saved["high"])
        x = torch.as_tensor(data[key])
        assert torch.equal(rebuilt.normalize(x), fitted.normalize(x))
        torch.testing.assert_close(rebuilt.unnormalize(rebuilt.normalize(x)), x, atol=1e-5, rtol=1e-5)
    # the run names the file it learned from, in eval.json and the checkpoint: its absolute path and size in bytes,
    # and the episodes, frames and windows used
    assert report["dataset"] == final["dataset"] == {
        "path": str(Path(lift_hdf5).resolve()), "bytes": os.path.getsize(lift_hdf5),
        "episodes": 2, "frames": len(np.unique(windows)), "windows": len(windows)}
    # "interrupt" at step 2: resume from that checkpoint and finish the run
    middle = tmp_path / "interrupted_at_2.pt"
    shutil.copyfile(run_dir / "checkpoint_2.pt", middle)
    proc = run(flags + ["--resume", middle], cwd=tmp_path, script=script)
    assert proc.returncode == 0, proc.stderr
    assert "resumed" in proc.stdout
    resumed = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert resumed["step"] == 4
    assert_same_weights(final, resumed)
    report = json.loads((run_dir / "eval.json").read_text())
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    # the checkpoint names its benchmark: resuming it under another one is refused
    proc = run(["--env-id", "can-ph", "--dataset-path", lift_hdf5, "--resume", middle], cwd=tmp_path, script=script,
               inline=True)
    assert_clean_error(proc, "--env-id lift-ph (you passed can-ph)")
    # eval-only needs no dataset and no --env-id: the env comes from the checkpoint's env_args; video when a
    # renderer works
    elsewhere = tmp_path / "no_data"
    elsewhere.mkdir()
    proc = run(["--eval-only", "--checkpoint", run_dir / "checkpoint.pt", "--dataset-path", "/nonexistent.hdf5",
                "--eval-episodes", "1", "--num-envs", "1", "--max-episode-steps", "10", "--num-threads", "1",
                "--capture-video", "--video-episodes", "1"], cwd=elsewhere, tiny=False, script=script)
    assert proc.returncode == 0, proc.stderr
    eval_dir = only_run_dir(elsewhere)
    assert eval_dir.name.startswith(f"lift-ph__{script}__")
    evaluated = json.loads((eval_dir / "eval.json").read_text())
    assert evaluated["evaluations"][0]["step"] == 4 and evaluated["evaluations"][0]["errors"] == {}
    assert evaluated["dataset"] == report["dataset"]  # the checkpoint's training data, though none is in reach
    # eval-only reproduces the run's own last evaluation episode for episode, down to the final states, which
    # tell two policies apart where 10-step episodes all fail: the step-2 and step-4 policies end elsewhere
    final = [e["final_obs"] for e in report["evaluations"]]
    assert evaluated["evaluations"][0]["successes"] == report["evaluations"][-1]["successes"]
    assert evaluated["evaluations"][0]["final_obs"] == final[-1]
    assert len(final[-1]) == 1 and len(final[-1][0]) == 19
    assert np.abs(np.array(final[0]) - np.array(final[1])).max() > 1e-6
    videos = list((eval_dir / "videos").glob("*.mp4")) if (eval_dir / "videos").exists() else []
    assert [v.name for v in videos] == ["episode_100000.mp4"] or "no offscreen renderer works" in proc.stderr
