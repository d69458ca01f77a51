"""The robomimic family of the baselines (diffusion_policy_unet.py, diffusion_bc.py --env-id lift-ph ...): the
defaults that depend on --env-id, that their robomimic code is the DiT1dLnet twin's, the Table 4 configuration, and
subprocess runs on two generated Lift demos (train, save, resume, eval-only, a missing dataset)."""
import ast
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import NET_TINY, REPO, assert_clean_error, assert_same_weights, load_script, run_script

pytest.importorskip("h5py")
pytest.importorskip("robosuite")

BASELINES = ("diffusion_policy_unet", "diffusion_bc")
LIFT_KEYS = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
# 4 steps, one 10-step episode; the UNet also at 3 DDPM steps (DiffusionBC's tiny flags already set 5).
TINY = ["--batch-size", "8", "--total-steps", "4", "--eval-every", "2", "--eval-episodes", "1", "--num-envs", "1",
        "--max-episode-steps", "10", "--num-threads", "1", "--log-every", "1"]
TINY_NET = {"diffusion_policy_unet": [*NET_TINY["diffusion_policy_unet"], "--diffusion-steps", "3"],
            "diffusion_bc": NET_TINY["diffusion_bc"]}
NETWORK_NAME = {"diffusion_policy_unet": "ConditionalUnet1D", "diffusion_bc": "DiffusionBC (mlp-sieve)"}


@pytest.fixture(scope="module")
def scripts():
    return {name: load_script(name) for name in (*BASELINES, "dit1dlnet_robomimic")}


def run(name: str, args: list, cwd, tiny: bool = True, **kwargs):
    return run_script(name, [*((TINY + TINY_NET[name]) if tiny else []), *args], cwd, tiny=False, **kwargs)


def only_run_dir(cwd) -> Path:
    runs = sorted(Path(cwd, "runs").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


# -------------------------------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("name", BASELINES)
def test_defaults_follow_the_benchmark(scripts, name):
    script = scripts[name]
    unet = name == "diffusion_policy_unet"
    expected = {"pusht": (50, 300, script.PUSHT_URL, 5 if unet else 50),
                "lift-ph": (10, 400, script.ROBOMIMIC_URL, 50), "can-mh": (10, 500, script.ROBOMIMIC_URL, 50),
                "transport-ph": (10, 700, script.ROBOMIMIC_URL, 50), "tool_hang-ph": (10, 700, script.ROBOMIMIC_URL, 50)}
    for env_id, values in expected.items():
        args = script.Args(env_id=env_id)
        script.check_args(args)
        script.set_benchmark_defaults(args)
        assert (args.num_envs, args.max_episode_steps, args.dataset_url, args.diffusion_steps) == values, env_id
    # a flag the user passes is kept
    args = script.Args(env_id="lift-ph", num_envs=3, max_episode_steps=12, dataset_url="http://x", diffusion_steps=7)
    script.set_benchmark_defaults(args)
    assert (args.num_envs, args.max_episode_steps, args.dataset_url, args.diffusion_steps) == (3, 12, "http://x", 7)
    assert script.obs_keys_of(script.Args(env_id="lift-ph")) == LIFT_KEYS
    for bad, fragment in ((dict(env_id="kitchen"), "--env-id kitchen"),
                          (dict(env_id="pusht", obs_keys=["object"]), "--obs-keys"),
                          (dict(env_id="lift-ph", obs_keys=[]), "--obs-keys"),
                          (dict(env_id="lift-ph", max_episode_steps=0), "--max-episode-steps"),
                          (dict(env_id="lift-ph", num_envs=0), "--num-envs")):
        with pytest.raises(script.UserError, match=fragment):
            script.check_args(script.Args(**bad))


# The robomimic helpers of the baselines are copies of dit1dlnet_robomimic.py's, so that all three methods read the
# same data and are evaluated by the same protocol. These must stay identical, line for line.
SHARED = ("task_of", "max_episode_steps_of", "obs_keys_of", "obs_to_vector", "axis_angle_to_matrix",
          "matrix_to_axis_angle", "matrix_to_rotation_6d", "rotation_6d_to_matrix", "env_to_policy_action",
          "policy_to_env_action", "seed_env", "render_frame", "reset_to_demo", "RobosuiteVectorEnv",
          "delta_to_absolute_actions", "dataset_relpath", "read_array", "select_episodes", "make_windows",
          "Normalizer", "take_replies", "summarize")
# ...and these, once the baselines' names for the twin's make_env, locate_dataset and download_dataset are mapped back
RENAMED = {"make_robosuite_env": "make_env", "env_worker": "env_worker", "load_robomimic_hdf5": "load_robomimic_hdf5",
           "locate_robomimic_dataset": "locate_dataset", "download_robomimic_dataset": "download_dataset"}


def definitions(name: str) -> dict:
    """Top-level function and class name -> its source text, read from the script."""
    text = (REPO / f"{name}.py").read_text()
    return {node.name: ast.get_source_segment(text, node) for node in ast.parse(text).body
            if isinstance(node, (ast.FunctionDef, ast.ClassDef))}


def body(source: str) -> str:
    """The source without its def line, with the baselines' names mapped back to the twin's."""
    source = source[source.index(":\n") + 2:]
    for new, old in RENAMED.items():
        source = source.replace(new, old)
    return source


@pytest.mark.parametrize("name", BASELINES)
def test_robomimic_code_is_the_dit1dlnet_twins(scripts, name):
    script, twin = scripts[name], scripts["dit1dlnet_robomimic"]
    assert script.TASKS == twin.TASKS and script.ENV_IDS == twin.ENV_IDS
    assert script.ROBOMIMIC_URL == twin.Args().dataset_url
    assert (script.DELTA_POS_SCALE, script.DELTA_ROT_SCALE) == (twin.DELTA_POS_SCALE, twin.DELTA_ROT_SCALE)
    ours, theirs = definitions(name), definitions("dit1dlnet_robomimic")
    for attr in SHARED:
        assert ours[attr] == theirs[attr], attr
    for new, old in RENAMED.items():
        assert body(ours[new]) == body(theirs[old]), new
    evaluation, twin_evaluation = body(ours["evaluate_robomimic"]), body(theirs["evaluate"])
    if name == "diffusion_bc":  # its one-step window starts at the newest observation, and it adds Diffusion-X
        evaluation = (evaluation.replace(", generator, args.extra_sample_steps)", ", generator)")
                      .replace("chunk[:, :args.action_steps]",
                               "chunk[:, args.obs_steps - 1:args.obs_steps - 1 + args.action_steps]"))
        evaluation = evaluation.replace(timeline(evaluation), timeline(twin_evaluation))
    # after the docstring's first paragraph, which names the simulator
    assert evaluation[evaluation.index("\n\n"):] == twin_evaluation[twin_evaluation.index("\n\n"):]


def timeline(docstring: str) -> str:
    """The part of an evaluation docstring that draws the receding-horizon timeline."""
    end = "repeated to fill the history, as the training windows repeat the first frame.\n"
    return docstring[docstring.index("    Each replanning step"):docstring.index(end) + len(end)]


def test_table4_lift_ph_configuration_is_what_the_scripts_build(scripts, lift_hdf5):
    """benchmarks/model_size_latency.py's Lift-ph rows: the networks each script builds for --env-id lift-ph from a
    real Lift file (obs 19, action 10), with the same DDPM steps."""
    bench = load_script_path(REPO / "benchmarks" / "model_size_latency.py")
    config = bench.CONFIGS["lift-ph"]
    for method, per_config in bench.METHODS.items():
        script = scripts[per_config["lift-ph"]] if per_config["lift-ph"] in scripts else load_script(
            per_config["lift-ph"])
        measured = bench.Method(method, script, "lift-ph", config, torch.device("cpu"))
        args = script.Args(env_id="lift-ph", dataset_path=str(lift_hdf5))
        script.check_args(args)
        if hasattr(script, "set_benchmark_defaults"):
            script.set_benchmark_defaults(args)
        data = script.load_dataset(args)
        obs_dim, action_dim = script.dims_of(data, None)
        assert (obs_dim, action_dim) == (config["obs_dim"], config["action_dim"]) == (19, 10)
        built = script.build_model(args, obs_dim, action_dim)
        assert measured.params == sum(p.numel() for p in built.parameters()), method
        assert measured.default_steps == args.diffusion_steps == 50, method
        assert (measured.horizon, measured.obs_steps, measured.batch_size) == (args.horizon, args.obs_steps,
                                                                               args.batch_size), method


def load_script_path(path: Path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------------------------------------------------ runs
@pytest.mark.parametrize("name", BASELINES)
def test_train_save_resume_and_eval_only_on_lift(scripts, name, lift_hdf5, tmp_path):
    script = scripts[name]
    flags = ["--env-id", "lift-ph", "--dataset-path", lift_hdf5, "--seed", "5", "--save-model"]
    proc = run(name, flags + ["--keep-checkpoints"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"{NETWORK_NAME[name]}: " in proc.stdout and "(obs 2x19, action 10, " in proc.stdout
    run_dir = only_run_dir(tmp_path)
    assert run_dir.name.startswith(f"lift-ph__{name}__5__")
    report = json.loads((run_dir / "eval.json").read_text())
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    for evaluation in report["evaluations"]:
        assert evaluation["seeds"] == [100000] and len(evaluation["successes"]) == 1
        assert evaluation["success_rate"] == float(evaluation["successes"][0]) == evaluation["score"]
        assert evaluation["errors"] == {}
    final = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert final["step"] == 4 and final["env_args"]["env_name"] == "Lift"
    assert final["args"]["max_episode_steps"] == 10 and final["args"]["num_envs"] == 1
    # the normalizer in the checkpoint holds the statistics of the training frames, 10-dim policy actions
    data = script.load_robomimic_hdf5(str(lift_hdf5), "lift-ph", LIFT_KEYS)
    window = final["args"]["obs_steps"] - 1 + final["args"]["horizon"] if name == "diffusion_bc" else 16
    windows = script.make_windows(data["episode_ends"], np.arange(2), window, 1, final["args"]["action_steps"] - 1)
    for key in ("obs", "action"):
        fitted = script.Normalizer.fit(torch.as_tensor(data[key][np.unique(windows)]))
        assert torch.equal(final["normalizer"][key]["low"], fitted.low)
        assert torch.equal(final["normalizer"][key]["high"], fitted.high)
    assert final["normalizer"]["action"]["low"].numel() == 10
    # resume from step 2: the same final weights as the uninterrupted run
    middle = tmp_path / "interrupted_at_2.pt"
    shutil.copyfile(run_dir / "checkpoint_2.pt", middle)
    proc = run(name, flags + ["--resume", middle], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "resumed" in proc.stdout
    assert_same_weights(final, torch.load(run_dir / "checkpoint.pt", weights_only=False))
    # resuming with a different benchmark is refused: the checkpoint names its env
    proc = run(name, ["--env-id", "can-ph", "--dataset-path", lift_hdf5, "--resume", middle], cwd=tmp_path)
    assert_clean_error(proc, "--env-id lift-ph (you passed can-ph)")
    # eval-only needs no dataset, and no --env-id: both come from the checkpoint
    elsewhere = tmp_path / "no_data"
    elsewhere.mkdir()
    proc = run(name, ["--eval-only", "--checkpoint", run_dir / "checkpoint.pt", "--eval-episodes", "1",
                      "--num-envs", "1", "--max-episode-steps", "10", "--num-threads", "1"], cwd=elsewhere, tiny=False)
    assert proc.returncode == 0, proc.stderr
    eval_dir = only_run_dir(elsewhere)
    assert eval_dir.name.startswith(f"lift-ph__{name}__")
    evaluated = json.loads((eval_dir / "eval.json").read_text())["evaluations"][0]
    assert evaluated["step"] == 4 and evaluated["seeds"] == [100000] and evaluated["errors"] == {}
    assert evaluated["successes"] == report["evaluations"][-1]["successes"]


@pytest.mark.parametrize("name", BASELINES)
def test_no_robomimic_dataset_names_the_generator(name, tmp_path):
    home = tmp_path / "project"
    home.mkdir()
    shutil.copyfile(REPO / f"{name}.py", home / f"{name}.py")
    proc = run_script(name, [*TINY, *TINY_NET[name], "--env-id", "can-ph", "--dataset-url", "http://127.0.0.1:9/v1.5"],
                      cwd=home, tiny=False, script_dir=home)
    assert_clean_error(proc, "no robomimic dataset found", "data/robomimic/can/ph/low_dim_v15.hdf5",
                       "http://127.0.0.1:9/v1.5/can/ph/low_dim_v15.hdf5",
                       "python scripts/generate_robomimic_demos.py --task can --quality ph --num-demos 200")
    assert not (home / "runs").exists() and not (home / "data").exists()
