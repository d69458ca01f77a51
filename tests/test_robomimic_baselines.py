"""The robomimic family of the baselines (diffusion_policy_unet.py, diffusion_bc.py --env-id lift-ph ...): the
defaults that depend on --env-id, that their robomimic code is the DiT1dLnet twin's, and the Table 4 configuration.
Their subprocess runs on generated Lift demos are in test_robomimic.py, with DiT1dLnet's."""
import ast

import pytest
import torch

from conftest import REPO, load_script

pytest.importorskip("h5py")
pytest.importorskip("robosuite")

BASELINES = ("diffusion_policy_unet", "diffusion_bc")
LIFT_KEYS = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]


@pytest.fixture(scope="module")
def scripts():
    return {name: load_script(name) for name in (*BASELINES, "dit1dlnet_robomimic")}


# -------------------------------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("name", BASELINES)
def test_defaults_follow_the_benchmark(scripts, name):
    script = scripts[name]
    unet = name == "diffusion_policy_unet"
    expected = {"pusht": (50, 300, script.PUSHT_URL, 5 if unet else 50),
                "lift-ph": (10, 400, script.ROBOMIMIC_URL, 50), "can-mh": (10, 500, script.ROBOMIMIC_URL, 50),
                "transport-ph": (10, 700, script.ROBOMIMIC_URL, 50),
                "tool_hang-ph": (10, 700, script.ROBOMIMIC_URL, 50)}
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
          "delta_to_absolute_actions", "data_roots", "dataset_relpath", "read_array", "select_episodes",
          "make_windows", "Normalizer", "take_replies", "summarize")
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
    # the baselines point to their Push-T evaluation's timeline instead of drawing it again
    twin_evaluation = twin_evaluation.replace(timeline(twin_evaluation), POINTER)
    if name == "diffusion_bc":  # its one-step window starts at the newest observation, and it adds Diffusion-X
        evaluation = (evaluation.replace(", generator, args.extra_sample_steps)", ", generator)")
                      .replace("chunk[:, :args.action_steps]",
                               "chunk[:, args.obs_steps - 1:args.obs_steps - 1 + args.action_steps]"))
    # after the docstring's first paragraph, which names the simulator
    assert evaluation[evaluation.index("\n\n"):] == twin_evaluation[twin_evaluation.index("\n\n"):]


POINTER = "    Replanning works as in `evaluate_pusht`, whose docstring draws the timeline.\n"


def timeline(docstring: str) -> str:
    """The part of an evaluation docstring that draws the receding-horizon timeline."""
    end = "repeated to fill the history, as the training windows repeat the first frame.\n"
    return docstring[docstring.index("    Each replanning step"):docstring.index(end) + len(end)]


def test_table4_lift_ph_configuration_is_what_the_scripts_build(scripts, lift_hdf5):
    """benchmarks/model_size_latency.py's Lift-ph rows: the networks each script builds for --env-id lift-ph from a
    real Lift file (obs 19, action 10), with the same DDPM steps."""
    bench = load_script("model_size_latency", REPO / "benchmarks" / "model_size_latency.py")
    config = bench.CONFIGS["lift-ph"]
    for method, per_config in bench.METHODS.items():
        script = scripts[per_config["lift-ph"]]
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
