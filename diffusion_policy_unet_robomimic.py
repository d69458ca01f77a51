"""The UNet baseline of DiT1dLnet on robomimic (low-dim), in one file: CleanDiffuser's `ChiUNet1d`.

A ConditionalUnet1D (Chi et al., Diffusion Policy, RSS 2023) predicts the DDPM noise of a 16-step action chunk: a 1D
temporal U-Net of ConditionalResidualBlock1D (Conv1d, GroupNorm, Mish, with FiLM from the observation and the
diffusion step), two downsamplings, a middle, and two upsamplings with skip connections. As in CleanDiffuser's
`ChiUNet1d`, which the DiT1dLnet paper benchmarks as "chi_UNet1d" (68.91M parameters on Lift-ph, Table 4), the
flattened observations pass through a Linear encoder to 256 dims before they are concatenated with the 256-dim step
embedding; Diffusion Policy's own ConditionalUnet1D concatenates the raw flattened observations instead, which makes
it smaller (65.77M on Lift-ph). Same data, diffusion, evaluation, logging and checkpoints as dit1dlnet_robomimic.py;
only the network and its flags differ.

    python diffusion_policy_unet_robomimic.py --env-id lift-ph --seed 0     # the paper's recipe (GPU)
    python diffusion_policy_unet_robomimic.py --help                        # every flag

Data: robomimic low-dim HDF5 files (low_dim_v15.hdf5) with absolute end-effector actions (`actions_abs`), e.g. from
scripts/generate_robomimic_demos.py. Evaluation: robosuite 1.5, with the arm on absolute world-frame pose control
(Table A1: "Pos").
"""

# ---------------------------------------------------------------------------------------------------------- imports
import copy
import json
import logging
import math
import multiprocessing as mp
import os
import random
import re
import shutil
import signal
import sys
import tempfile
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, Optional

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from scipy.spatial.transform import Rotation
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

# robosuite itself is imported by `make_env`, inside the evaluation worker processes: training never needs it.


# -------------------------------------------------------------------------------------------------------------- Args
@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be enabled by default"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "dit1dlnet"
    """the wandb's project name"""
    wandb_entity: Optional[str] = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to save mp4 videos of the first evaluation episodes to `runs/<run_name>/videos`"""
    save_model: bool = False
    """whether to save a checkpoint to `runs/<run_name>/checkpoint.pt` at every evaluation and at the end"""

    # Algorithm specific arguments
    env_id: str = "lift-ph"
    """the robomimic task and demonstrations, task-quality: lift, can, square, transport (ph or mh), tool_hang-ph"""
    dataset_path: Optional[str] = None
    """path of a low_dim_v15.hdf5 (default: data/robomimic/<task>/<quality>/..., then the official download)"""
    dataset_url: str = "https://huggingface.co/datasets/robomimic/robomimic_datasets/resolve/main/v1.5"
    """base URL of the official datasets (<url>/<task>/<quality>/low_dim_v15.hdf5), tried when none is found"""
    obs_keys: Optional[list[str]] = None
    """low-dim observation keys, concatenated in order (default: object, robot<r>_eef_pos, _eef_quat, _gripper_qpos)"""
    max_train_episodes: Optional[int] = None
    """train on a seeded random subset of this many demos; default: all of them"""
    horizon: int = 16
    """length of the predicted action chunk (Table A1)"""
    obs_steps: int = 2
    """number of past observations the policy sees (Table A1)"""
    action_steps: int = 8
    """number of predicted actions executed before replanning (Table A1)"""
    down_dims: tuple[int, ...] = (256, 512, 1024)
    """channel widths of the U-Net levels (Diffusion Policy)"""
    kernel_size: int = 5
    """Conv1d kernel of the residual blocks (Diffusion Policy)"""
    n_groups: int = 8
    """GroupNorm groups of the residual blocks (Diffusion Policy)"""
    step_embed_dim: int = 256
    """width of the sinusoidal diffusion-step embedding (Diffusion Policy)"""
    obs_embed_dim: int = 256
    """width of the linear observation embedding (CleanDiffuser's state encoder)"""
    diffusion_steps: int = 50
    """DDPM steps K, for training and sampling (Table A1: 50, on every benchmark but Push-T)"""
    total_steps: int = 1_000_000
    """gradient steps (Table A1: 10^6)"""
    batch_size: int = 256
    """batch size (Table A1)"""
    learning_rate: float = 1e-4
    """AdamW learning rate (Table A1)"""
    weight_decay: float = 1e-6
    """AdamW weight decay (Diffusion Policy)"""
    lr_warmup_steps: int = 500
    """linear warm-up steps before the cosine decay (Diffusion Policy)"""
    ema_power: float = 0.75
    """EMA warm-up power: decay = min(max_decay, 1 - (n - 1)^-power) at update n, 0 at the first two (Diffusion
    Policy's EMAModel)"""
    ema_max_decay: float = 0.9999
    """EMA decay cap (Diffusion Policy's EMAModel)"""
    eval_every: int = 100_000
    """evaluate (and checkpoint) every this many gradient steps; the final step is always evaluated"""
    eval_episodes: int = 50
    """episodes per evaluation (the standard protocol: 50)"""
    eval_seed: int = 100_000
    """seed of the first evaluation episode; episode i uses eval_seed + i (disjoint from the demonstrations)"""
    num_envs: int = 10
    """evaluation envs, each in its own robosuite process, with one batched denoising call per replanning step"""
    max_episode_steps: Optional[int] = None
    """step limit of an evaluation episode (default, as Diffusion Policy: 400 ph, 500 mh; transport, tool_hang 700)"""
    video_episodes: int = 3
    """with --capture-video, how many of the first evaluation episodes to record"""
    resume: Optional[str] = None
    """continue training from this checkpoint (pass the same flags as the original run)"""
    keep_checkpoints: bool = False
    """with --save-model, also keep checkpoint_<step>.pt of every evaluation (for re-evaluating later)"""
    log_every: int = 100
    """log the loss to TensorBoard every this many steps"""
    num_threads: int = 0
    """torch CPU threads (0: torch's default)"""
    amp: Literal["none", "bf16"] = "none"
    """mixed precision for the network in training: bf16 autocast (the DDPM schedule and the loss stay float32)"""
    compile: bool = False
    """torch.compile the network in training and the whole K-step sampler in evaluation (static shapes; CUDA graphs
    on a GPU)"""
    compile_backend: str = "inductor"
    """torch.compile's backend: inductor (generated kernels; minutes to compile on a CPU) or aot_eager (no codegen)"""
    tf32: bool = True
    """on a GPU, let float32 matmuls and convolutions use TF32 (`--no-tf32`: full float32); recorded in eval.json"""
    checkpoint_every: int = 0
    """with --save-model, also write the checkpoint every this many steps (0: only before each evaluation); a run
    stopped by SIGTERM or SIGUSR1 always writes one"""


# Architecture flags: a checkpoint can only be resumed or evaluated by a network built from the same values.
ARCH_KEYS = ("env_id", "obs_keys", "horizon", "obs_steps", "action_steps", "down_dims", "kernel_size", "n_groups",
             "step_embed_dim", "obs_embed_dim", "diffusion_steps")


# ------------------------------------------------------------------------------------------------------ environment
# robomimic's tasks (the part of --env-id before the dash): the robosuite env and its number of arms.
TASKS = {"lift": ("Lift", 1), "can": ("PickPlaceCan", 1), "square": ("NutAssemblySquare", 1),
         "transport": ("TwoArmTransport", 2), "tool_hang": ("ToolHang", 1)}
ENV_IDS = ("lift-ph", "lift-mh", "can-ph", "can-mh", "square-ph", "square-mh", "transport-ph", "transport-mh",
           "tool_hang-ph")  # task-quality: proficient-human (ph) or multi-human (mh) demonstrations
POLICY_ARM_DIM, ENV_ARM_DIM = 10, 7  # per arm: [pos 3, rotation 6D, gripper 1] and [pos 3, axis-angle 3, gripper 1]


def task_of(env_id: str) -> tuple:
    """'tool_hang-ph' -> ('tool_hang', 'ph')."""
    task, quality = env_id.rsplit("-", 1)
    return task, quality


def max_episode_steps_of(args) -> int:
    """Evaluation step limit at 20 Hz (Diffusion Policy's robomimic configs): lift, can and square get 400 steps
    with ph demos and 500 with the slower mh ones; transport and tool_hang get 700."""
    if args.max_episode_steps is not None:
        return args.max_episode_steps
    task, quality = task_of(args.env_id)
    return 700 if task in ("transport", "tool_hang") else {"ph": 400, "mh": 500}[quality]


def obs_keys_of(args) -> list:
    """--obs-keys, or robomimic's low-dim default: the object state, then per arm eef position, eef quaternion and
    the gripper's finger positions (19 dims on Lift)."""
    if args.obs_keys:
        return list(args.obs_keys)
    keys = ["object"]
    for arm in range(TASKS[task_of(args.env_id)[0]][1]):
        keys += [f"robot{arm}_eef_pos", f"robot{arm}_eef_quat", f"robot{arm}_gripper_qpos"]
    return keys


def obs_to_vector(obs: dict, obs_keys: list) -> np.ndarray:
    """robosuite observation dict -> (Do,) policy observation, the keys concatenated in order. robomimic's `object`
    is robosuite's `object-state`; every other key has the same name in both."""
    return np.concatenate([np.asarray(obs["object-state" if key == "object" else key], dtype=np.float64).ravel()
                           for key in obs_keys]).astype(np.float32)


# Rotations. Actions rotate the grip site in the world frame. The policy predicts the 6D representation of Zhou et
# al. (CVPR 2019), the first two columns of the rotation matrix: unlike axis-angle, which jumps where the angle
# wraps at pi (and a gripper pointing down sits right there, at about 3 rad), it is continuous. scipy converts
# axis-angle; the 6D representation, which scipy lacks, is the two functions below.
def matrix_to_rotation_6d(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first column, then the second."""
    return np.concatenate([matrix[..., :, 0], matrix[..., :, 1]], axis=-1)


def rotation_6d_to_matrix(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt, so any predicted 6 numbers give a rotation (Zhou et al.)."""
    a1, a2 = rot6d[..., :3], rot6d[..., 3:]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-8)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-8)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)  # columns b1, b2, b3


def env_to_policy_action(action: np.ndarray) -> np.ndarray:
    """(N, 7R) absolute env actions [pos, axis-angle, gripper] per arm -> (N, 10R) [pos, rotation 6D, gripper]."""
    arms = action.reshape(len(action), -1, ENV_ARM_DIM)  # (N, R, 7)
    matrix = Rotation.from_rotvec(arms[..., 3:6].reshape(-1, 3)).as_matrix().reshape(*arms.shape[:2], 3, 3)
    rot6d = matrix_to_rotation_6d(matrix)  # (N, R, 6)
    return np.concatenate([arms[..., :3], rot6d, arms[..., 6:]], axis=-1).reshape(len(action), -1)


def policy_to_env_action(action: np.ndarray) -> np.ndarray:
    """(..., 10R) policy actions -> (..., 7R) absolute world-frame env actions, the inverse of env_to_policy_action
    (the axis-angle with its angle in [0, pi])."""
    arms = action.reshape(*action.shape[:-1], -1, POLICY_ARM_DIM)  # (..., R, 10)
    matrix = rotation_6d_to_matrix(arms[..., 3:9]).reshape(-1, 3, 3)
    rotvec = Rotation.from_matrix(matrix).as_rotvec().reshape(*arms.shape[:-1], 3)  # (..., R, 3)
    return np.concatenate([arms[..., :3], rotvec, arms[..., 9:]], axis=-1).reshape(*action.shape[:-1], -1)


def make_env(env_args: dict, render: bool = False, action_space: str = "absolute"):
    """The robosuite env of a dataset's env_args, with every arm on absolute world-frame pose control (with
    action_space "delta": on robosuite's default delta controller, with which robomimic recorded its `actions`).

    An action is [x, y, z, axis-angle (3), gripper] per arm: the pose the controller drives the grip site to. Its
    orientation observation is `robot0_eef_quat_site`, turned about 90 degrees about z from `robot0_eef_quat`; the
    dataset's actions_abs are in the controller's frame, so they convert consistently, and only the observation
    keys come from obs. The episode length is our own step limit (ignore_done).
    """
    logger = logging.getLogger("robosuite_logs")
    logger.disabled = True  # robosuite's import warns about optional extras (private macros, robosuite_models, mink)
    import robosuite
    from robosuite.controllers import load_composite_controller_config
    logger.disabled = False
    logger.setLevel(logging.WARNING)  # and its controller loader logs every config file it reads at INFO level
    robots = env_args["env_kwargs"].get("robots", "Panda")
    cfg = load_composite_controller_config(controller="BASIC", robot=robots if isinstance(robots, str) else robots[0])
    if action_space == "absolute":  # the default is OSC_POSE with delta input in the robot's base frame
        cfg["body_parts"]["right"]["input_type"] = "absolute"
        cfg["body_parts"]["right"]["input_ref_frame"] = "world"  # the base frame would misplace world targets
    cfg["body_parts"] = {"right": cfg["body_parts"]["right"]}  # a Panda has one arm; robosuite warns of the others
    kwargs = {**env_args["env_kwargs"], "controller_configs": cfg, "has_renderer": False,
              "has_offscreen_renderer": render, "use_camera_obs": False, "use_object_obs": True,
              "reward_shaping": False, "ignore_done": True}
    return robosuite.make(env_args["env_name"], **kwargs)


def seed_env(env, seed: int):
    """Reseed robosuite's own generator in place (the object placement samplers keep a reference to it), so that
    the next reset draws the object placement and the initial joint noise of episode `seed`."""
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state


def render_frame(env, size: int = 256) -> np.ndarray:
    camera = "agentview" if "agentview" in env.sim.model.camera_names else env.sim.model.camera_names[0]
    return env.sim.render(camera_name=camera, width=size, height=size)[::-1].copy()  # MuJoCo images are bottom-up


class RobosuiteEnv(gym.Env):
    """A robosuite env of a dataset's env_args (make_env) as a gymnasium.Env, for gymnasium's vector envs.

    The observation is the vector of `obs_keys` (obs_to_vector); an episode terminates when the task is solved
    (`env._check_success()`, robosuite's sparse reward of 1, also in info["success"]); reset(seed=s) draws the object
    placement and initial joint noise of episode s (seed_env). The robosuite env is built at the first reset, in the
    vector env's worker process. With render_mode "rgb_array", a first reset that finds no offscreen renderer goes on
    without video (render() returns None).
    """
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, env_args: dict, obs_keys: list, obs_dim: int, action_dim: int, render_mode=None,
                 controller: str = "absolute"):
        self.env_args, self.obs_keys, self.render_mode, self.controller = env_args, obs_keys, render_mode, controller
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (action_dim,), np.float64)
        self.env = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self.env is None and self.render_mode == "rgb_array":
            try:  # the first env with video: check that an offscreen renderer works
                self.env = make_env(self.env_args, render=True, action_space=self.controller)
                self.env.reset()
                render_frame(self.env)
            except Exception:  # no EGL/OSMesa: go on without video
                self.render_mode, self.env = None, None
        if self.env is None:
            self.env = make_env(self.env_args, action_space=self.controller)
        if seed is not None:
            seed_env(self.env, seed)
        return obs_to_vector(self.env.reset(), self.obs_keys), {}

    def step(self, action):
        obs, _, _, _ = self.env.step(action)
        success = bool(self.env._check_success())
        return obs_to_vector(obs, self.obs_keys), float(success), success, False, {"success": success}

    def render(self):
        return render_frame(self.env) if self.render_mode == "rgb_array" else None

    def close(self):
        if self.env is not None:
            self.env.close()


class EpisodeGuard(gym.Wrapper):
    """Per-episode behaviour of an evaluation env, inside its vector env's worker process.

    A simulator error in reset or step ends that episode as a failure: the step reports terminated, the last good
    observation and the error in info["error"] (the vector env's other episodes go on). Once an episode has ended
    (terminated, truncated or an error), step returns that last step again without stepping the simulator, so the
    finished episodes of a round cost nothing until the next reset (the vector env runs with autoreset disabled).
    """

    def reset(self, *, seed=None, options=None):
        self.frame = None
        try:
            obs, info = self.env.reset(seed=seed, options=options)
            self.last, self.ended = (obs, 0.0, False, False, info), False
        except Exception as exc:
            obs, info = np.zeros(self.observation_space.shape, self.observation_space.dtype), {"error": describe(exc)}
            self.last, self.ended = (obs, 0.0, True, False, info), True
        return obs, info

    def step(self, action):
        if self.ended:
            return self.last
        self.frame = None
        try:
            self.last = self.env.step(action)
        except Exception as exc:
            self.last = (self.last[0], 0.0, True, False, {"error": describe(exc)})
        self.ended = self.last[2] or self.last[3]
        return self.last

    def render(self):
        """The current step's frame, rendered once: an ended episode's frames cost nothing either."""
        if self.frame is None:
            try:
                self.frame = self.env.render()
            except Exception:  # no offscreen renderer: the episode goes on, record_frames without video
                return None
        return self.frame


def describe(exc: Exception) -> str:
    """An exception in one line: its type and the first line of its message."""
    return f"{type(exc).__name__}: {exc}".splitlines()[0] if str(exc) else type(exc).__name__


# Far above a step (ms) or a reset that builds the env (seconds): a worker that takes this long has hung.
REPLY_TIMEOUT_S = 300


def vector_call(envs, method: str, *args, **kwargs):
    """envs.reset(...) or envs.step(...) of a gymnasium AsyncVectorEnv, with a deadline. A worker process that
    died (each holds a simulator: the out-of-memory killer may pick one) or hangs ends the evaluation with one
    line; with --save-model the checkpoint of this step was written before the evaluation: --resume evaluates it."""
    try:
        getattr(envs, f"{method}_async")(*args, **kwargs)
        return getattr(envs, f"{method}_wait")(timeout=REPLY_TIMEOUT_S)
    except (EOFError, OSError, mp.TimeoutError) as exc:
        for process in envs.processes:  # not envs.close(): it would wait on the dead worker's pipe again
            process.kill()
            process.join()
        envs.closed = True
        raise UserError(f"an evaluation env process stopped or hung in {method} ({describe(exc)}); if the machine ran "
                        f"out of memory, lower --num-envs")


def take_errors(info: dict, seeds: list, stepped: np.ndarray, errors: dict) -> np.ndarray:
    """(n,) which of the `stepped` episodes of a round (seeds) ended in a simulator error at this reset or step of
    the vector env (its infos, EpisodeGuard's "error"); each error is kept by its episode's seed, and printed."""
    if "error" not in info:
        return np.zeros_like(stepped)
    error = info["_error"][:len(seeds)] & stepped
    for i in np.flatnonzero(error):
        errors[str(seeds[i])] = info["error"][i]
        tqdm.write(f"episode seed {seeds[i]}: simulator error ({info['error'][i]}); the episode ends here")
    return error


def record_frames(envs, frames: dict, stepped: np.ndarray):
    """Append the current frame of each recorded env (frames: env index -> frames) whose episode this step moved."""
    if frames:
        rendered = envs.call("render")
        if any(rendered[i] is None for i in frames):  # EpisodeGuard.render's answer where rendering fails
            tqdm.write("no offscreen renderer works in the env processes; continuing without video (try "
                       "MUJOCO_GL=egl or MUJOCO_GL=osmesa)")
            frames.clear()
        for i in frames:
            if stepped[i]:
                frames[i].append(rendered[i])


# ------------------------------------------------------------------------------------------------------------- data
def data_roots() -> list:
    """Where datasets are looked for: data/ in the current directory, then data/ beside this file."""
    return list(dict.fromkeys([Path.cwd() / "data", Path(__file__).resolve().parent / "data"]))


def locate_dataset(args: Args) -> str:
    """--dataset-path, then data/robomimic/... (in the current directory, then beside this file), then the download."""
    if args.dataset_path is not None:
        if not os.path.exists(args.dataset_path):
            raise UserError(f"--dataset-path {args.dataset_path} does not exist")
        return args.dataset_path
    task, quality = task_of(args.env_id)
    relpath = f"robomimic/{task}/{quality}/low_dim_v15.hdf5"
    roots = data_roots()
    for root in roots:
        if (root / relpath).exists():
            return str(root / relpath)
    target = Path(__file__).resolve().parent / "data" / relpath
    url = f"{args.dataset_url.rstrip('/')}/{task}/{quality}/low_dim_v15.hdf5"
    try:
        download_dataset(url, target)
    except Exception as exc:  # any network or file failure ends in the same clear message
        tried = ", ".join(str(root / relpath) for root in roots)
        raise UserError(f"no robomimic dataset found (tried {tried}) and downloading {url} failed "
                        f"({type(exc).__name__}: {exc}); generate one with `python scripts/generate_robomimic_demos.py "
                        f"--task {task} --quality {quality} --num-demos 200` or pass --dataset-path")
    return str(target)


def download_dataset(url: str, target: Path):
    """Download one HDF5 file with a progress bar into a temp folder, and move it to `target` once complete."""
    with tempfile.TemporaryDirectory() as tmp:
        part = os.path.join(tmp, target.name)
        with urllib.request.urlopen(url, timeout=30) as response, open(part, "wb") as out:
            with tqdm(total=int(response.headers.get("Content-Length") or 0), unit="B", unit_scale=True,
                      desc=f"downloading {target.name}") as bar:
                while chunk := response.read(1 << 20):
                    bar.update(out.write(chunk))
        if not h5py.is_hdf5(part):
            raise RuntimeError("the download is not an HDF5 file")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(part, str(target))


def read_array(group, key: str, path: str, where: str) -> np.ndarray:
    if key not in group:
        raise UserError(f"{path} has no '{where}/{key}'; the dataset is incomplete, regenerate or re-download it")
    try:
        return np.asarray(group[key][()])
    except Exception as exc:
        raise UserError(f"{path}: '{where}/{key}' cannot be read ({type(exc).__name__}); the dataset is corrupt")


def load_robomimic_hdf5(path: str, env_id: str, obs_keys: list, action_space: str = "absolute") -> dict:
    """Read and validate a robomimic low-dim file: the `data` attribute env_args (JSON: env_name, type,
    env_kwargs) and, per demo data/demo_<i>, obs/<key> (T, D) and actions_abs (T, 7 per arm). robomimic's own files
    hold only the delta `actions`: scripts/convert_robomimic_to_absolute.py adds actions_abs along the recorded
    states. With action_space "delta", the delta `actions` are read instead (policy action = env action)."""
    env_name, n_arms = TASKS[task_of(env_id)[0]]
    try:
        f = h5py.File(path, "r")
    except Exception as exc:
        raise UserError(f"{path} is not a readable HDF5 file ({type(exc).__name__}); regenerate or re-download it")
    with f:
        if "data" not in f or "env_args" not in f["data"].attrs:
            raise UserError(f"{path} has no 'env_args' attribute on 'data'; it is not a robomimic dataset")
        try:
            env_args = json.loads(f["data"].attrs["env_args"])
        except (TypeError, ValueError):
            raise UserError(f"{path}: the 'env_args' attribute on 'data' is not JSON")
        for key in ("env_name", "type", "env_kwargs"):
            if not isinstance(env_args, dict) or key not in env_args:
                raise UserError(f"{path}: the 'env_args' attribute on 'data' has no '{key}'")
        if env_args["env_name"] != env_name:
            raise UserError(f"{path} holds {env_args['env_name']} demos, but --env-id {env_id} is robosuite's "
                            f"{env_name}; pass the matching --env-id or --dataset-path")
        demos = sorted((k for k in f["data"] if re.fullmatch(r"demo_\d+", k)), key=lambda k: int(k.split("_")[1]))
        if not demos:
            raise UserError(f"{path} has no 'data/demo_<i>' groups")
        obs, actions = [], []
        source = "actions_abs" if action_space == "absolute" else "actions"
        for name in demos:
            where, group = f"data/{name}", f["data"][name]
            if source not in group and action_space == "absolute":
                raise UserError(f"{path} has no '{where}/actions_abs': this script learns absolute end-effector "
                                f"actions; add them to a file of delta actions with `python "
                                f"scripts/convert_robomimic_to_absolute.py {path}`")
            action = read_array(group, source, path, where)
            if action.ndim != 2 or action.shape[1] != ENV_ARM_DIM * n_arms or len(action) == 0:
                raise UserError(f"{path}: '{where}/{source}' has shape {action.shape}, expected "
                                f"(T, {ENV_ARM_DIM * n_arms}) ([pos, axis-angle, gripper] for {n_arms} arm(s))")
            parts = {source: action}
            for key in obs_keys:
                part = read_array(group, f"obs/{key}", path, where)
                part = part[:, None] if part.ndim == 1 else part
                if part.ndim != 2 or len(part) != len(action):
                    raise UserError(f"{path}: '{where}/obs/{key}' has shape {part.shape}, expected "
                                    f"({len(action)}, D), one row per action")
                parts[f"obs/{key}"] = part
            for key, value in parts.items():
                if not np.isfinite(value).all():
                    raise UserError(f"{path}: '{where}/{key}' contains NaN or inf values; the dataset is corrupt")
            obs.append(np.concatenate([parts[f"obs/{key}"] for key in obs_keys], axis=1))
            actions.append(action)
    action = np.concatenate(actions)  # (N, 7R)
    return {"obs": np.concatenate(obs).astype(np.float32),
            "action": (env_to_policy_action(action) if action_space == "absolute" else action).astype(np.float32),
            "episode_ends": np.cumsum([len(a) for a in actions]).astype(np.int64), "env_args": env_args}


def dataset_identity(path: str) -> dict:
    """Which data a run learned from, kept in its checkpoint and eval.json: the absolute path and the size in bytes
    (of every file, for a folder such as the zarr store). benchmarks/dataset_hash.py hashes the content."""
    root = Path(path)
    files = [p for p in root.rglob("*") if p.is_file()] if root.is_dir() else [root]
    return {"path": str(root.resolve()), "bytes": sum(f.stat().st_size for f in files)}


def load_dataset(args) -> dict:
    """The training data of the benchmark: per-frame observations and actions, each episode's end index, and the
    env_args the evaluation env is built from."""
    path = locate_dataset(args)
    return {**load_robomimic_hdf5(path, args.env_id, obs_keys_of(args)), "source": dataset_identity(path)}


def select_episodes(episode_ends: np.ndarray, max_episodes: Optional[int], seed: int) -> np.ndarray:
    """The training episodes: all of them, or a seeded random subset (Diffusion Policy's max_train_episodes)."""
    n = len(episode_ends)
    if max_episodes is None or max_episodes >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_episodes, replace=False))


def make_windows(episode_ends: np.ndarray, episodes: np.ndarray, horizon: int, pad_before: int,
                 pad_after: int) -> np.ndarray:
    """(num_windows, horizon) frame indices of every training window.

    Windows start from `pad_before` frames before an episode to `pad_after` frames past its last full window; a frame
    outside the episode repeats the episode's first or last frame (Diffusion Policy's SequenceSampler). With
    pad_before = obs_steps - 1 the first action of an episode is also the first executed one; with
    pad_after = action_steps - 1 the last executed action can be the episode's last.
    """
    starts = np.concatenate([[0], episode_ends[:-1]])
    windows = []
    for ep in episodes:
        start, end = starts[ep], episode_ends[ep]
        length = end - start
        first = np.arange(-pad_before, length - horizon + pad_after + 1)  # window starts, relative to the episode
        if len(first) == 0:
            continue
        frames = np.clip(first[:, None] + np.arange(horizon)[None, :], 0, length - 1)  # (W, horizon)
        windows.append(start + frames)
    return np.concatenate(windows).astype(np.int64)


def training_windows(episode_ends: np.ndarray, episodes: np.ndarray, args) -> np.ndarray:
    """The windows the training loop draws from: `horizon` frames, padded by obs_steps - 1 frames before an episode
    and action_steps - 1 after it (Diffusion Policy's pad_before and pad_after)."""
    return make_windows(episode_ends, episodes, args.horizon, args.obs_steps - 1, args.action_steps - 1)


def window_tensors(frames: torch.Tensor, obs_all: torch.Tensor, action_all: torch.Tensor, args) -> tuple:
    """A batch of windows, (B, horizon) frame indices -> what the policy sees, the observations of the first
    obs_steps frames (B, To, Do), and what it learns to predict, the actions of all `horizon` frames (B, H, Da)."""
    return obs_all[frames[:, :args.obs_steps]], action_all[frames]


class Normalizer(nn.Module):
    """Per-dimension min-max scaling to [-1, 1] (Diffusion Policy's "limits" normalizer), kept in the checkpoint."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor, eps: float = 1e-4):
        super().__init__()
        span = high - low
        constant = span < eps  # a constant dimension maps to 0
        scale = torch.where(constant, torch.ones_like(span), 2.0 / span.clamp_min(eps))
        offset = torch.where(constant, -low, -1.0 - scale * low)
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())
        self.register_buffer("scale", scale)
        self.register_buffer("offset", offset)

    @classmethod
    def fit(cls, x: torch.Tensor) -> "Normalizer":
        flat = x.reshape(-1, x.shape[-1])
        return cls(flat.min(0).values, flat.max(0).values)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.offset) / self.scale


# ---------------------------------------------------------------------------------------------------------- network
class SinusoidalPosEmb(nn.Module):
    """Transformer sinusoidal embedding of the diffusion step (as in DDPM and Diffusion Policy)."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        # computed once, and not saved (persistent=False): the checkpoints hold the same tensors as without it
        self.register_buffer("freqs", torch.exp(-math.log(10000) * torch.arange(half) / (half - 1)), persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        angles = k.float()[:, None] * self.freqs[None, :]  # (B, dim/2)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)  # (B, dim)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish (Diffusion Policy)."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
                                   nn.GroupNorm(n_groups, out_ch), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks, channel-wise FiLM (scale and bias) from the condition after the first, and a 1x1 conv on the
    residual path wherever the width changes (Diffusion Policy)."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv1 = Conv1dBlock(in_ch, out_ch, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.skip = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        h = self.conv1(x)  # (B, out, T)
        scale, bias = self.film(c)[:, :, None].chunk(2, dim=1)  # each (B, out, 1)
        h = self.conv2(scale * h + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's noise-prediction U-Net eps(A^k, k, O): (B, H, Da), (B,), (B, To, Do) -> (B, H, Da).

    Condition c = [MLP(sinusoidal(k)) ; Linear(flatten(O))], 256 + 256 wide by default. With down_dims (256, 512,
    1024) the sequence goes

        Da --(2 blocks)--> 256 --down--> 512 (H/2) --down--> 1024 (H/4) --(2 middle blocks)--> 1024
           <--final conv-- 256 <--up---- 512 (H/2) <--up---- 1024 (H/4), each up level fed [x ; skip]

    Downsampling is a stride-2 Conv1d(3), upsampling a ConvTranspose1d(4, stride 2), so the horizon must be a
    multiple of 4.
    """

    def __init__(self, obs_dim: int, action_dim: int, obs_steps: int, down_dims=(256, 512, 1024),
                 kernel_size: int = 5, n_groups: int = 8, step_embed_dim: int = 256, obs_embed_dim: int = 256):
        super().__init__()
        self.step_mlp = nn.Sequential(SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
                                      nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        self.obs_embed = nn.Linear(obs_steps * obs_dim, obs_embed_dim)
        cond_dim = step_embed_dim + obs_embed_dim
        dims = [action_dim, *down_dims]
        levels = list(zip(dims[:-1], dims[1:]))  # [(Da, 256), (256, 512), (512, 1024)]

        def block(i, o):
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)
        self.down = nn.ModuleList()
        for index, (dim_in, dim_out) in enumerate(levels):
            last = index == len(levels) - 1
            self.down.append(nn.ModuleList([block(dim_in, dim_out), block(dim_out, dim_out),
                                            nn.Conv1d(dim_out, dim_out, 3, 2, 1) if not last else nn.Identity()]))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for dim_in, dim_out in reversed(levels[1:]):  # [(512, 1024), (256, 512)]
            self.up.append(nn.ModuleList([block(2 * dim_out, dim_in), block(dim_in, dim_in),
                                          nn.ConvTranspose1d(dim_in, dim_in, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, noisy_actions: torch.Tensor, k: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.step_mlp(k), self.obs_embed(obs.flatten(1))], dim=-1)  # (B, cond_dim)
        x = noisy_actions.transpose(1, 2)  # (B, Da, H): convolve over time
        skips = []
        for block1, block2, downsample in self.down:
            x = block2(block1(x, c), c)
            skips.append(x)
            x = downsample(x)  # (B, w, H / 2^level)
        for mid_block in self.mid:
            x = mid_block(x, c)
        for block1, block2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)  # (B, 2w, T)
            x = upsample(block2(block1(x, c), c))
        return self.final(x).transpose(1, 2)  # (B, H, Da)


def build_model(args, obs_dim: int, action_dim: int) -> ConditionalUnet1D:
    return ConditionalUnet1D(obs_dim, action_dim, args.obs_steps, tuple(args.down_dims), args.kernel_size,
                             args.n_groups, args.step_embed_dim, args.obs_embed_dim)


# -------------------------------------------------------------------------------------------------------- diffusion
def cosine_betas(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """The squaredcos_cap_v2 schedule (Nichol & Dhariwal 2021): alpha_bar(t) = cos²((t + 0.008) / 1.008 · π/2)."""
    def alpha_bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta) for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float64)


class DDPM:
    """DDPM with epsilon prediction. Steps are 0-indexed: k = 0 .. K-1, with alpha_bar_{-1} = 1."""

    def __init__(self, num_steps: int, device):
        self.num_steps = num_steps
        betas = cosine_betas(num_steps)
        alphas = 1 - betas
        alpha_bars = torch.cumprod(alphas, dim=0)
        alpha_bars_prev = torch.cat([torch.ones(1, dtype=torch.float64), alpha_bars[:-1]])
        as_f32 = lambda t: t.float().to(device)  # noqa: E731  (the schedule is computed in float64)
        self.betas, self.alphas, self.alpha_bars = as_f32(betas), as_f32(alphas), as_f32(alpha_bars)
        self.alpha_bars_prev = as_f32(alpha_bars_prev)
        # posterior q(x_{k-1} | x_k, x_0) = N(coef_x0 · x_0 + coef_xk · x_k, variance)
        self.coef_x0 = as_f32(betas * alpha_bars_prev.sqrt() / (1 - alpha_bars))
        self.coef_xk = as_f32((1 - alpha_bars_prev) * alphas.sqrt() / (1 - alpha_bars))
        self.variance = as_f32((betas * (1 - alpha_bars_prev) / (1 - alpha_bars)).clamp_min(1e-20))
        self.std = self.variance.sqrt() * (torch.arange(num_steps, device=device) > 0)  # no noise at the last step
        self.sqrt_alpha_bars, self.sqrt_one_minus_alpha_bars = self.alpha_bars.sqrt(), (1 - self.alpha_bars).sqrt()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Eq. (2): x_k = sqrt(alpha_bar_k) x_0 + sqrt(1 - alpha_bar_k) eps."""
        shape = (-1, *([1] * (x0.dim() - 1)))
        return self.sqrt_alpha_bars[k].view(shape) * x0 + self.sqrt_one_minus_alpha_bars[k].view(shape) * noise

    def loss(self, model, x0: torch.Tensor, obs: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Eq. (4): MSE between the noise eps ~ N(0, I) and the network's prediction from x_k, at steps k drawn
        uniformly from 0 .. K-1 (the caller draws both). The loss is float32 also when the network runs in bf16."""
        return F.mse_loss(model(self.add_noise(x0, noise, k), k, obs).float(), noise)

    def step(self, eps: torch.Tensor, k, x_k: torch.Tensor, noise: Optional[torch.Tensor]) -> torch.Tensor:
        """One ancestral step x_k -> x_{k-1} (k an int or a (1,) tensor): eq. (7)'s x0 estimate, clipped to [-1, 1],
        then the posterior mean plus sqrt(variance) noise (no noise at the last step, k = 0)."""
        x0 = ((x_k - self.sqrt_one_minus_alpha_bars[k] * eps) / self.sqrt_alpha_bars[k]).clamp(-1, 1)
        mean = self.coef_x0[k] * x0 + self.coef_xk[k] * x_k
        return mean if noise is None else mean + self.std[k] * noise  # std is 0 at k = 0

    def denoise_step(self, model, x: torch.Tensor, k: torch.Tensor, obs: torch.Tensor,
                     noise: torch.Tensor) -> torch.Tensor:
        """One step of the sampler through the network, x_k -> x_{k-1}. k is a (1,) tensor rather than an int, so that
        one compiled graph (--compile) serves every step."""
        return self.step(model(x, k.expand(x.shape[0]), obs), k, x, noise)

    @torch.no_grad()
    def sample(self, model, obs: torch.Tensor, horizon: int, action_dim: int, generator,
               denoise_step=None) -> torch.Tensor:
        """Draw normalized action chunks (B, H, Da) for observations (B, To, Do), through every step K-1 .. 0, each by
        `denoise_step` (self.denoise_step, or its torch.compile'd twin under --compile)."""
        shape = (obs.shape[0], horizon, action_dim)
        denoise_step = denoise_step or self.denoise_step
        x = torch.randn(shape, generator=generator, device=obs.device)
        for k in reversed(range(self.num_steps)):
            noise = torch.randn(shape, generator=generator, device=obs.device)
            x = denoise_step(model, x, torch.full((1,), k, device=obs.device), obs, noise)
        return x


# ------------------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(model, normalizer, diffusion, env_args, args, device, video_dir: Optional[str] = None,
             desc: str = "eval"):
    """Roll out the policy in `args.eval_episodes` episodes, `args.num_envs` at a time, with receding horizon control.

    Each replanning step feeds the last `obs_steps` observations and executes `action_steps` of the `horizon`
    predicted actions, starting with the one aligned to the newest observation (index obs_steps - 1):

        time:        t-1   t    t+1  t+2  ...  t+7  t+8  ...  t+14
        obs in:      o     o                                          obs_steps = 2 (o_{t-1}, o_t)
        predicted:   a     a    a    a    ...  a    a    ...  a       horizon = 16 (a_{t-1} .. a_{t+14})
        executed:          x    x    x    ...  x                      action_steps = 8 (a_t .. a_{t+7})

    Then the newest 2 observations are fed again at time t+8. At the start of an episode the first observation is
    repeated to fill the history, as the training windows repeat the first frame.

    An episode succeeds, and ends, at the first step where the task is solved (`env._check_success()`, robosuite's
    sparse reward of 1); otherwise it ends at the step limit. A simulator error ends its episode as a failure, is
    logged with its seed, and the evaluation goes on. Returns per-episode seeds, scores (1 for a success: the score
    is the success rate here) and successes, the errors by seed and each episode's final observation, plus the
    median inference time per batched chunk and per batch-1 chunk.
    """
    model.eval()
    generator = torch.Generator(device=device).manual_seed(args.eval_seed)  # eval never touches the training RNG
    # --compile: one graph of static shapes for a denoising step (CUDA graphs on a GPU)
    denoise_step = compiled(diffusion.denoise_step, args, device) if args.compile else None
    num_envs = min(args.num_envs, args.eval_episodes)
    seeds = [args.eval_seed + i for i in range(args.eval_episodes)]
    max_steps = max_episode_steps_of(args)
    obs_dim, action_dim = normalizer["obs"].scale.numel(), normalizer["action"].scale.numel()
    scores, successes, chunk_ms, errors, final_obs = [], [], [], {}, []
    num_render = min(num_envs, args.video_episodes) if video_dir else 0
    env_action_dim = ENV_ARM_DIM * TASKS[task_of(args.env_id)[0]][1]
    envs = gym.vector.AsyncVectorEnv(  # MuJoCo steps in parallel, one worker process per env
        [lambda render=i < num_render: EpisodeGuard(gym.wrappers.TimeLimit(
            RobosuiteEnv(env_args, obs_keys_of(args), obs_dim, env_action_dim, "rgb_array" if render else None),
            max_steps)) for i in range(num_envs)],
        context="forkserver", autoreset_mode=gym.vector.AutoresetMode.DISABLED)  # forkserver: not a fork of torch
    bar = tqdm(total=args.eval_episodes, desc=desc, leave=False, **PROGRESS_BAR)
    for first in range(0, args.eval_episodes, num_envs):
        round_seeds = seeds[first:first + num_envs]
        n = len(round_seeds)
        recorded = [i for i in range(min(n, num_render)) if first + i < args.video_episodes]
        frames = {i: [] for i in recorded}
        # a short last round leaves its other envs ended, so they are not stepped
        state, info = vector_call(envs, "reset", seed=round_seeds + [None] * (num_envs - n),
                                  options={"reset_mask": np.arange(num_envs) < n} if n < num_envs else None)
        done = np.zeros(n, dtype=bool)
        success = np.zeros(n, dtype=bool)
        done |= take_errors(info, round_seeds, ~done, errors)
        bar.update(int(done.sum()))
        record_frames(envs, frames, ~done)
        history = np.repeat(state[:n, None], args.obs_steps, axis=1)  # (n, To, Do)
        t = 0
        while t < max_steps and not done.all():
            live = np.flatnonzero(~done)  # the unfinished episodes: only their actions are executed
            start = time.perf_counter()
            # Every env is planned, an ended episode on its last observations, so that the batch keeps one shape
            # through the evaluation (a compiled sampler never recompiles).
            padded = np.concatenate([history, np.repeat(history[-1:], num_envs - n, axis=0)])  # (N, To, Do)
            obs_t = normalizer["obs"].normalize(torch.as_tensor(padded, device=device))
            chunk = diffusion.sample(model, obs_t, args.horizon, action_dim, generator, denoise_step=denoise_step)
            chunk = normalizer["action"].unnormalize(chunk).cpu().numpy()[live]  # (L, H, Da)
            if not np.isfinite(chunk).all():
                raise UserError("the policy produced non-finite actions; the weights have diverged: lower "
                                "--learning-rate")
            chunk_ms.append((time.perf_counter() - start) * 1000)
            executed = chunk[:, args.obs_steps - 1:args.obs_steps - 1 + args.action_steps]  # (L, Ta, 10R)
            executed = policy_to_env_action(executed.astype(np.float64))  # (L, Ta, 7R)
            for j in range(args.action_steps):
                actions = np.zeros((num_envs, env_action_dim))  # an ended episode's env ignores its action
                actions[live] = executed[:, j]
                stepped = ~done  # the episodes this step moves on
                state, _, terminated, _, info = vector_call(envs, "step", actions)
                error = take_errors(info, round_seeds, stepped, errors)
                obs = np.where((stepped & ~error)[:, None], state[:n], history[:, -1])  # the ended keep their last
                success |= stepped & terminated[:n] & ~error
                ended = stepped & (terminated[:n] | error)
                done |= ended
                bar.update(int(ended.sum()))
                record_frames(envs, frames, stepped)
                history = np.concatenate([history[:, 1:], obs[:, None]], axis=1)
                t += 1
                if t >= max_steps or done.all():
                    break
        bar.update(int((~done).sum()))  # the episodes that ran out of steps
        final_obs.extend(history[:, -1].tolist())
        scores.extend(success.astype(float).tolist())
        successes.extend(success.tolist())
        for i in (i for i in frames if frames[i]):
            import imageio.v2 as imageio  # only needed for videos
            os.makedirs(video_dir, exist_ok=True)
            # fps 20: the control rate, so the video plays in real time
            imageio.mimsave(os.path.join(video_dir, f"episode_{round_seeds[i]}.mp4"), frames[i], fps=20)
    bar.close()
    envs.close()
    if len(errors) == args.eval_episodes:  # a systematic failure, not bad luck: never report it as a 0.0 score
        seed, error = next(iter(errors.items()))
        raise UserError(f"all {args.eval_episodes} evaluation episodes ended in a simulator error (seed {seed}: "
                        f"{error})")
    # Latency of one action chunk for a single env, the deployment case.
    single = normalizer["obs"].normalize(torch.as_tensor(history[:1], device=device))
    single_ms = []
    for _ in range(5):
        start = time.perf_counter()
        diffusion.sample(model, single, args.horizon, action_dim, generator, denoise_step=denoise_step).cpu()
        single_ms.append((time.perf_counter() - start) * 1000)
    model.train()
    return {"seeds": seeds, "scores": scores, "successes": successes, "errors": errors, "final_obs": final_obs,
            "score": float(np.mean(scores)), "success_rate": float(np.mean(successes)),
            "compiled_sampling": args.compile, "inference_ms_batch": float(np.median(chunk_ms)),
            "inference_ms_batch1": float(np.median(single_ms[1:]))}


def summarize(history: list) -> dict:
    """The paper's LAST (final evaluation) and MAX (best of the last 10 evaluations)."""
    last, window = history[-1], history[-10:]
    return {"last_step": last["step"], "last_score": last["score"], "last_success_rate": last["success_rate"],
            "max_score": max(e["score"] for e in window), "max_success_rate": max(e["success_rate"] for e in window)}


def log_evaluation(writer, result: dict, step: int):
    """An evaluation's metrics in TensorBoard, under eval/."""
    for key in ("score", "success_rate"):
        writer.add_scalar(f"eval/{key}", result[key], step)


# --------------------------------------------------------------------------------- infrastructure: errors, checkpoints
# Off a terminal (a job log) a progress bar is redrawn once a minute: tqdm's monitor would redraw it every 10 s.
PROGRESS_BAR = {} if sys.stderr.isatty() else {"mininterval": 60, "maxinterval": 60}
EXIT_PREEMPTED = 75  # EX_TEMPFAIL: stopped by a signal after writing the checkpoint; paper_grid.py --exec requeues it


class UserError(Exception):
    """A problem with the user's input: reported as one line, without a traceback."""


def fail(message: str):
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def check_args(args: Args):
    """Reject flag combinations that cannot work, before any work starts."""
    problems = [
        (args.checkpoint_every < 0, "--checkpoint-every must be 0 (only before each evaluation) or more"),
        (args.checkpoint_every > 0 and not args.save_model, "--checkpoint-every writes checkpoints: add --save-model"),
        (args.env_id not in ENV_IDS,
         f"--env-id {args.env_id} is not supported by this file; use one of {', '.join(ENV_IDS)}"),
        (args.obs_keys is not None and len(args.obs_keys) == 0,
         "--obs-keys needs at least one key; leave it out for the default low-dim keys"),
        (args.max_episode_steps is not None and args.max_episode_steps < 1, "--max-episode-steps must be at least 1"),
        (min(args.obs_steps, args.action_steps, args.horizon) < 1,
         "--horizon, --obs-steps and --action-steps must all be at least 1"),
        (args.action_steps > args.horizon - args.obs_steps + 1,
         f"--action-steps {args.action_steps} does not fit: the executed actions start at index obs_steps-1="
         f"{args.obs_steps - 1}, so action_steps must be <= horizon - obs_steps + 1 = "
         f"{args.horizon - args.obs_steps + 1}"),
        (args.horizon % 4 != 0,
         f"--horizon {args.horizon} must be divisible by 4: the U-Net halves it twice and doubles it back (try "
         f"--horizon {max(4, args.horizon // 4 * 4)})"),
        (len(args.down_dims) < 1 or any(w % args.n_groups != 0 for w in args.down_dims),
         f"GroupNorm cannot split --down-dims {' '.join(map(str, args.down_dims))} into --n-groups {args.n_groups}; "
         f"every width must be a multiple of it"),
        (args.kernel_size % 2 == 0,
         f"--kernel-size {args.kernel_size} must be odd so the convolutions keep the horizon"),
        (args.step_embed_dim % 2 != 0 or args.step_embed_dim < 4,
         f"--step-embed-dim {args.step_embed_dim} must be even and at least 4"),
        (min(args.diffusion_steps, args.batch_size, args.total_steps, args.eval_every, args.eval_episodes,
             args.num_envs) < 1,
         "--diffusion-steps, --batch-size, --total-steps, --eval-every, --eval-episodes and --num-envs must be >= 1"),
    ]
    for bad, message in problems:
        if bad:
            raise UserError(message)


def describe_device(device, args) -> str:
    """The device a run trains on, as its first line names it."""
    if device.type == "cuda":
        return f"cuda:{torch.cuda.current_device()} ({torch.cuda.get_device_name()})"
    return "cpu (--cuda is on, but torch sees no usable GPU: training falls back to the CPU)" if args.cuda else "cpu"


def compiled(fn, args, device):
    """torch.compile for --compile, with static shapes; on a GPU with CUDA graphs (mode "reduce-overhead"), which
    replay a step's hundreds of small kernels with one launch."""
    mode = "reduce-overhead" if device.type == "cuda" and args.compile_backend == "inductor" else None
    return torch.compile(fn, backend=args.compile_backend, mode=mode, dynamic=False)


def check_run_args(args):
    """One run is one process on one device, and --resume names a file: the same in every script."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise UserError("a run is one process on one device: start it with python, not torchrun; to use several GPUs, "
                        "spread runs over them with benchmarks/paper_grid.py --local --gpus 0,1,... or --slurm")
    if args.resume is not None and not os.path.isfile(args.resume):
        raise UserError(f"--resume {args.resume} does not exist")


def write_json(path: str, payload):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=2)
    os.replace(tmp, path)


def save_checkpoint(path: str, payload: dict):
    """Write atomically, so an interrupted save never leaves a broken checkpoint behind."""
    tmp = path + ".tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise UserError(f"{path} is not a readable checkpoint ({type(exc).__name__})")
    missing = [k for k in ("model", "ema", "optimizer", "lr_scheduler", "step", "rng", "normalizer", "args",
                           "env_args") if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise UserError(f"{path} is not a checkpoint of this script (missing {', '.join(missing)})")
    script = os.path.basename(__file__)
    if ckpt.get("script", script) != script or not all(key in ckpt["args"] for key in ARCH_KEYS):
        author = ckpt["script"] if ckpt.get("script", script) != script else "another script (other architecture flags)"
        raise UserError(f"{path} was written by {author}, not {script}; evaluate or "
                        f"resume it with the script that trained it")
    return ckpt


def check_resumable(args: Args, ckpt: dict, path: str):
    """A checkpoint resumes with the architecture flags it was trained with, on the device type it was saved on."""
    saved = ckpt["args"]
    diffs = [f"--{k.replace('_', '-')} {saved.get(k)} (you passed {getattr(args, k)})"
             for k in ARCH_KEYS if saved.get(k) != getattr(args, k)]
    if diffs:
        raise UserError(f"{path} was trained with a different architecture: {'; '.join(diffs)}; "
                        f"pass the original run's flags with --resume")
    saved_on, here = ckpt["rng"]["generator_device"], "cuda" if torch.cuda.is_available() and args.cuda else "cpu"
    if saved_on != here:  # a random generator's state belongs to its device type
        raise UserError(f"{path} was saved on {saved_on}; resume it on {saved_on} too")


# ------------------------------------------------------------------------------------------------------------- main
if __name__ == "__main__":
    args = tyro.cli(Args)
    stop = []  # SIGTERM or SIGUSR1 (a cluster's notice of preemption): checkpoint after the next step, then exit
    for signum in (signal.SIGTERM, signal.SIGUSR1):
        signal.signal(signum, lambda received, frame: stop.append(signal.Signals(received).name))
    try:
        check_args(args)
        check_run_args(args)
        ckpt = None if args.resume is None else load_checkpoint(args.resume)  # the checkpoint to resume from
        if ckpt is not None:
            check_resumable(args, ckpt, args.resume)
        data = load_dataset(args)
    except UserError as exc:
        fail(str(exc))

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.num_threads > 0:
        torch.set_num_threads(args.num_threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = args.tf32  # one policy for both
    run_info = {"device": describe_device(device, args), "tf32": args.tf32, "amp": args.amp, "compile": args.compile}
    print(f"device: {run_info['device']}")

    # Data: the whole low-dim dataset lives on the device, normalized; batches are gathered by window index.
    episodes = select_episodes(data["episode_ends"], args.max_train_episodes, args.seed)
    windows = training_windows(data["episode_ends"], episodes, args)  # (W, H) frame indices
    obs_all = torch.as_tensor(data["obs"], device=device)  # (T, Do)
    action_all = torch.as_tensor(data["action"], device=device)  # (T, Da)
    used_frames = torch.as_tensor(np.unique(windows), device=device)
    normalizer = {"obs": Normalizer.fit(obs_all[used_frames]).to(device),
                  "action": Normalizer.fit(action_all[used_frames]).to(device)}
    obs_all, action_all = normalizer["obs"].normalize(obs_all), normalizer["action"].normalize(action_all)
    windows = torch.as_tensor(windows, device=device)
    for key, saved in (ckpt["normalizer"].items() if ckpt is not None else ()):  # before anything is written
        if not (torch.equal(saved["low"], normalizer[key].low.cpu())
                and torch.equal(saved["high"], normalizer[key].high.cpu())):
            fail(f"{args.resume} was trained on different data (its {key} statistics differ); resume it with the "
                 f"dataset and --max-train-episodes of the original run")
    dataset = {**data["source"], "episodes": len(episodes), "frames": len(used_frames), "windows": len(windows)}
    print(f"dataset: {dataset['path']}: {len(episodes)} episodes, {len(used_frames)} frames, {len(windows)} windows")

    # a resumed run continues in its own folder
    run_name = ckpt["args"]["run_name"] if ckpt is not None else \
        f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    if ckpt is None and os.path.exists(run_dir):
        fail(f"{run_dir} already exists; wait a second and start again")
    os.makedirs(run_dir, exist_ok=True)
    eval_path = os.path.join(run_dir, "eval.json")
    video_dir = os.path.join(run_dir, "videos") if args.capture_video else None

    obs_dim, action_dim = data["obs"].shape[1], data["action"].shape[1]
    env_args = data["env_args"]  # the evaluation env is built from these
    model = build_model(args, obs_dim, action_dim).to(device)
    ema = copy.deepcopy(model).requires_grad_(False)  # the evaluated weights
    n_params = sum(p.numel() for p in model.parameters())
    diffusion = DDPM(args.diffusion_steps, device)
    print(f"{type(model).__name__}: {n_params / 1e6:.3f}M parameters (obs {args.obs_steps}x{obs_dim}, action "
          f"{action_dim}, horizon {args.horizon}) on {device}")
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=run_name, save_code=True)
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters",
                    "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{k}|{v}|" for k, v in vars(args).items()])))
    writer.add_scalar("charts/num_parameters", n_params, 0)

    optimizer = torch.optim.AdamW(model.parameters(), lr=args.learning_rate, betas=(0.95, 0.999),
                                  weight_decay=args.weight_decay,
                                  fused=True if device.type == "cuda" else None)  # one kernel per step on a GPU

    def lr_lambda(step):  # diffusers' "cosine" schedule, as Diffusion Policy trains: after `step` optimizer steps
        if step < args.lr_warmup_steps:  # linear warm-up from 0 (the very first step has learning rate 0)
            return step / max(1, args.lr_warmup_steps)
        progress = (step - args.lr_warmup_steps) / max(1, args.total_steps - args.lr_warmup_steps)
        return max(0.0, 0.5 * (1 + math.cos(math.pi * progress)))  # then a half cosine down to 0
    lr_scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda)
    generator = torch.Generator(device=device).manual_seed(args.seed)  # batches, noise and steps all draw from this

    step, history, train_seconds = 0, [], 0.0  # training time excludes evaluations and accumulates across resumes
    if ckpt is not None:  # resume: every state the uninterrupted run would hold at this step
        model.load_state_dict(ckpt["model"])
        ema.load_state_dict(ckpt["ema"])
        optimizer.load_state_dict(ckpt["optimizer"])
        lr_scheduler.load_state_dict(ckpt["lr_scheduler"])
        generator.set_state(ckpt["rng"]["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        np.random.set_state(ckpt["rng"]["numpy"])
        random.setstate(ckpt["rng"]["python"])
        step, train_seconds = ckpt["step"], ckpt["train_seconds"]
        if os.path.exists(eval_path):
            with open(eval_path) as f:
                history = [e for e in json.load(f)["evaluations"] if e["step"] <= step]
        print(f"resumed {args.resume} at step {step}")
    kept = (f"its checkpoint of step {step} is kept in {run_dir}/checkpoint.pt" if ckpt is not None else
            "no checkpoint was saved" + ("" if args.save_model else "; --save-model keeps one"))

    model.train()
    train_model = compiled(model, args, device) if args.compile else model  # what the loss runs
    ema_params, model_params = list(ema.parameters()), list(model.parameters())
    # A checkpoint is written just before its evaluation (which changes no training state), so a run stopped during
    # an evaluation resumes at that step and evaluates it first.
    evaluate_now = ckpt is not None and (step % args.eval_every == 0 or step == args.total_steps) and \
        all(e["step"] != step for e in history)
    segment_start, segment_step = time.time(), step  # steps/s is measured between evaluations and checkpoints
    bar = tqdm(total=args.total_steps, initial=step, desc="train", dynamic_ncols=True, **PROGRESS_BAR)
    while step < args.total_steps or evaluate_now:
        # 4. The evaluation of the EMA weights, when step 3 below has asked for one.
        if evaluate_now:
            eval_start = time.time()
            try:
                result = evaluate(ema, normalizer, diffusion, env_args, args, device,
                                  video_dir and os.path.join(video_dir, str(step)), desc=f"eval @ {step}")
            except UserError as exc:
                bar.close()
                fail(f"{exc} at step {step} ({kept})")
            result.update(step=step, train_seconds=round(train_seconds, 3),
                          eval_seconds=round(time.time() - eval_start, 3))
            history.append(result)
            write_json(eval_path, {"dataset": dataset, "run": run_info, "evaluations": history,
                                   "summary": summarize(history)})
            log_evaluation(writer, result, step)
            writer.add_scalar("perf/inference_ms_per_chunk_batch1", result["inference_ms_batch1"], step)
            writer.add_scalar(f"perf/inference_ms_per_chunk_batch{min(args.num_envs, args.eval_episodes)}",
                              result["inference_ms_batch"], step)
            tqdm.write(f"step={step} score={result['score']:.3f} success_rate={result['success_rate']:.3f} "
                       f"inference={result['inference_ms_batch1']:.1f} ms/chunk")
            evaluate_now, segment_start, segment_step = False, time.time(), step
            continue
        # 1. A batch of windows, with its noise and diffusion steps.
        frames = windows[torch.randint(0, len(windows), (args.batch_size,), generator=generator, device=device)]
        obs, actions = window_tensors(frames, obs_all, action_all, args)  # (B, To, Do), (B, H, Da)
        noise = torch.randn(actions.shape, generator=generator, device=device)  # (B, H, Da)
        k = torch.randint(0, args.diffusion_steps, (args.batch_size,), generator=generator, device=device)  # (B,)
        # 2. The denoising loss, and its gradient step.
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.amp == "bf16"):
            loss = diffusion.loss(train_model, actions, obs, noise, k)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        lr_scheduler.step()
        step += 1
        bar.update(1)
        # 3. The EMA of the weights, which is what gets evaluated.
        decay = min(args.ema_max_decay, 1 - max(step - 1, 1) ** -args.ema_power)  # 0 at steps 1, 2: a plain copy
        with torch.no_grad():
            torch._foreach_lerp_(ema_params, model_params, 1 - decay)  # as torch.optim.swa_utils does
            for b_ema, b in zip(ema.buffers(), model.buffers()):  # e.g. BatchNorm statistics: copied, not averaged
                b_ema.copy_(b)
        evaluate_now = step % args.eval_every == 0 or step == args.total_steps
        save_now = bool(stop) or args.save_model and (
            evaluate_now or args.checkpoint_every > 0 and step % args.checkpoint_every == 0)
        log_now = step % args.log_every == 0 or step == args.total_steps
        if log_now or save_now:  # reading the loss waits for the GPU: only here, and never a bad one into a checkpoint
            loss_value = loss.item()
            if not math.isfinite(loss_value):
                bar.close()
                fail(f"the loss became {loss_value} by step {step}; lower --learning-rate or check the data ({kept})")
        if log_now:
            sps = (step - segment_step) / (time.time() - segment_start)
            writer.add_scalar("losses/loss", loss_value, step)
            writer.add_scalar("charts/learning_rate", lr_scheduler.get_last_lr()[0], step)
            writer.add_scalar("charts/SPS", sps, step)
            bar.set_postfix(loss=f"{loss_value:.4f}", sps=f"{sps:.1f}", refresh=False)
        if evaluate_now or save_now:
            train_seconds += time.time() - segment_start
        # 5. The checkpoint: before each evaluation (--save-model), every --checkpoint-every steps, and on a signal.
        if save_now:
            path = os.path.join(run_dir, "checkpoint.pt")
            save_checkpoint(path, {
                "model": model.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
                "lr_scheduler": lr_scheduler.state_dict(), "step": step,
                "rng": {"generator": generator.get_state(), "generator_device": device.type,
                        "torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
                "normalizer": {k: {"low": v.low.cpu(), "high": v.high.cpu()} for k, v in normalizer.items()},
                "script": os.path.basename(__file__), "args": {**asdict(args), "run_name": run_name},
                "env_args": env_args, "num_parameters": n_params, "train_seconds": train_seconds,
                "dataset": dataset})
            kept = f"its checkpoint of step {step} is kept in {path}; --resume it to go on from there"
            if args.keep_checkpoints and evaluate_now:
                shutil.copyfile(path, os.path.join(run_dir, f"checkpoint_{step}.pt"))
            segment_start, segment_step = time.time(), step  # the save is not training time
        if stop:  # the checkpoint holds this step; paper_grid.py --exec requeues the run, which resumes from it
            bar.close()
            print(f"stopped by {stop[0]} at step {step}: {kept}")
            raise SystemExit(EXIT_PREEMPTED)
    bar.close()
    summary = summarize(history)  # eval.json already holds it: the last step is always evaluated
    writer.close()
    print(f"summary: LAST score={summary['last_score']:.3f} success_rate={summary['last_success_rate']:.3f} | "
          f"MAX score={summary['max_score']:.3f} success_rate={summary['max_success_rate']:.3f} "
          f"(step {summary['last_step']}, {len(history[-10:])} evaluations) -> {eval_path}")
