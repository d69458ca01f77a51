"""The robomimic baselines (diffusion_policy_unet_robomimic.py, diffusion_bc_robomimic.py): their defaults,
DiffusionBC's delta (velocity) actions, and the Table 4 configuration. That their shared code is the DiT1dLnet
twin's is test_twins.py's job; their subprocess runs on generated Lift demos are in test_robomimic.py."""
import json

import h5py
import numpy as np
import pytest
import torch

from conftest import REPO, load_script
from test_robomimic import reset_to_demo

BASELINES = ("diffusion_policy_unet_robomimic", "diffusion_bc_robomimic")
LIFT_KEYS = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]


@pytest.fixture(scope="module")
def scripts():
    return {name: load_script(name) for name in (*BASELINES, "dit1dlnet_robomimic", "diffusion_policy_unet",
                                                 "diffusion_bc")}


def test_defaults_are_table_a1(scripts):
    """Table A1: 50 DDPM steps on robomimic and 5 for the UNet on Push-T; DiffusionBC takes 50 everywhere, batch 512,
    lr 1e-3, one action, and velocity control ("Vel") on robomimic."""
    unet, dbc = scripts["diffusion_policy_unet_robomimic"].Args(), scripts["diffusion_bc_robomimic"].Args()
    assert (unet.env_id, unet.diffusion_steps, unet.horizon, unet.batch_size, unet.num_envs) == ("lift-ph", 50, 16,
                                                                                                 256, 10)
    assert (dbc.env_id, dbc.diffusion_steps, dbc.extra_sample_steps, dbc.horizon, dbc.action_steps) == ("lift-ph", 50,
                                                                                                        8, 1, 1)
    assert (dbc.batch_size, dbc.learning_rate, dbc.action_space) == (512, 1e-3, "delta")
    assert scripts["diffusion_policy_unet"].Args().diffusion_steps == 5
    assert scripts["diffusion_bc"].Args().diffusion_steps == 50
    for name in BASELINES:
        script = scripts[name]
        assert script.max_episode_steps_of(script.Args(env_id="tool_hang-ph")) == 700
        with pytest.raises(script.UserError, match="--env-id pusht"):
            script.check_args(script.Args(env_id="pusht"))  # one family per script


def test_diffusion_bc_learns_the_recorded_delta_actions(scripts, lift_hdf5):
    """--action-space delta (the default) reads the file's `actions` as they are, 7 dims; absolute reads the same
    10-dim policy actions as DiT1dLnet."""
    dbc, dit = scripts["diffusion_bc_robomimic"], scripts["dit1dlnet_robomimic"]
    with h5py.File(lift_hdf5, "r") as f:
        recorded = np.concatenate([f[f"data/demo_{i}/actions"][()] for i in range(2)])
    delta = dbc.load_robomimic_hdf5(str(lift_hdf5), "lift-ph", LIFT_KEYS, "delta")
    np.testing.assert_array_equal(delta["action"], recorded.astype(np.float32))
    absolute = dbc.load_robomimic_hdf5(str(lift_hdf5), "lift-ph", LIFT_KEYS, "absolute")
    np.testing.assert_array_equal(absolute["action"], dit.load_robomimic_hdf5(str(lift_hdf5), "lift-ph",
                                                                              LIFT_KEYS)["action"])
    assert absolute["action"].shape[1] == 10
    data = dbc.load_dataset(dbc.Args(dataset_path=str(lift_hdf5)))
    np.testing.assert_array_equal(data["action"], delta["action"])


def test_delta_env_replays_the_recorded_delta_actions(scripts, lift_hdf5):
    """The env DiffusionBC is evaluated in (RobosuiteEnv on robosuite's default delta controller, as its evaluate()
    builds it for --action-space delta) takes the file's delta actions to the recorded states and to success: the
    velocity-control twin of test_observation_and_replay_in_robosuite."""
    dbc = scripts["diffusion_bc_robomimic"]
    with h5py.File(lift_hdf5, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        demo = f["data/demo_0"]
        states, actions, model_file = demo["states"][()], demo["actions"][()], demo.attrs["model_file"]
    env = dbc.RobosuiteEnv(env_args, LIFT_KEYS, 19, 7, controller="delta")
    try:
        env.reset(seed=0)
        assert env.env.robots[0].part_controllers["right"].input_type == "delta"
        reset_to_demo(env.env, model_file, states[0])
        worst = 0.0
        for t, action in enumerate(actions):
            _, _, terminated, _, info = env.step(action)
            if t + 1 < len(states):
                qpos = env.env.sim.get_state().flatten()[1:1 + env.env.sim.model.nq]
                worst = max(worst, np.abs(qpos - states[t + 1, 1:1 + env.env.sim.model.nq]).max())
        assert terminated and info == {"success": True}
        assert worst < 1e-2, worst
    finally:
        env.close()


def test_table4_lift_ph_configuration_is_what_the_scripts_build(scripts, lift_hdf5):
    """benchmarks/model_size_latency.py's Lift-ph rows: the networks each script builds for --env-id lift-ph from a
    real Lift file (obs 19; action 10, or DiffusionBC's 7 delta dims), with the same DDPM steps."""
    bench = load_script("model_size_latency", REPO / "benchmarks" / "model_size_latency.py")
    config = bench.CONFIGS["lift-ph"]
    for method, per_config in bench.METHODS.items():
        script = scripts[per_config["lift-ph"]]
        measured = bench.Method(method, script, "lift-ph", config, torch.device("cpu"))
        args = script.Args(env_id="lift-ph", dataset_path=str(lift_hdf5))
        script.check_args(args)
        data = script.load_dataset(args)
        obs_dim, action_dim = data["obs"].shape[1], data["action"].shape[1]  # as the script's main reads them
        assert (obs_dim, action_dim) == (measured.obs_dim, measured.action_dim)
        assert (obs_dim, action_dim) == ((19, 7) if "DiffusionBC" in method else (19, 10))
        built = script.build_model(args, obs_dim, action_dim)
        assert measured.params == sum(p.numel() for p in built.parameters()), method
        assert measured.default_steps == args.diffusion_steps == 50, method
        assert (measured.horizon, measured.obs_steps, measured.batch_size) == (args.horizon, args.obs_steps,
                                                                               args.batch_size), method
