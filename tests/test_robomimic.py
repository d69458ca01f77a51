"""dit1dlnet_robomimic.py: rotation and action conversions, the dataset loader and its checks, the robosuite env
as a gymnasium env (observations, a replay and seeded resets against two generated Lift demos), its EpisodeGuard and
vector env processes that die or hang, and subprocess runs with tiny flags (train, save, resume, evaluating the
checkpoint with benchmarks/evaluate_checkpoint.py, bad input)."""
import json
import os
import shutil
import subprocess
from pathlib import Path

import gymnasium as gym
import h5py  # required packages are imported, not importorskip-ed: a broken install fails loudly
import numpy as np
import pytest
import torch

from conftest import (NET_TINY, REPO, assert_clean_error, assert_same_weights, load_script, only_run_dir,
                      run_inline, run_script)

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


def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """(N, 3) axis * angle -> (N, 3, 3), written out here: R = I + sin(t) K + (1 - cos t) K^2, K the cross-product
    matrix of the unit axis (the identity at angle 0)."""
    matrices = []
    for r in rotvec:
        theta = np.linalg.norm(r)
        if theta == 0:
            matrices.append(np.eye(3))
            continue
        x, y, z = r / theta
        k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
        matrices.append(np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k)
    return np.stack(matrices)


def env_actions(rotvec: np.ndarray, seed: int = 2) -> np.ndarray:
    """(N, 7) absolute env actions [pos, axis-angle, gripper] around the given axis-angles."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(size=(len(rotvec), 3)), rotvec, rng.choice([-1.0, 1.0], (len(rotvec), 1))],
                          axis=1)


def test_env_to_policy_action_is_position_6d_rotation_gripper(rm):
    """The policy's 10 dims: the position, the first two columns of the rotation matrix (Zhou et al.), the gripper.
    A quarter turn about z, by hand: its columns are (0, 1, 0) and (-1, 0, 0); then random rotations against
    Rodrigues' formula."""
    quarter = rm.env_to_policy_action(np.array([[0.1, -0.2, 0.3, 0, 0, np.pi / 2, -1.0]]))
    np.testing.assert_allclose(quarter, [[0.1, -0.2, 0.3, 0, 1, 0, -1, 0, 0, -1.0]], atol=1e-12)
    action = env_actions(random_rotvecs(200))
    policy = rm.env_to_policy_action(action)
    assert policy.shape == (200, 10)
    np.testing.assert_array_equal(policy[:, [0, 1, 2, 9]], action[:, [0, 1, 2, 6]])
    matrix = rodrigues(action[:, 3:6])
    np.testing.assert_allclose(policy[:, 3:6], matrix[:, :, 0], atol=1e-12)
    np.testing.assert_allclose(policy[:, 6:9], matrix[:, :, 1], atol=1e-12)


def test_rotation_round_trips(rm):
    """policy_to_env_action undoes env_to_policy_action: the same axis-angle below pi (its angle in [0, pi]), the same
    rotation at pi, where r and -r are one rotation. The 6D representation is the matrix's first two columns, and
    any 6 numbers near them give a proper rotation near it (Gram-Schmidt)."""
    action = env_actions(random_rotvecs(200))
    back = rm.policy_to_env_action(rm.env_to_policy_action(action))
    assert back.shape == (200, 7)
    np.testing.assert_allclose(back[:, [0, 1, 2, 6]], action[:, [0, 1, 2, 6]], atol=1e-12)
    angle = np.linalg.norm(action[:, 3:6], axis=1)
    below_pi = angle < np.pi - 1e-3
    np.testing.assert_allclose(back[below_pi, 3:6], action[below_pi, 3:6], atol=1e-9)
    np.testing.assert_allclose(rodrigues(back[:, 3:6]), rodrigues(action[:, 3:6]), atol=1e-9)
    assert np.linalg.norm(back[:, 3:6], axis=1).max() <= np.pi + 1e-9
    matrix = rodrigues(action[:, 3:6])
    rot6d = rm.matrix_to_rotation_6d(matrix)
    np.testing.assert_array_equal(rot6d, np.concatenate([matrix[:, :, 0], matrix[:, :, 1]], axis=1))
    np.testing.assert_allclose(rm.rotation_6d_to_matrix(rot6d), matrix, atol=1e-12)
    noisy = rm.rotation_6d_to_matrix(rot6d + np.random.default_rng(1).normal(0, 1e-3, rot6d.shape))
    np.testing.assert_allclose(noisy @ np.swapaxes(noisy, -1, -2), np.broadcast_to(np.eye(3), noisy.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(noisy), 1.0, atol=1e-12)
    assert np.abs(noisy - matrix).max() < 1e-2


def test_action_conversion_round_trip_two_arms(rm):
    rotvec = random_rotvecs(60).reshape(30, 2, 3)
    env_action = np.stack([env_actions(rotvec[:, arm], seed=arm) for arm in range(2)], axis=1)
    env_action = env_action.reshape(30, 14)  # transport: 2 arms x [pos, axis-angle, gripper]
    policy_action = rm.env_to_policy_action(env_action)
    assert policy_action.shape == (30, 20)
    for arm in range(2):
        np.testing.assert_allclose(policy_action[:, 10 * arm + 3:10 * arm + 6],
                                   rodrigues(rotvec[:, arm])[:, :, 0], atol=1e-12)
    back = rm.policy_to_env_action(policy_action[:, None])[:, 0]  # (N, 1, 20) chunks convert the same way
    assert back.shape == (30, 14)
    for arm in range(2):
        cols = slice(7 * arm, 7 * arm + 7)
        np.testing.assert_allclose(back[:, cols][:, [0, 1, 2, 6]], env_action[:, cols][:, [0, 1, 2, 6]], atol=1e-12)
        np.testing.assert_allclose(rodrigues(back[:, cols][:, 3:6]), rodrigues(env_action[:, cols][:, 3:6]),
                                   atol=1e-9)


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
    np.testing.assert_allclose(rodrigues(back[:, 3:6]), rodrigues(actions_abs[:, 3:6]), atol=1e-5)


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


def _delta_only(f):
    """A file like robomimic's own: delta `actions` and `states`, no actions_abs."""
    for name in [k for k in f["data"] if k.startswith("demo_")]:
        del f[f"data/{name}/actions_abs"]


@pytest.mark.parametrize("damage,fragments", [
    (lambda f: [f["data/demo_0"].__delitem__(k) for k in ("actions_abs", "actions")],
     ["'data/demo_0/actions_abs'", "absolute", "scripts/convert_robomimic_to_absolute.py"]),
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
], ids=["no-actions", "no-obs-key", "no-env-args", "env-args-not-json", "other-env", "no-env-kwargs",
        "actions-shape", "obs-rows", "nan", "no-demos"])
def test_malformed_file_names_the_problem(rm, lift_hdf5, tmp_path, damage, fragments):
    path = damaged_copy(lift_hdf5, tmp_path / "damaged.hdf5", damage)
    with pytest.raises(rm.UserError) as exc:
        rm.load_robomimic_hdf5(str(path), "lift-ph", LIFT_KEYS)
    message = str(exc.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


@each_script
def test_file_without_actions_abs_is_one_line_naming_the_conversion(script, lift_hdf5, tmp_path):
    """robomimic's own files hold only the delta `actions`: a script that learns absolute actions stops with one line
    that gives the command adding actions_abs (scripts/convert_robomimic_to_absolute.py, tested in
    test_robomimic_conversion.py), before any run folder is made. DiffusionBC's --action-space delta (its default)
    learns the delta actions themselves, so it reads such a file as it is."""
    path = damaged_copy(lift_hdf5, tmp_path / "delta_only.hdf5", _delta_only)
    absolute = ["--action-space", "absolute"] if script == "diffusion_bc_robomimic" else []
    proc = run(["--dataset-path", path, *absolute], cwd=tmp_path, script=script, inline=True)
    assert_clean_error(proc, f"{path} has no 'data/demo_0/actions_abs'",
                       f"`python scripts/convert_robomimic_to_absolute.py {path}`")
    assert not (tmp_path / "runs").exists()
    if script == "diffusion_bc_robomimic":
        dbc = load_script(script)
        data = dbc.load_dataset(dbc.Args(dataset_path=str(path)))
        with h5py.File(lift_hdf5, "r") as f:
            recorded = np.concatenate([f[f"data/demo_{i}/actions"][()] for i in range(2)])
            ends = np.cumsum([f[f"data/demo_{i}"].attrs["num_samples"] for i in range(2)])
        np.testing.assert_array_equal(data["action"], recorded.astype(np.float32))
        np.testing.assert_array_equal(data["episode_ends"], ends)
        np.testing.assert_array_equal(data["obs"], dbc.load_dataset(dbc.Args(dataset_path=str(lift_hdf5)))["obs"])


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
    """A copy of the script with no data/ beside it or in the working directory, and an unreachable download
    URL."""
    home = tmp_path / "project"
    home.mkdir()
    shutil.copyfile(REPO / f"{script}.py", home / f"{script}.py")
    proc = run(["--env-id", "square-mh", "--dataset-url", "http://127.0.0.1:9/v1.5"], cwd=home, script=script,
               script_dir=home, inline=True)
    error = assert_clean_error(proc, "no robomimic dataset found", f"{home}/data/robomimic/square/mh/low_dim_v15.hdf5",
                               "http://127.0.0.1:9/v1.5/square/mh/low_dim_v15.hdf5",
                               "python scripts/generate_robomimic_demos.py --task square --quality mh --num-demos 200",
                               "--dataset-path")
    assert "shared" not in error  # only data/ in the working directory and beside the script (both in home here)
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


def lift_env_args(lift_hdf5) -> dict:
    with h5py.File(lift_hdf5, "r") as f:
        return json.loads(f["data"].attrs["env_args"])


def test_observation_and_replay_in_robosuite(rm, lift_hdf5):
    """RobosuiteEnv, the gymnasium env the evaluation steps, gives the dataset's observations, and the recorded
    actions_abs, converted to the policy's 10 dims and back, replay to success along the recorded states: each step
    terminates, with reward 1 and info["success"], exactly where the file recorded the task solved (its rewards)."""
    with h5py.File(lift_hdf5, "r") as f:
        demo = f["data/demo_0"]
        states, actions, model_file = demo["states"][()], demo["actions_abs"][()], demo.attrs["model_file"]
        obs, solved = np.concatenate([demo["obs"][k][()] for k in LIFT_KEYS], axis=1), demo["rewards"][()] == 1
    env = rm.RobosuiteEnv(lift_env_args(lift_hdf5), LIFT_KEYS, 19, 7)
    assert env.env is None  # robosuite's env is built at the first reset, in the vector env's worker process
    try:
        env.reset(seed=0)
        reset_to_demo(env.env, model_file, states[0])
        np.testing.assert_allclose(rm.obs_to_vector(env.env._get_observations(force_update=True), LIFT_KEYS), obs[0],
                                   atol=1e-5)
        replayed = rm.policy_to_env_action(rm.env_to_policy_action(actions))
        worst_qpos, worst_obs, terminated_at = 0.0, 0.0, []
        for t, action in enumerate(replayed):
            step_obs, reward, terminated, truncated, info = env.step(action)
            assert step_obs.dtype == np.float32 and env.observation_space.contains(step_obs)
            assert reward == float(terminated) and info == {"success": terminated} and not truncated
            terminated_at.append(terminated)
            if t + 1 < len(states):
                qpos = env.env.sim.get_state().flatten()[1:1 + env.env.sim.model.nq]
                worst_qpos = max(worst_qpos, np.abs(qpos - states[t + 1, 1:1 + env.env.sim.model.nq]).max())
                worst_obs = max(worst_obs, np.abs(step_obs - obs[t + 1]).max())
        assert solved.any() and terminated_at == solved.tolist()
        assert worst_qpos < 1e-3 and worst_obs < 1e-2, (worst_qpos, worst_obs)
    finally:
        env.close()


def test_seeded_reset_starts_the_same_episode_in_any_env(rm, lift_hdf5):
    """reset(seed=s) of RobosuiteEnv starts the episode that a fresh robosuite env starts at its first reset with its
    generator seeded with s (seed_env), whatever episodes the env played before: so an episode seed gives the same
    start in whichever worker process plays it. Another seed starts another episode."""
    env_args = lift_env_args(lift_hdf5)
    env, fresh = rm.RobosuiteEnv(env_args, LIFT_KEYS, 19, 7), rm.make_env(env_args)
    try:
        env.reset(seed=8)
        for _ in range(3):
            env.step(ABOVE_THE_TABLE)
        starts = [env.reset(seed=seed)[0] for seed in (7, 8, 7)]
        rm.seed_env(fresh, 7)
        np.testing.assert_array_equal(starts[0], rm.obs_to_vector(fresh.reset(), LIFT_KEYS))
        np.testing.assert_array_equal(starts[0], starts[2])
        assert np.abs(starts[0] - starts[1]).max() > 1e-3
        assert starts[0].dtype == np.float32 and env.observation_space.contains(starts[0])
    finally:
        env.close()
        fresh.close()


def test_episode_guard_ends_an_episode_at_a_simulator_error(rm, lift_hdf5):
    """EpisodeGuard around RobosuiteEnv: a step whose simulator raises ends the episode (terminated, the last good
    observation, the error's first line in info["error"]); the ended episode is not stepped again, and the next reset
    starts a normal episode. An env that cannot be built fails its reset the same way."""
    guard = rm.EpisodeGuard(rm.RobosuiteEnv(lift_env_args(lift_hdf5), LIFT_KEYS, 19, 7))
    try:
        guard.reset(seed=0)
        good, *_ = guard.step(ABOVE_THE_TABLE)
        robosuite_step, calls = guard.env.env.step, []

        def unstable(action):
            calls.append(action)
            raise ValueError("MuJoCo is unstable\nat time 1.0")

        guard.env.env.step = unstable
        for _ in range(2):
            obs, reward, terminated, truncated, info = guard.step(ABOVE_THE_TABLE)
            np.testing.assert_array_equal(obs, good)
            assert (reward, terminated, truncated) == (0.0, True, False)
            assert info == {"error": "ValueError: MuJoCo is unstable"}
        assert len(calls) == 1  # the ended episode's second step did not reach the simulator
        guard.env.env.step = robosuite_step
        start, info = guard.reset(seed=0)
        assert info == {} and np.abs(start - good).max() > 0
        assert guard.step(ABOVE_THE_TABLE)[2:] == (False, False, {"success": False})
    finally:
        guard.close()
    broken = rm.EpisodeGuard(rm.RobosuiteEnv({"env_name": "NoSuchRobosuiteEnv", "type": 1, "env_kwargs": {}},
                                             LIFT_KEYS, 19, 7))
    obs, info = broken.reset(seed=0)
    assert obs.shape == (19,) and not obs.any() and "NoSuchRobosuiteEnv" in info["error"]
    assert broken.step(ABOVE_THE_TABLE)[2] is True


ABOVE_THE_TABLE = np.array([-0.1, 0.0, 1.0, np.pi, 0.0, 0.0, -1.0])  # an absolute action: gripper down, open


@pytest.fixture
def two_lift_envs(rm, lift_hdf5):
    """Two Lift env processes as evaluate() builds them (gymnasium's AsyncVectorEnv, forkserver, autoreset off), each
    reset once (so each has built its env)."""
    env_args, guard, adapter = lift_env_args(lift_hdf5), rm.EpisodeGuard, rm.RobosuiteEnv
    envs = gym.vector.AsyncVectorEnv(
        [lambda: guard(gym.wrappers.TimeLimit(adapter(env_args, LIFT_KEYS, 19, 7), 10)) for _ in range(2)],
        context="forkserver", autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    try:
        obs, info = rm.vector_call(envs, "reset", seed=[100000, 100001])
        assert obs.shape == (2, 19) and "error" not in info
        yield envs
    finally:
        for process in envs.processes:  # whatever a test left stopped or running
            if process.is_alive():
                process.kill()
        envs.close(terminate=True)


def assert_one_line_about_a_worker(exc, method: str):
    message = str(exc)
    assert "\n" not in message
    assert f"an evaluation env process stopped or hung in {method}" in message and "--num-envs" in message, message


def test_a_killed_env_process_is_one_line(rm, two_lift_envs):
    """An env process killed mid-episode (as the out-of-memory killer does) ends the evaluation with one line that
    suggests --num-envs (the run's checkpoint of that step was written before, for --resume), and takes the other
    env process down with it."""
    envs = two_lift_envs
    envs.processes[1].kill()
    envs.processes[1].join()
    with pytest.raises(rm.UserError) as exc:
        rm.vector_call(envs, "step", np.stack([ABOVE_THE_TABLE] * 2))
    assert_one_line_about_a_worker(exc.value, "step")
    assert envs.closed and not any(p.is_alive() for p in envs.processes)


def test_a_stopped_env_process_is_one_line_after_the_reply_timeout(rm, two_lift_envs, monkeypatch):
    """A worker that stops answering (here: stopped with SIGSTOP) is given up after REPLY_TIMEOUT_S with one line,
    instead of hanging the training run, and no env process is left behind. A rescue timer kills the stopped worker
    after 30 s, so that a vector_call that waits for it fails this test instead of hanging the suite."""
    import signal
    import threading

    envs = two_lift_envs
    assert rm.REPLY_TIMEOUT_S >= 60  # the default leaves a slow reset (which builds the env) alone
    monkeypatch.setattr(rm, "REPLY_TIMEOUT_S", 2)  # a step takes milliseconds
    stopped = envs.processes[1]
    os.kill(stopped.pid, signal.SIGSTOP)
    rescued = threading.Event()

    def rescue():
        rescued.set()
        os.kill(stopped.pid, signal.SIGKILL)

    timer = threading.Timer(30, rescue)
    timer.start()
    try:
        with pytest.raises(rm.UserError) as exc:
            rm.vector_call(envs, "step", np.stack([ABOVE_THE_TABLE] * 2))
    finally:
        timer.cancel()
    assert not rescued.is_set(), "vector_call waited for the stopped worker until the rescue timer killed it"
    assert_one_line_about_a_worker(exc.value, "step")
    assert "TimeoutError" in str(exc.value)
    stopped.join(timeout=10)
    assert envs.closed and not any(p.is_alive() for p in envs.processes)


def test_an_evaluation_where_every_episode_errors_fails_loudly(rm):
    """A systematic failure (here: an env that cannot be built, in every worker) must not become a 0.0 success
    rate."""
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
def test_train_save_resume_matches_uninterrupted_run_and_evaluate_checkpoint(rm, script, lift_hdf5, tmp_path):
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
    # benchmarks/evaluate_checkpoint.py needs no dataset: the env comes from the checkpoint's env_args, every flag
    # defaults to the run's own (here --dataset-path points nowhere, and no data/ is in the working directory);
    # video when a renderer works. Not for the UNet, whose evaluate is DiT1dLnet's text (test_twins.py) and whose
    # checkpoints go through the tool in test_runs.py: the CI's time is better spent elsewhere
    if script == "diffusion_policy_unet_robomimic":
        return
    elsewhere = tmp_path / "no_data"
    elsewhere.mkdir()
    checkpoint = run_dir / "checkpoint.pt"
    proc = run_script("evaluate_checkpoint", [checkpoint, "--dataset-path", "/nonexistent.hdf5", "--capture-video",
                                              "--video-episodes", "1"], cwd=elsewhere, tiny=False,
                      script_dir=REPO / "benchmarks")
    assert proc.returncode == 0, proc.stderr
    assert "step=4 score=" in proc.stdout
    eval_dir = only_run_dir(elsewhere)
    assert eval_dir.name.startswith(f"lift-ph__{script}__5__") and eval_dir.name.endswith("__eval")
    evaluated = json.loads((eval_dir / "eval.json").read_text())
    [again] = evaluated["evaluations"]
    assert again["step"] == 4 and again["errors"] == {} and again["checkpoint"] == str(checkpoint.resolve())
    assert evaluated["dataset"] == report["dataset"]  # the checkpoint's training data, though none is in reach
    # it repeats the run's own last evaluation episode for episode, down to the final states, which tell two
    # policies apart where 10-step episodes all fail: the step-2 and step-4 policies end elsewhere
    final = [e["final_obs"] for e in report["evaluations"]]
    last = report["evaluations"][-1]
    assert (again["seeds"], again["scores"], again["successes"]) == (last["seeds"], last["scores"], last["successes"])
    assert again["final_obs"] == final[-1]
    assert len(final[-1]) == 1 and len(final[-1][0]) == 19
    assert np.abs(np.array(final[0]) - np.array(final[1])).max() > 1e-6
    videos = list((eval_dir / "videos").glob("*.mp4")) if (eval_dir / "videos").exists() else []
    assert [v.name for v in videos] == ["episode_100000.mp4"] or "no offscreen renderer works" in proc.stderr
