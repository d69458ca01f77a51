"""Franka Kitchen: the scripted expert's dataset in the Minari layout (the generator, --validate, Minari itself reads
it), the action conversions against MuJoCo's own servo targets, the evaluation workers driven by the expert's joint
targets, p_i and tasks / 7 from known task lists, the loader's checks and lookup order, and tiny
train/save/resume/eval-only runs of each kitchen script."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py  # required packages are imported, not importorskip-ed: a broken install fails loudly
import minari
import numpy as np
import pytest
import torch

from conftest import (NET_TINY, REPO, assert_clean_error, assert_same_weights, load_script, make_importable,
                      only_run_dir, run_inline, run_script)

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


@pytest.fixture
def importable_kit(kit, monkeypatch):
    return make_importable(monkeypatch, SCRIPT, kit)


def test_the_evaluation_env_replays_the_expert_from_its_joint_targets(importable_kit, dataset):
    """A worker of the evaluation (all 7 tasks, as the dataset's env_spec sets the noise) reset with an episode's
    seed shows the episode's observations; sending the recorded joint targets as a position policy would (converted
    with each live observation) completes the light switch again."""
    kit = importable_kit
    env_args = kit.load_minari_hdf5(str(dataset / "data" / "main_data.hdf5"))["env_args"]
    assert env_args["env_name"] == "FrankaKitchen-v1"
    e = episodes(dataset)[1]
    envs = kit.KitchenVectorEnv(1, env_args, 280)
    try:
        reply = envs.reset({0: e["seed"]}, set())[0]
        assert reply["error"] is None and reply["tasks"] == []
        np.testing.assert_allclose(reply["obs"], e["obs"][0], atol=1e-6)
        obs = reply["obs"].astype(np.float64)
        for t, target in enumerate(e["joint_target"][1:]):
            reply = envs.step({0: kit.policy_to_env_action(target, obs, "position")}, set())[0]
            assert reply["error"] is None
            obs = reply["obs"].astype(np.float64)
        assert reply["tasks"] == ["light switch"]
        np.testing.assert_allclose(obs, e["obs"][-1], atol=1e-3)
    finally:
        envs.close()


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


def test_a_simulator_error_ends_its_episode_with_the_tasks_it_had(kit):
    seeds = [100000, 100001]
    obs, done, tasks, errors = np.zeros((2, 3), dtype=np.float32), np.zeros(2, dtype=bool), [[], ["kettle"]], {}
    ok = {"obs": np.ones(3, dtype=np.float32), "tasks": ["microwave"], "frame": None, "error": None,
          "render_error": None}
    replies = {0: ok, 1: {**ok, "obs": None, "tasks": [], "error": "MujocoException: unstable"}}
    assert kit.take_replies(replies, seeds, obs, done, tasks, {}, errors) == 1
    assert done.tolist() == [False, True] and tasks == [["microwave"], ["kettle"]]
    assert errors == {"100001": "MujocoException: unstable"}
    all_seven = {**ok, "tasks": list(kit.ALL_TASKS)}
    assert kit.take_replies({0: all_seven}, seeds, obs, done, tasks, {}, errors) == 1 and done.all()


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
    assert_clean_error(proc, "no Franka Kitchen dataset found", "data/minari/dit1dlnet/kitchen-mixed-v0",
                       f"{empty}/D4RL/kitchen/mixed-v2", "python scripts/generate_kitchen_demos.py --dataset mixed",
                       "minari download D4RL/kitchen/mixed-v2", "--dataset-path")
    assert not (home / "runs").exists()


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
@each_script
def test_train_save_resume_matches_uninterrupted_run_and_eval_only(kit, script, dataset, tmp_path):
    flags = ["--dataset-path", dataset, "--seed", "5", "--save-model"]
    proc = run(flags + ["--keep-checkpoints"], cwd=tmp_path, script=script)
    assert proc.returncode == 0, proc.stderr
    assert f"{NETWORK_NAME[script]}: " in proc.stdout and "(obs 2x59, action 9, " in proc.stdout
    hdf5 = dataset / "data" / "main_data.hdf5"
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
    # the normalizer statistics are those of the training frames' policy actions
    data = kit.load_minari_hdf5(str(dataset / "data" / "main_data.hdf5"), ACTION_SPACE[script])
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
    # eval-only needs no dataset: the env comes from the checkpoint's env_args; video when a renderer works
    elsewhere = tmp_path / "no_data"
    elsewhere.mkdir()
    proc = run(["--eval-only", "--checkpoint", run_dir / "checkpoint.pt", "--dataset-path", "/nonexistent",
                "--eval-episodes", "1", "--num-envs", "1", "--max-episode-steps", "10", "--num-threads", "1",
                "--capture-video", "--video-episodes", "1"], cwd=elsewhere, tiny=False, script=script)
    assert proc.returncode == 0, proc.stderr
    eval_dir = only_run_dir(elsewhere)
    evaluated_report = json.loads((eval_dir / "eval.json").read_text())
    assert evaluated_report["dataset"] == report["dataset"]  # the checkpoint's training data, though none is in reach
    evaluated = evaluated_report["evaluations"][0]
    assert evaluated["step"] == 4 and evaluated["errors"] == {}
    # eval-only reproduces the run's own last evaluation, down to the final observations, which tell the step-2
    # and step-4 policies apart
    final_obs = [e["final_obs"] for e in report["evaluations"]]
    assert evaluated["final_obs"] == final_obs[-1] and evaluated["tasks"] == report["evaluations"][-1]["tasks"]
    assert len(final_obs[-1]) == 1 and len(final_obs[-1][0]) == 59
    assert np.abs(np.array(final_obs[0]) - np.array(final_obs[1])).max() > 1e-6
    videos = list((eval_dir / "videos").glob("*.mp4")) if (eval_dir / "videos").exists() else []
    assert [v.name for v in videos] == ["episode_100000.mp4"] or "no offscreen renderer works" in proc.stderr


def test_positions_only_run_learns_and_evaluates_from_30_dims(kit, dataset, tmp_path):
    """A run with --obs-type positions builds its network and normalizer on the 30 position dims of the data (the
    same columns taken here by index) and evaluates from them; eval-only takes the observation type from the
    checkpoint and reproduces the run's last evaluation."""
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
    proc = run(["--eval-only", "--checkpoint", run_dir / "checkpoint.pt"], cwd=elsewhere)
    assert proc.returncode == 0, proc.stderr
    evaluated = json.loads((only_run_dir(elsewhere) / "eval.json").read_text())["evaluations"][0]
    assert evaluated["final_obs"] == report["evaluations"][-1]["final_obs"]
    assert evaluated["tasks"] == report["evaluations"][-1]["tasks"]
