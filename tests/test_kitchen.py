"""Franka Kitchen: the scripted expert's dataset in the Minari layout (the generator, --validate, Minari itself reads
it), the action conversions against MuJoCo's own servo targets, the evaluation env on the real FrankaKitchen-v1 (its
task reports, EpisodeGuard at a simulator error and after an episode's end, the vector env's evaluation replaying the
expert's joint targets, a dead or hung worker), p_i and tasks / 7 from known task lists, the loader's checks and
lookup order, and tiny train/save/resume runs of each kitchen script whose checkpoints
benchmarks/evaluate_checkpoint.py evaluates again without the dataset."""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py  # required packages are imported, not importorskip-ed: a broken install fails loudly
import minari
import numpy as np
import pytest
import torch

from conftest import (NET_TINY, REPO, assert_clean_error, assert_same_weights, load_script, only_run_dir, run_inline,
                      run_script)

SCRIPT = "dit1dlnet_kitchen"
KITCHEN_SCRIPTS = (SCRIPT, "diffusion_policy_unet_kitchen", "diffusion_bc_kitchen")
NETWORK_NAME = {SCRIPT: "DiT1dLnet", "diffusion_policy_unet_kitchen": "ConditionalUnet1D",
                "diffusion_bc_kitchen": "DiffusionBCNet"}
ACTION_SPACE = {SCRIPT: "position", "diffusion_policy_unet_kitchen": "position", "diffusion_bc_kitchen": "velocity"}
GENERATOR = REPO / "scripts" / "generate_kitchen_demos.py"
DATASET_ID = "dit1dlnet/kitchen-complete-v0"
# Tiny flags for every subprocess run: 4 steps, one 10-step episode, tiny networks with 3 DDPM steps.
TINY = ["--batch-size", "8", "--total-steps", "4", "--eval-every", "2", "--eval-episodes", "1", "--num-envs", "1",
        "--max-episode-steps", "10", "--num-threads", "1", "--log-every", "1"]
TINY_NET = {SCRIPT: [*NET_TINY["dit1dlnet_pusht"], "--diffusion-steps", "3"],
            "diffusion_policy_unet_kitchen": [*NET_TINY["diffusion_policy_unet"], "--diffusion-steps", "3"],
            "diffusion_bc_kitchen": NET_TINY["diffusion_bc"]}
each_script = pytest.mark.parametrize("script", KITCHEN_SCRIPTS)


def run(args: list, cwd, tiny: bool = True, script: str = SCRIPT, inline: bool = False,
        **kwargs) -> subprocess.CompletedProcess:
    """The script as a subprocess, or in this process (conftest.run_inline) for a run that stops at bad input."""
    return (run_inline if inline else run_script)(script, [*((TINY + TINY_NET[script]) if tiny else []), *args], cwd,
                                                  tiny=False, **kwargs)


def generate(args: list, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(GENERATOR), *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="session")
def kit():
    return load_script(SCRIPT)


@pytest.fixture(scope="session")
def minari_root(tmp_path_factory) -> Path:
    """A Minari datasets folder holding two short generated episodes (the light switch; seeds 0 and 1)."""
    root = tmp_path_factory.mktemp("minari")
    proc = generate(["--num-demos", "2", "--tasks", "light switch", "--out", root / DATASET_ID])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "kept 2 / 2 attempts: expert success rate 1.000 (per task: light switch 2/2)" in proc.stdout
    return root


@pytest.fixture(scope="session")
def dataset(minari_root) -> Path:
    return minari_root / DATASET_ID


def episodes(dataset: Path) -> list:
    with h5py.File(dataset / "data" / "main_data.hdf5", "r") as f:
        return [{"seed": int(f[name].attrs["seed"]), "tasks": json.loads(f[name].attrs["tasks"]),
                 "actions": f[name]["actions"][()], "obs": f[name]["observations/observation"][()],
                 "joint_target": f[name]["infos/joint_target"][()],
                 "terminations": f[name]["terminations"][()], "truncations": f[name]["truncations"][()]}
                for name in sorted(f, key=lambda k: int(k.split("_")[1]))]


# ----------------------------------------------------------------------------------------------------- the dataset
def test_the_generated_dataset_has_the_minari_layout_and_replays(dataset):
    metadata = json.loads((dataset / "data" / "metadata.json").read_text())
    assert metadata["dataset_id"] == DATASET_ID and metadata["total_episodes"] == 2
    assert metadata["data_format"] == "hdf5" and metadata["minari_version"] == minari.__version__
    assert metadata["expert_success_rate"] == 1.0 and metadata["attempts"] == 2
    spec = json.loads(metadata["env_spec"])
    assert spec["id"] == "FrankaKitchen-v1" and spec["max_episode_steps"] == 280
    assert spec["kwargs"]["tasks_to_complete"] == ["microwave", "kettle", "light switch", "slide cabinet"]
    eps = episodes(dataset)
    assert [e["seed"] for e in eps] == [0, 1] and all(e["tasks"] == ["light switch"] for e in eps)
    assert metadata["total_steps"] == sum(len(e["actions"]) for e in eps)
    for e in eps:
        T = len(e["actions"])
        assert 20 < T < 120 and e["obs"].shape == (T + 1, 59) and e["joint_target"].shape == (T + 1, 9)
        # one planned task of the env's four: the episode stops at its completion, truncated, not terminated
        assert not e["terminations"].any() and e["truncations"].tolist() == [False] * (T - 1) + [True]
        # the light switch joint (object qpos 17 - 9 = obs 18 + 8) ends within 0.3 of its goal, -0.69
        assert e["obs"][-1, 26] < -0.39
        # no saturated commands: the expert keeps every action inside (-1, 1)
        assert np.abs(e["actions"]).max() < 0.999
    proc = generate(["--validate", dataset])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "replay success rate 1.000 (2/2), max observation deviation 0.00e+00" in proc.stdout


def test_minari_reads_the_dataset_and_recovers_the_env(minari_root, dataset, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    data = minari.load_dataset(DATASET_ID)
    assert data.total_episodes == 2 and data.total_steps == sum(len(e["actions"]) for e in episodes(dataset))
    for read, written in zip(data.iterate_episodes(), episodes(dataset)):
        np.testing.assert_array_equal(read.actions, written["actions"])
        np.testing.assert_array_equal(read.observations["observation"], written["obs"])
        np.testing.assert_array_equal(read.infos["joint_target"], written["joint_target"])
    env = data.recover_environment()
    assert env.spec.id == "FrankaKitchen-v1"
    obs, _ = env.reset(seed=episodes(dataset)[0]["seed"])
    np.testing.assert_array_equal(obs["observation"], episodes(dataset)[0]["obs"][0])
    env.close()


def test_validate_fails_when_the_actions_no_longer_solve_the_task(dataset, tmp_path):
    damaged = tmp_path / "damaged"
    shutil.copytree(dataset, damaged)
    with h5py.File(damaged / "data" / "main_data.hdf5", "a") as f:
        f["episode_1/actions"][...] = 0.0  # the arm sags instead of pushing the switch
    proc = generate(["--validate", damaged])
    assert proc.returncode == 2
    assert "episode_0: " in proc.stdout and "replay completes them: True" in proc.stdout
    assert "error: 1 of 2 episodes no longer complete their tasks" in proc.stderr


def test_generator_rejects_tasks_it_has_no_expert_for(tmp_path):
    proc = generate(["--num-demos", "1", "--tasks", "hinge cabinet", "--out", tmp_path / "x"])
    assert proc.returncode == 2 and "error: no scripted expert for hinge cabinet" in proc.stderr
    assert not (tmp_path / "x").exists()


def test_max_steps_keeps_only_episodes_that_fit_and_sets_the_env_spec(dataset, tmp_path):
    """--max-steps filters the attempts by their length and becomes the dataset's step limit: the fixture's light
    switch episodes are kept under their own length plus 10, with that limit in the env_spec, and fail under one step
    less than the shorter one (the same seed, the same episode)."""
    lengths = [len(e["actions"]) for e in episodes(dataset)]
    fits = generate(["--num-demos", "1", "--tasks", "light switch", "--max-steps", lengths[0] + 10,
                     "--out", tmp_path / "fits"])
    assert fits.returncode == 0, fits.stdout + fits.stderr
    metadata = json.loads((tmp_path / "fits" / "data" / "metadata.json").read_text())
    assert json.loads(metadata["env_spec"])["max_episode_steps"] == lengths[0] + 10
    assert metadata["total_steps"] == lengths[0]
    short = generate(["--num-demos", "1", "--max-attempts", "1", "--tasks", "light switch", "--max-steps",
                      lengths[0] - 1, "--out", tmp_path / "short"])
    assert short.returncode == 2 and "error: only 0 of 1 demos succeeded within 1 attempts" in short.stderr
    assert not (tmp_path / "short" / "data").exists()


def test_joint_targets_are_the_envs_own_servo_commands(kit, dataset):
    """infos/joint_target is MuJoCo's ctrl after each step (an independent record of what the env did with the
    action); the script's position targets q_obs + 2 dt a equal it wherever the env's joint-limit clip is inactive,
    and converting them back with the observation gives the action again."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    bounds = gym.make("FrankaKitchen-v1").unwrapped.robot_env.robot_pos_bound[:9]
    for e in episodes(dataset):
        obs, a, ctrl = e["obs"][:-1], e["actions"], e["joint_target"][1:]
        target = kit.env_to_policy_action(a, obs, "position")
        np.testing.assert_allclose(np.clip(target, bounds[:, 0], bounds[:, 1]), ctrl, atol=1e-12)
        np.testing.assert_allclose(kit.policy_to_env_action(target, obs, "position"), a, atol=1e-12)
        np.testing.assert_array_equal(kit.env_to_policy_action(a, obs, "velocity"), a)
        assert kit.DT == 0.08 and kit.policy_to_env_action(obs[:, :9] + 1.0, obs, "position").max() == 1.0


def test_positions_observation_is_the_simulators_joint_and_object_positions(kit):
    """--obs-type positions keeps, of FrankaKitchen-v1's 59-dim observation, exactly MuJoCo's qpos: the 9 robot
    joints and the 21 object joints (read here from the simulator itself, with the observation noise off)."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env = gym.make("FrankaKitchen-v1", robot_noise_ratio=0.0, object_noise_ratio=0.0)
    try:
        obs = env.reset(seed=0)[0]["observation"]
        for _ in range(3):
            obs = env.step(env.action_space.sample())[0]["observation"]
        qpos, qvel = env.unwrapped.data.qpos, env.unwrapped.data.qvel
        assert obs.shape == (kit.OBS_DIM,) and qpos.shape == (30,)
        np.testing.assert_array_equal(kit.policy_obs(obs, "positions"), qpos)
        np.testing.assert_array_equal(kit.policy_obs(obs[None, None], "positions"), qpos[None, None])
        assert np.abs(qvel).max() > 0  # the velocities it drops are not zero
        assert kit.policy_obs(obs, "full") is obs
    finally:
        env.close()


# ------------------------------------------------------------------------------------------------ the evaluation env
# env_args as a dataset gives them, here with the default noise and one task (make_env asks for all 7)
ENV_ARGS = {"env_name": "FrankaKitchen-v1", "env_kwargs": {"tasks_to_complete": ["light switch"]}}


def put_at_goal(env, *tasks):
    """Move the objects of `tasks` to their goal poses in the simulator, so the next step completes them."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    for task in tasks:
        env.unwrapped.data.qpos[OBS_ELEMENT_INDICES[task]] = OBS_ELEMENT_GOALS[task]


def test_the_real_env_reports_each_task_once_in_order_and_ends_at_all_seven(kit):
    """make_eval_env is the dataset's FrankaKitchen-v1 with all 7 tasks and our step limit, observed as its 59-dim
    `observation`. Its info["episode_task_completions"], which the evaluation counts, lists each completed task
    once, in the order completed; the 7th ends the episode (terminated), and EpisodeGuard then repeats that last
    step without stepping the simulator."""
    env = kit.EpisodeGuard(kit.make_eval_env(ENV_ARGS, 10))
    try:
        assert env.observation_space.shape == (kit.OBS_DIM,) and env.spec.max_episode_steps == 10
        obs, info = env.reset(seed=0)
        assert obs.shape == (59,) and obs.dtype == np.float32 and info["episode_task_completions"] == []
        assert env.unwrapped.tasks_to_complete == set(kit.ALL_TASKS)  # not the dataset's one task
        completed = []
        for tasks in (["microwave"], ["kettle"], []):  # the microwave stays open: it still counts once
            put_at_goal(env, *tasks)
            obs, _, terminated, truncated, info = env.step(np.zeros(9))
            completed += tasks
            assert info["episode_task_completions"] == completed and not (terminated or truncated)
        put_at_goal(env, *kit.ALL_TASKS)
        last = env.step(np.zeros(9))
        tasks = last[4]["episode_task_completions"]
        assert last[2] and tasks[:2] == ["microwave", "kettle"] and sorted(tasks) == sorted(kit.ALL_TASKS)
        data = env.unwrapped.data
        time_, qpos = data.time, data.qpos.copy()
        assert env.step(np.ones(9)) is last and data.time == time_ and np.array_equal(data.qpos, qpos)
    finally:
        env.close()


def test_episode_guard_ends_an_episode_at_a_simulator_error_and_steps_it_no_more(kit, monkeypatch):
    """On the real FrankaKitchen-v1: a MuJoCo error in a step ends the episode, terminated, with the last good
    observation and the error in info["error"]; later steps return that step again and leave the simulator alone
    (no mj_step, the same data.time and qpos); the next reset starts a good episode. An error in reset ends the
    episode before it starts, and an episode ended by the step limit is not stepped either."""
    import mujoco

    real_step, real_forward = mujoco.mj_step, mujoco.mj_forward
    calls, broken = [], set()

    def mj_step(model, data, *args, **kwargs):
        calls.append(data.time)
        if "step" in broken:
            raise mujoco.FatalError("mj_stackAlloc: insufficient memory")
        return real_step(model, data, *args, **kwargs)

    def mj_forward(model, data):
        if "reset" in broken:
            raise mujoco.FatalError("Nan, Inf or huge value in QACC")
        return real_forward(model, data)

    monkeypatch.setattr(mujoco, "mj_step", mj_step)  # what gymnasium's MujocoEnv calls
    monkeypatch.setattr(mujoco, "mj_forward", mj_forward)
    env = kit.EpisodeGuard(kit.make_eval_env(ENV_ARGS, 280))
    data = env.unwrapped.data
    try:
        env.reset(seed=0)
        good = env.step(np.zeros(9))
        assert len(calls) == 1 and good[4]["episode_task_completions"] == []
        broken.add("step")
        obs, reward, terminated, truncated, info = failed = env.step(np.full(9, 0.5))
        assert obs is good[0] and terminated and not truncated and reward == 0.0
        assert info == {"error": "FatalError: mj_stackAlloc: insufficient memory"}
        broken.clear()
        time_, qpos, n_calls = data.time, data.qpos.copy(), len(calls)
        for action in (np.ones(9), -np.ones(9)):
            assert env.step(action) is failed
        assert len(calls) == n_calls and data.time == time_ and np.array_equal(data.qpos, qpos)
        obs, info = env.reset(seed=0)  # a new episode steps again
        assert data.time == 0.0 and "error" not in info
        assert not env.step(np.zeros(9))[2] and len(calls) == n_calls + 1 and data.time > 0
        broken.add("reset")
        obs, info = env.reset(seed=1)
        assert np.array_equal(obs, np.zeros(59, np.float32)) and info == {"error": "FatalError: Nan, Inf or huge "
                                                                          "value in QACC"}
        broken.clear()
        assert env.step(np.zeros(9))[2:] == (True, False, info) and len(calls) == n_calls + 1
    finally:
        env.close()
    short = kit.EpisodeGuard(kit.make_eval_env(ENV_ARGS, 2))
    try:
        short.reset(seed=0)
        assert not short.step(np.zeros(9))[3]
        last = short.step(np.zeros(9))
        assert last[3] and len(calls) == n_calls + 3  # truncated at the step limit of 2
        assert short.step(np.zeros(9)) is last and len(calls) == n_calls + 3
    finally:
        short.close()


class ReplaySampler:
    """In place of the DDPM's sampler: each chunk holds, for every episode the evaluation plans, the dataset's joint
    targets of the steps it will execute (held at the last one after the episode's end); it records what the
    evaluation asked it."""

    def __init__(self, targets: list, planned, obs_steps: int, action_steps: int, rollout_steps: int):
        self.targets, self.planned, self.obs_steps, self.action_steps = targets, planned, obs_steps, action_steps
        self.rollout_steps, self.inputs = rollout_steps, []

    def sample(self, model, obs, horizon, action_dim, generator, denoise_step=None):
        t = len(self.inputs) * self.action_steps  # env steps taken before this chunk
        self.inputs.append(obs.numpy().copy())
        chunk = torch.zeros(len(obs), horizon, action_dim, dtype=torch.float64)
        if t < self.rollout_steps:  # not one of the batch-1 latency calls after the rollout
            for i in self.planned(t):  # row i is env i: every env is planned, the ended ones' plans are not executed
                for j in range(self.action_steps):
                    target = self.targets[i][min(t + j + 1, len(self.targets[i]) - 1)]
                    chunk[i, self.obs_steps - 1 + j] = torch.from_numpy(target)
        return chunk


def test_evaluate_replays_the_expert_on_the_real_env_and_an_error_keeps_the_tasks_it_had(kit, dataset, monkeypatch,
                                                                                        capsys):
    """evaluate as a run calls it (gymnasium's AsyncVectorEnv of EpisodeGuard(make_eval_env) workers, the dataset's
    env_args), with the recorded episodes' seeds and a sampler that plans their joint targets: the seeded resets
    give the recorded first observations, the replayed targets complete the light switch again, with the recorded
    final observation. A simulator error injected in the shorter episode after its last recorded step ends it with
    the task it had and its last good observation, logged by its seed; its env is still planned (the batch keeps
    its shape) but no longer stepped, while the other episode runs to the step limit. (The video path is covered by
    the run test: MuJoCo's software renderer takes seconds a frame.)"""
    import gymnasium as gym
    import mujoco

    env_args = kit.load_minari_hdf5(str(dataset / "data" / "main_data.hdf5"))["env_args"]
    eps = episodes(dataset)
    seeds, lengths = [e["seed"] for e in eps], [len(e["actions"]) for e in eps]
    assert seeds[1] == seeds[0] + 1 and lengths[0] != lengths[1]  # evaluate's seeds are eval_seed + i
    short, long = int(np.argmin(lengths)), int(np.argmax(lengths))
    fail_seed, fail_after = seeds[short], lengths[short]
    make_eval_env = kit.make_eval_env

    class FailsAfter(gym.Wrapper):  # in the worker: a simulator error at step fail_after + 1 of episode fail_seed
        def reset(self, *, seed=None, options=None):
            self.episode, self.steps = seed, 0
            return self.env.reset(seed=seed, options=options)

        def step(self, action):
            self.steps += 1
            if self.episode == fail_seed and self.steps > fail_after:
                raise mujoco.FatalError("injected: the simulation is unstable")
            return self.env.step(action)

    monkeypatch.setattr(kit, "make_eval_env", lambda *a: FailsAfter(make_eval_env(*a)))
    args = kit.Args(eval_episodes=2, num_envs=2, eval_seed=seeds[0], max_episode_steps=lengths[long], horizon=16,
                    obs_steps=2, action_steps=8, action_space="position", obs_type="full")
    def planned(t: int) -> list:  # the episodes still running after t steps: the failed one ends at step t + 1
        return [i for i in range(2) if i != short or t <= fail_after]

    sampler = ReplaySampler([e["joint_target"] for e in eps], planned, 2, 8, lengths[long])
    identity = {k: kit.Normalizer(-torch.ones(d), torch.ones(d)) for k, d in (("obs", 59), ("action", 9))}
    result = kit.evaluate(torch.nn.Identity(), identity, sampler, env_args, args, torch.device("cpu"))
    np.testing.assert_allclose(sampler.inputs[0], np.stack([np.stack([e["obs"][0]] * 2) for e in eps]), atol=1e-6)
    rounds = range(0, lengths[long], 8)
    assert [len(x) for x in sampler.inputs] == [2] * len(rounds) + [1] * 5  # every env, each round
    assert [len(planned(t)) for t in rounds][-1] == 1  # the failed episode left the plan before the end
    assert result["seeds"] == seeds and result["tasks"] == [["light switch"], ["light switch"]]
    assert result["errors"] == {str(fail_seed): "FatalError: injected: the simulation is unstable"}
    assert capsys.readouterr().out.count("simulator error") == 1  # logged once, not at each later step
    assert result["scores"] == [0.25, 0.25] and result["p1"] == 1.0 and result["p2"] == 0.0
    np.testing.assert_allclose(result["final_obs"], [e["obs"][-1] for e in eps], atol=1e-3)


@pytest.mark.parametrize("how", [
    "killed between steps",
    "killed in a step",
    "hangs in a step"])
def test_vector_call_ends_the_evaluation_with_one_line_when_a_worker_dies_or_hangs(kit, monkeypatch, how):
    """A worker of the real env that dies (as when the out-of-memory killer picks it) or hangs in a step past
    REPLY_TIMEOUT_S ends the evaluation with one UserError line (main prints it and exits), its workers stopped."""
    import gymnasium as gym

    class Misbehaves(gym.Wrapper):
        def step(self, action):
            if action[0] == 0.5:
                os._exit(1)
            if action[0] == 0.25:
                time.sleep(60)
            return self.env.step(action)

    guard, make_eval_env = kit.EpisodeGuard, kit.make_eval_env  # the functions travel to the worker, not the module
    monkeypatch.setattr(kit, "REPLY_TIMEOUT_S", 2)
    envs = gym.vector.AsyncVectorEnv([lambda: guard(Misbehaves(make_eval_env(ENV_ARGS, 280)))], context="forkserver",
                                     autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    try:
        kit.vector_call(envs, "reset", seed=[0])
        assert kit.vector_call(envs, "step", np.zeros((1, 9)))[0].shape == (1, 59)
        action = np.zeros((1, 9))
        if how == "killed between steps":
            envs.processes[0].kill()
            envs.processes[0].join()
        action[0, 0] = 0.5 if how == "killed in a step" else 0.25 if how == "hangs in a step" else 0.0
        with pytest.raises(kit.UserError) as error:
            kit.vector_call(envs, "step", action)
        message = str(error.value)
        assert message.startswith("an evaluation env process stopped or hung in step (") and "\n" not in message
        assert message.endswith("); if the machine ran out of memory, lower --num-envs")
        assert envs.closed and not envs.processes[0].is_alive()
    finally:
        if not envs.closed:  # vector_call did not stop them: stop them here, and keep __del__ from trying again
            for process in envs.processes:
                process.kill()
                process.join()
            for pipe in envs.parent_pipes:
                pipe.close()
            envs.closed = True


def test_p_i_and_the_score_from_known_task_lists(kit):
    tasks = [[], ["kettle"], ["microwave", "kettle"], ["microwave", "kettle", "light switch", "slide cabinet"],
             ["microwave", "kettle", "light switch", "slide cabinet", "hinge cabinet"]]
    metrics = kit.task_metrics(tasks)
    assert [metrics[f"p{i}"] for i in range(1, 8)] == [0.8, 0.6, 0.4, 0.4, 0.2, 0.0, 0.0]
    assert metrics["score"] == pytest.approx((0.8 + 0.6 + 0.4 + 0.4) / 4)
    # the per-episode scores min(n, 4) / 4 average to the same score
    assert np.mean([min(len(t), 4) / 4 for t in tasks]) == pytest.approx(metrics["score"])


def test_tasks_over_7_from_known_task_lists(kit):
    """Diffusion Policy's metric beside the paper's score: the mean over episodes of distinct completed tasks / 7.
    A task reported twice counts once, in it and in p_i."""
    tasks = [[], ["kettle"], ["microwave", "kettle", "microwave"], list(kit.ALL_TASKS),
             ["microwave", "kettle", "light switch"]]
    metrics = kit.task_metrics(tasks)
    assert metrics["tasks_over_7"] == pytest.approx((0 + 1 + 2 + 7 + 3) / 7 / 5)  # 13/35
    assert [metrics[f"p{i}"] for i in range(1, 8)] == [0.8, 0.6, 0.4, 0.2, 0.2, 0.2, 0.2]
    assert metrics["score"] == pytest.approx((0.8 + 0.6 + 0.4 + 0.2) / 4)  # 0.5: the two metrics differ


# -------------------------------------------------------------------------------------------------------- the loader
def test_loader_matches_the_file(kit, dataset):
    eps = episodes(dataset)
    data = kit.load_minari_hdf5(str(dataset / "data" / "main_data.hdf5"), "position")
    np.testing.assert_array_equal(data["episode_ends"], np.cumsum([len(e["actions"]) for e in eps]))
    np.testing.assert_allclose(data["obs"], np.concatenate([e["obs"][:-1] for e in eps]), atol=1e-6)
    np.testing.assert_allclose(data["action"], np.concatenate([e["obs"][:-1, :9] + 0.16 * e["actions"] for e in eps]),
                               atol=1e-6)
    velocity = kit.load_minari_hdf5(str(dataset / "data" / "main_data.hdf5"), "velocity")
    np.testing.assert_allclose(velocity["action"], np.concatenate([e["actions"] for e in eps]), atol=1e-6)


def damaged_copy(dataset: Path, dst: Path, damage=None, metadata=None) -> Path:
    shutil.copytree(dataset, dst)
    if damage is not None:
        with h5py.File(dst / "data" / "main_data.hdf5", "a") as f:
            damage(f)
    if metadata is not None:
        meta = json.loads((dst / "data" / "metadata.json").read_text())
        metadata(meta)
        (dst / "data" / "metadata.json").write_text(json.dumps(meta))
    return dst


def _replace(f, key, value):
    del f[key]
    f[key] = value


@pytest.mark.parametrize("damage,metadata,fragments", [
    (lambda f: _replace(f, "episode_0/actions", f["episode_0/actions"][:, :7]), None,
     ["'episode_0/actions' has shape", "expected (T, 9)"]),
    (lambda f: _replace(f, "episode_1/observations/observation", f["episode_1/observations/observation"][:-2]),
     None, ["'episode_1/observations/observation' has shape", "one row per action and the final one"]),
    (lambda f: _replace(f, "episode_0/observations/observation", f["episode_0/observations/observation"][:, :40]),
     None, ["'episode_0/observations/observation' has shape", "FrankaKitchen-v1's 59 dims"]),
    (lambda f: f["episode_0/actions"].__setitem__((3, 2), np.nan), None, ["'episode_0/actions' contains NaN"]),
    (lambda f: f["episode_1"].__delitem__("actions"), None, ["has no 'episode_1/actions'"]),
    (None, lambda m: m.__setitem__("env_spec", json.dumps({"id": "HalfCheetah-v5", "kwargs": {}})),
     ["holds HalfCheetah-v5 data, not FrankaKitchen-v1"]),
    (None, lambda m: m.__delitem__("env_spec"), ["has no env_spec", "is not a Minari dataset"]),
])
def test_a_damaged_dataset_is_one_clean_error_line(dataset, tmp_path, damage, metadata, fragments):
    path = damaged_copy(dataset, tmp_path / "damaged", damage, metadata)
    proc = run(["--dataset-path", path], cwd=tmp_path, inline=True)
    assert_clean_error(proc, *fragments)
    assert not (tmp_path / "runs").exists()


def test_not_a_dataset_and_no_dataset_anywhere(tmp_path):
    bogus = tmp_path / "bogus"
    (bogus / "data").mkdir(parents=True)
    (bogus / "data" / "main_data.hdf5").write_text("not an hdf5 file")
    (bogus / "data" / "metadata.json").write_text(json.dumps({"env_spec": json.dumps({"id": "FrankaKitchen-v1"})}))
    assert_clean_error(run(["--dataset-path", bogus], cwd=tmp_path, inline=True), "main_data.hdf5",
                       "not a readable HDF5 file")
    assert_clean_error(run(["--dataset-path", tmp_path / "nothing"], cwd=tmp_path, inline=True),
                       "neither a main_data.hdf5")
    # a copy of the script with no data/ beside it and an empty Minari folder: the error says how to get data
    home = tmp_path / "project"
    home.mkdir()
    shutil.copyfile(REPO / f"{SCRIPT}.py", home / f"{SCRIPT}.py")
    empty = tmp_path / "empty_minari"
    proc = run_inline(SCRIPT, ["--env-id", "kitchen-mixed"], cwd=home, tiny=False, script_dir=home,
                      env={"MINARI_DATASETS_PATH": empty})
    # it names every place it looked: the official set in Minari's folder, then the generated one in data/ (here,
    # which is beside the script) and in Minari's folder
    main_data = "data/main_data.hdf5"
    tried = (f"(tried {empty}/D4RL/kitchen/mixed-v2/{main_data}, {home}/data/minari/dit1dlnet/kitchen-mixed-v0/"
             f"{main_data}, {empty}/dit1dlnet/kitchen-mixed-v0/{main_data})")
    assert_clean_error(proc, f"no Franka Kitchen dataset found {tried}",
                       "python scripts/generate_kitchen_demos.py --dataset mixed",
                       "minari download D4RL/kitchen/mixed-v2", "--dataset-path")
    assert not (home / "runs").exists()


def test_data_roots_are_data_here_and_beside_the_script(kit, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert kit.data_roots() == [tmp_path / "data", REPO / "data"]
    monkeypatch.chdir(REPO)
    assert kit.data_roots() == [REPO / "data"]


def test_an_official_dataset_in_the_minari_folder_is_found(kit, dataset, tmp_path, monkeypatch):
    """With nothing under data/, the official D4RL/kitchen/<name>-v2 in Minari's folder is the one used."""
    official = tmp_path / "minari" / "D4RL" / "kitchen" / "partial-v2"
    shutil.copytree(dataset, official)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(kit, "data_roots", lambda: [tmp_path / "data"])
    args = kit.Args(env_id="kitchen-partial")
    assert kit.locate_dataset(args) == str(official / "data" / "main_data.hdf5")


def test_an_official_dataset_wins_over_a_generated_one(kit, tmp_path, monkeypatch):
    """Where both are found, the official D4RL/kitchen/<name>-v2 is used: from $MINARI_DATASETS_PATH, else from
    ~/.minari/datasets; the generated set is used only without an official one."""
    def touch(folder: Path) -> str:
        (folder / "data").mkdir(parents=True)
        (folder / "data" / "main_data.hdf5").write_bytes(b"")
        return str(folder / "data" / "main_data.hdf5")

    generated = touch(tmp_path / "data" / "minari" / "dit1dlnet" / "kitchen-complete-v0")
    in_env = touch(tmp_path / "minari_env" / "D4RL" / "kitchen" / "complete-v2")
    in_home = touch(tmp_path / "home" / ".minari" / "datasets" / "D4RL" / "kitchen" / "complete-v2")
    monkeypatch.setattr(kit, "data_roots", lambda: [tmp_path / "data"])
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    args = kit.Args(env_id="kitchen-complete")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari_env"))
    assert kit.locate_dataset(args) == in_env
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    assert kit.locate_dataset(args) == in_home
    shutil.rmtree(tmp_path / "home" / ".minari")
    assert kit.locate_dataset(args) == generated


# ------------------------------------------------------------------------------------------------------------ runs
def evaluate_checkpoint(checkpoint: Path, args: list, cwd) -> subprocess.CompletedProcess:
    """benchmarks/evaluate_checkpoint.py, as a user runs it from `cwd`."""
    return subprocess.run([sys.executable, str(REPO / "benchmarks" / "evaluate_checkpoint.py"), str(checkpoint),
                           *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


@each_script
def test_train_save_resume_matches_uninterrupted_run_and_the_checkpoint_evaluates_alone(kit, script, dataset,
                                                                                        tmp_path):
    data_copy = tmp_path / "dataset"  # removed before the checkpoint is evaluated
    shutil.copytree(dataset, data_copy)
    flags = ["--dataset-path", data_copy, "--seed", "5", "--save-model"]
    proc = run(flags + ["--keep-checkpoints"], cwd=tmp_path, script=script)
    assert proc.returncode == 0, proc.stderr
    assert f"{NETWORK_NAME[script]}: " in proc.stdout and "(obs 2x59, action 9, " in proc.stdout
    hdf5 = data_copy / "data" / "main_data.hdf5"
    assert f"dataset: {hdf5.resolve()}: 2 episodes, " in proc.stdout  # the path of the dataset used
    assert "summary: LAST score=" in proc.stdout
    run_dir = only_run_dir(tmp_path)
    assert run_dir.name.startswith(f"kitchen-complete__{script}__5__")
    report = json.loads((run_dir / "eval.json").read_text())
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    for evaluation in report["evaluations"]:
        assert evaluation["seeds"] == [100000] and len(evaluation["tasks"]) == 1 and evaluation["errors"] == {}
        n = len(evaluation["tasks"][0])
        assert evaluation["p1"] == float(n >= 1) and evaluation["score"] == min(n, 4) / 4
        assert evaluation["tasks_over_7"] == pytest.approx(n / 7)
        assert evaluation["success_rate"] == evaluation["p4"]
    final = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert final["step"] == 4 and final["env_args"]["env_name"] == "FrankaKitchen-v1"
    assert final["args"]["action_space"] == ACTION_SPACE[script] and final["args"]["max_episode_steps"] == 10
    assert torch.load(run_dir / "checkpoint_2.pt", weights_only=False)["step"] == 2
    # the normalizer statistics are those of the training frames' policy actions
    data = kit.load_minari_hdf5(str(hdf5), ACTION_SPACE[script])
    saved_args = final["args"]
    window = saved_args["horizon"] + (saved_args["obs_steps"] - 1 if script == "diffusion_bc_kitchen" else 0)
    windows = kit.make_windows(data["episode_ends"], np.arange(2), window, saved_args["obs_steps"] - 1,
                               saved_args["action_steps"] - 1)
    for key in ("obs", "action"):
        fitted = kit.Normalizer.fit(torch.as_tensor(data[key][np.unique(windows)]))
        assert torch.equal(final["normalizer"][key]["low"], fitted.low)
        assert torch.equal(final["normalizer"][key]["high"], fitted.high)
    # the run names the file it learned from, in eval.json and the checkpoint: absolute path, its size in bytes, and
    # the episodes, frames and windows used
    assert report["dataset"] == final["dataset"] == {
        "path": str(hdf5.resolve()), "bytes": hdf5.stat().st_size,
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
    # another action space is another network: resuming under it is refused
    other = "velocity" if ACTION_SPACE[script] == "position" else "position"
    proc = run(flags + ["--resume", middle, "--action-space", other], cwd=tmp_path, script=script, inline=True)
    assert_clean_error(proc, f"--action-space {ACTION_SPACE[script]} (you passed {other})")
    # benchmarks/evaluate_checkpoint.py needs no dataset: the env comes from the checkpoint's env_args, every other
    # setting from its args (1 episode of 10 steps, the tiny network); one script also records its video (the same
    # code in all three; MuJoCo's software renderer takes seconds a frame). Not for the UNet, whose evaluate is
    # DiT1dLnet's text (test_twins.py) and whose checkpoints go through the tool in test_runs.py: the CI's time is
    # better spent elsewhere
    if script == "diffusion_policy_unet_kitchen":
        return
    shutil.rmtree(data_copy)
    elsewhere = tmp_path / "no_data"
    elsewhere.mkdir()
    video = ["--capture-video", "--video-episodes", "1"] if script == SCRIPT else []
    proc = evaluate_checkpoint(run_dir / "checkpoint.pt", video, cwd=elsewhere)
    assert proc.returncode == 0, proc.stderr
    eval_dir = only_run_dir(elsewhere)
    assert eval_dir.name.startswith(f"kitchen-complete__{script}__5__") and eval_dir.name.endswith("__eval")
    assert "step=4 score=" in proc.stdout and f"-> runs/{eval_dir.name}/eval.json" in proc.stdout
    evaluated_report = json.loads((eval_dir / "eval.json").read_text())
    assert evaluated_report["dataset"] == report["dataset"]  # the checkpoint's training data, though none is in reach
    evaluated = evaluated_report["evaluations"][0]
    assert evaluated["step"] == 4 and evaluated["errors"] == {}
    assert evaluated["checkpoint"] == str((run_dir / "checkpoint.pt").resolve())
    # it reproduces the run's own last evaluation, down to the final observations, which tell the step-2 and step-4
    # policies apart
    final_obs = [e["final_obs"] for e in report["evaluations"]]
    assert evaluated["final_obs"] == final_obs[-1] and evaluated["tasks"] == report["evaluations"][-1]["tasks"]
    assert len(final_obs[-1]) == 1 and len(final_obs[-1][0]) == 59
    assert np.abs(np.array(final_obs[0]) - np.array(final_obs[1])).max() > 1e-6
    if video and "no offscreen renderer works" not in proc.stdout + proc.stderr:
        import imageio.v2 as imageio

        assert [v.name for v in (eval_dir / "videos").iterdir()] == ["episode_100000.mp4"]
        reader = imageio.get_reader(eval_dir / "videos" / "episode_100000.mp4")
        assert reader.count_frames() == 11  # the reset and each of the 10 steps
        assert reader.get_data(0).shape == (256, 256, 3)


def test_positions_only_run_learns_and_evaluates_from_30_dims(kit, dataset, tmp_path):
    """A run with --obs-type positions builds its network and normalizer on the 30 position dims of the data (the
    same columns taken here by index) and evaluates from them; benchmarks/evaluate_checkpoint.py takes the
    observation type and the network's flags from the checkpoint and reproduces the run's last evaluation, and
    refuses to change them."""
    proc = run(["--dataset-path", dataset, "--seed", "5", "--save-model", "--obs-type", "positions",
                "--total-steps", "2"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "(obs 2x30, action 9, " in proc.stdout
    run_dir = only_run_dir(tmp_path)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["args"]["obs_type"] == "positions"
    data = kit.load_minari_hdf5(str(dataset / "data" / "main_data.hdf5"))
    windows = kit.make_windows(data["episode_ends"], np.arange(2), ckpt["args"]["horizon"], 1, 7)
    positions = data["obs"][:, list(range(9)) + list(range(18, 39))]
    fitted = kit.Normalizer.fit(torch.as_tensor(positions[np.unique(windows)]))
    assert torch.equal(ckpt["normalizer"]["obs"]["low"], fitted.low)
    assert torch.equal(ckpt["normalizer"]["obs"]["high"], fitted.high)
    report = json.loads((run_dir / "eval.json").read_text())
    assert len(report["evaluations"][-1]["final_obs"][0]) == 59  # the env's own observation is kept
    elsewhere = tmp_path / "eval"
    elsewhere.mkdir()
    proc = evaluate_checkpoint(run_dir / "checkpoint.pt", [], cwd=elsewhere)
    assert proc.returncode == 0, proc.stderr
    evaluated = json.loads((only_run_dir(elsewhere) / "eval.json").read_text())["evaluations"][0]
    assert evaluated["final_obs"] == report["evaluations"][-1]["final_obs"]
    assert evaluated["tasks"] == report["evaluations"][-1]["tasks"]
    proc = evaluate_checkpoint(run_dir / "checkpoint.pt", ["--obs-type", "full", "--d-model", "64"], cwd=elsewhere)
    assert_clean_error(proc, "--obs-type, --d-model: fixed by the checkpoint (architecture flags); drop them")
    assert len(list((elsewhere / "runs").iterdir())) == 1  # no run folder for the refused evaluation
