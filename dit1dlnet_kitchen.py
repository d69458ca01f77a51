"""DiT1dLnet on Franka Kitchen (low-dim), in one file.

DiT1dLnet (Liao et al., Mathematics 2026, 14(11), 1785) is a DDPM noise-prediction network for action chunks:
stacked 1D DiT blocks model the whole noisy action sequence with self-attention (global, conditioned on the
observation and the diffusion step through asymmetric adaLN), then a decoder of Diffusion Policy's
ChiResidualBlocks at widths d/8, d/4 and d/2 refines it locally, with the input action sequence re-injected after
every decoder stage ("triple residual"). The policy sees 2 observations, predicts 16 actions and executes 8.

    python dit1dlnet_kitchen.py --env-id kitchen-complete --seed 0     # the paper's recipe (GPU)
    python dit1dlnet_kitchen.py --help                                 # every flag

Data: Minari datasets of FrankaKitchen-v1 (gymnasium-robotics), the layout of the official D4RL/kitchen/*-v2 sets,
e.g. from scripts/generate_kitchen_demos.py. The policy learns absolute joint-position targets (Table A1: "Pos")
and the env is driven by its own joint-velocity action, a = (target - q_obs) / (2 dt). Evaluation: 50 episodes of
280 steps in which all 7 kitchen tasks count; p_i is the fraction of episodes that complete at least i of them and
the score is (p1 + p2 + p3 + p4) / 4 (eval.json also gives Diffusion Policy's metric, the mean of tasks / 7).
"""

# ---------------------------------------------------------------------------------------------------------- imports
import contextlib
import copy
import io
import json
import math
import multiprocessing as mp
import os
import random
import re
import shutil
import signal
import sys
import time
import warnings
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
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

# gymnasium-robotics (and MuJoCo) are imported by `make_env`, inside the evaluation worker processes: training
# never needs them.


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
    env_id: str = "kitchen-complete"
    """the demonstrations: kitchen-complete, kitchen-mixed (generated or official) or kitchen-partial (official)"""
    dataset_path: Optional[str] = None
    """a Minari dataset folder (holding data/main_data.hdf5) or that file (default: see locate_dataset)"""
    action_space: Literal["position", "velocity"] = "position"
    """what the policy predicts: absolute joint targets (Table A1: Pos) or the env's joint-velocity action (Vel)"""
    obs_type: Literal["full", "positions"] = "full"
    """what the policy observes: full (FrankaKitchen-v1's 59 dims, positions and velocities) or positions (the
    9 joint and 21 object positions, 30 dims: Diffusion Policy's kitchen observation without its 30 zeros)"""
    max_train_episodes: Optional[int] = None
    """train on a seeded random subset of this many demos; default: all of them"""
    horizon: int = 16
    """length of the predicted action chunk (Table A1)"""
    obs_steps: int = 2
    """number of past observations the policy sees (Table A1)"""
    action_steps: int = 8
    """number of predicted actions executed before replanning (Table A1)"""
    d_model: int = 512
    """width d of the DiT blocks; the decoder stages are d/8, d/4 and d/2 wide"""
    n_heads: int = 8
    """attention heads in each DiT block"""
    n_dit_blocks: int = 2
    """number of stacked DiT blocks (the encoder)"""
    n_res_blocks: int = 2
    """ChiResidualBlocks per decoder stage"""
    kernel_size: int = 5
    """Conv1d kernel of the ChiResidualBlocks (Diffusion Policy)"""
    n_groups: int = 8
    """GroupNorm groups of the ChiResidualBlocks (Diffusion Policy)"""
    dit_blocks: bool = True
    """ablation (Table 3): `--no-dit-blocks` removes the DiT encoder ("Only CNN1d")"""
    cnn_decoder: bool = True
    """ablation (Table 3): `--no-cnn-decoder` removes the CNN decoder ("Only DiT")"""
    film_shift: bool = False
    """ablation (Table 3): also shift (not only scale) before each DiT block's MLP ("with FiLM shift")"""
    residual: Literal["triple", "single", "none"] = "triple"
    """ablation (Table 3): action-sequence residuals after all three decoder stages, only the last one, or none"""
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
    """seed of the first evaluation episode; episode i uses eval_seed + i (it seeds the env's observation noise)"""
    num_envs: int = 10
    """evaluation envs, each in its own MuJoCo process, with one batched denoising call per replanning step"""
    max_episode_steps: int = 280
    """step limit of an evaluation episode (FrankaKitchen-v1's, and the D4RL/Diffusion Policy protocol's: 280)"""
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
ARCH_KEYS = ("env_id", "action_space", "obs_type", "horizon", "obs_steps", "action_steps", "d_model", "n_heads",
             "n_dit_blocks", "n_res_blocks", "kernel_size", "n_groups", "dit_blocks", "cnn_decoder", "film_shift",
             "residual", "diffusion_steps")


# ------------------------------------------------------------------------------------------------------ environment
# The datasets (--env-id): D4RL's three Franka Kitchen sets, official (Minari D4RL/kitchen/<name>-v2) or generated by
# scripts/generate_kitchen_demos.py (dit1dlnet/kitchen-<name>-v0; it writes complete and mixed).
ENV_IDS = ("kitchen-complete", "kitchen-mixed", "kitchen-partial")
GENERATED = ("kitchen-complete", "kitchen-mixed")
# The 7 tasks of FrankaKitchen-v1, all of which count in an evaluation episode (Diffusion Policy's protocol).
ALL_TASKS = ("bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet", "microwave", "kettle")
ROBOT_DIM = 9  # 7 arm joints and 2 fingers: the first 9 observation dims, and the action
DT = 0.08  # FrankaKitchen-v1's control period (40 MuJoCo steps of 2 ms)
# FrankaKitchen-v1's observation: robot joint positions (9) and velocities (9), object positions (21) and
# velocities (20)
OBS_DIM = 59


def policy_obs(obs: np.ndarray, obs_type: str) -> np.ndarray:
    """(..., 59) env observations -> what the policy sees (--obs-type): all 59 dims, or only the robot's joint
    positions and the object positions, (..., 30)."""
    if obs_type == "positions":
        return np.concatenate([obs[..., :ROBOT_DIM], obs[..., 2 * ROBOT_DIM:2 * ROBOT_DIM + 21]], axis=-1)
    return obs


def env_to_policy_action(action: np.ndarray, obs: np.ndarray, action_space: str) -> np.ndarray:
    """(..., 9) env velocity actions and the observations they were taken at -> what the policy learns. With
    "position": the absolute joint target the env sends its servos, q_obs + 2 dt clip(a, -1, 1), where q_obs is the
    observed (noisy) robot joints (FrankaKitchen's own conversion; the env also clips it to the joint limits)."""
    action = np.clip(action, -1.0, 1.0)
    if action_space == "velocity":
        return action
    return obs[..., :ROBOT_DIM] + 2 * DT * action


def policy_to_env_action(action: np.ndarray, obs: np.ndarray, action_space: str) -> np.ndarray:
    """(..., 9) policy actions and the current observations -> the env's velocity action: with "position",
    a = (target - q_obs) / (2 dt), which drives the servos to the target (the conversion of Minari's kitchen
    scripts), clipped to the action space."""
    if action_space == "position":
        action = (action - obs[..., :ROBOT_DIM]) / (2 * DT)
    return np.clip(action, -1.0, 1.0)


def make_env(env_args: dict, max_episode_steps: int, render: bool = False):
    """FrankaKitchen-v1 as the dataset's env_spec builds it (its noise settings), but with all 7 tasks to complete, so
    that every task the policy completes counts, and our own step limit. Completed tasks stay completed
    (remove_task_when_completed), as in D4RL."""
    with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about the Adroit envs' rewards
        import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    warnings.filterwarnings("ignore", message=".*share an object")  # the env checker: the constant goal dict
    kwargs = {**env_args["env_kwargs"], "tasks_to_complete": list(ALL_TASKS)}
    video = {"render_mode": "rgb_array", "width": 256, "height": 256} if render else {}  # as robomimic's videos
    return gym.make(env_args["env_name"], max_episode_steps=max_episode_steps, **video, **kwargs)


def make_eval_env(env_args: dict, max_episode_steps: int, render: bool = False):
    """make_env for gymnasium's vector envs: its observation is FrankaKitchen-v1's 59-dim `observation` alone."""
    if render:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, unless the user chose a backend
    return gym.wrappers.TransformObservation(make_env(env_args, max_episode_steps, render),
                                             lambda obs: np.asarray(obs["observation"], dtype=np.float32),
                                             gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32))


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
    """--dataset-path, then the official D4RL/kitchen/<name>-v2 in Minari's datasets folder, then the generated set
    in data/minari/ (here, then beside this file) and Minari's folder: an official set wins. Returns
    the main_data.hdf5 found (main prints its path, and eval.json keeps it)."""
    name = args.env_id.split("-", 1)[1]
    if args.dataset_path is not None:
        path = Path(args.dataset_path)
        for candidate in (path, path / "main_data.hdf5", path / "data" / "main_data.hdf5"):
            if candidate.is_file():
                return str(candidate)
        raise UserError(f"--dataset-path {args.dataset_path} is neither a main_data.hdf5 nor a Minari dataset folder "
                        f"holding data/main_data.hdf5")
    minari = Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")  # Minari's own
    generated = f"dit1dlnet/kitchen-{name}-v0/data/main_data.hdf5"
    candidates = [minari / f"D4RL/kitchen/{name}-v2/data/main_data.hdf5"]
    candidates += [root / "minari" / generated for root in data_roots()] + [minari / generated]
    for candidate in candidates:
        if candidate.is_file():
            return str(candidate)
    tried = ", ".join(str(c) for c in candidates)
    how = (f"generate one with `python scripts/generate_kitchen_demos.py --dataset {name} --num-demos 100`"
           if args.env_id in GENERATED else "the generator does not write this set")
    raise UserError(f"no Franka Kitchen dataset found (tried {tried}); {how}, or download the official one with "
                    f"`minari download D4RL/kitchen/{name}-v2`, or pass --dataset-path")


def read_array(group, key: str, path: str, where: str) -> np.ndarray:
    if key not in group:
        raise UserError(f"{path} has no '{where}/{key}'; the dataset is incomplete, regenerate or re-download it")
    try:
        return np.asarray(group[key][()])
    except Exception as exc:
        raise UserError(f"{path}: '{where}/{key}' cannot be read ({type(exc).__name__}); the dataset is corrupt")


def load_minari_hdf5(path: str, action_space: str = "position") -> dict:
    """Read and validate a Minari kitchen dataset: metadata.json beside main_data.hdf5 (its env_spec, JSON, builds
    the evaluation env) and, per episode_<i>, actions (T, 9) and observations/observation (T + 1, 59), whose first T
    rows are the observations the actions were taken at. The policy learns position targets or the velocity
    actions themselves (env_to_policy_action)."""
    meta_path = Path(path).with_name("metadata.json")
    try:
        metadata = json.loads(meta_path.read_text())
        spec = json.loads(metadata["env_spec"])
        env_args = {"env_name": spec["id"], "env_kwargs": spec.get("kwargs") or {},
                    "dataset_id": metadata.get("dataset_id")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{meta_path} is missing or has no env_spec ({type(exc).__name__}); {path} is not a Minari "
                        f"dataset")
    if env_args["env_name"] != "FrankaKitchen-v1":
        raise UserError(f"{path} holds {env_args['env_name']} data, not FrankaKitchen-v1")
    try:
        f = h5py.File(path, "r")
    except Exception as exc:
        raise UserError(f"{path} is not a readable HDF5 file ({type(exc).__name__}); regenerate or re-download it")
    with f:
        episodes = sorted((k for k in f if re.fullmatch(r"episode_\d+", k)), key=lambda k: int(k.split("_")[1]))
        if not episodes:
            raise UserError(f"{path} has no 'episode_<i>' groups")
        obs, actions, lengths = [], [], []
        for name in episodes:
            action = read_array(f[name], "actions", path, name)
            observation = read_array(f[name], "observations/observation", path, name)
            if action.ndim != 2 or action.shape[1] != ROBOT_DIM or len(action) == 0:
                raise UserError(f"{path}: '{name}/actions' has shape {action.shape}, expected (T, {ROBOT_DIM})")
            if observation.ndim != 2 or observation.shape != (len(action) + 1, OBS_DIM):
                raise UserError(f"{path}: '{name}/observations/observation' has shape {observation.shape}, expected "
                                f"({len(action) + 1}, {OBS_DIM}): one row per action and the final one, "
                                f"FrankaKitchen-v1's {OBS_DIM} dims")
            for key, value in (("actions", action), ("observations/observation", observation)):
                if not np.isfinite(value).all():
                    raise UserError(f"{path}: '{name}/{key}' contains NaN or inf values; the dataset is corrupt")
            obs.append(observation[:-1])
            actions.append(env_to_policy_action(action, observation[:-1], action_space))
            lengths.append(len(action))
    return {"obs": np.concatenate(obs).astype(np.float32), "action": np.concatenate(actions).astype(np.float32),
            "episode_ends": np.cumsum(lengths).astype(np.int64), "env_args": env_args}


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
    data = load_minari_hdf5(path, args.action_space)
    return {**data, "obs": policy_obs(data["obs"], args.obs_type), "source": dataset_identity(path)}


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


class DiTBlock(nn.Module):
    """A DiT block over the H action tokens, with asymmetric adaLN modulation from the condition c.

        x = x + g1 * Attn(LN(x) * (1 + s1) + b1)     scale and shift before attention
        x = x + g2 * MLP(LN(x) * (1 + s2))           scale only before the MLP (paper §3.2; --film-shift adds b2)

    The modulation layer is zero-initialised (DiT's adaLN-Zero), so the gates g1, g2 start at 0 and each block
    starts as the identity.
    """

    def __init__(self, d_model: int, n_heads: int, film_shift: bool):
        super().__init__()
        self.film_shift = film_shift
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(d_model, n_heads, batch_first=True)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(d_model, 4 * d_model), nn.GELU(approximate="tanh"),
                                 nn.Linear(4 * d_model, d_model))
        self.n_mod = 6 if film_shift else 5  # s1, b1, g1, s2, g2 (+ b2)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, self.n_mod * d_model))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        mod = self.modulation(c)[:, None, :].chunk(self.n_mod, dim=-1)  # each (B, 1, d)
        scale1, shift1, gate1, scale2, gate2 = mod[:5]
        h = self.norm1(x) * (1 + scale1) + shift1  # (B, H, d)
        x = x + gate1 * self.attn(h, h, h, need_weights=False)[0]
        h = self.norm2(x) * (1 + scale2)
        if self.film_shift:
            h = h + mod[5]
        return x + gate2 * self.mlp(h)  # (B, H, d)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish (Diffusion Policy)."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
                                   nn.GroupNorm(n_groups, out_ch), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ChiResidualBlock(nn.Module):
    """Diffusion Policy's ConditionalResidualBlock1D: two Conv1dBlocks, channel-wise FiLM (scale and shift) from the
    condition after the first, and a 1x1 conv on the residual path wherever the width changes."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.out_ch = out_ch
        self.conv1 = Conv1dBlock(in_ch, out_ch, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.skip = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        h = self.conv1(x)  # (B, out, H)
        scale, shift = self.film(c)[:, :, None].chunk(2, dim=1)  # each (B, out, 1)
        h = self.conv2(scale * h + shift)
        return h + self.skip(x)


class DiT1dLnet(nn.Module):
    """The DiT1dLnet noise-prediction network eps(A^k, k, O): (B, H, Da), (B,), (B, To, Do) -> (B, H, Da).

    Our reading of the paper (§3.1 eqs. 13-17, Figs. 2-4), where it leaves room:
    - Condition c (width d): MLP(flatten(O)) + MLP(sinusoidal(k)). The paper conditions "observation plus diffusion
      step" through FiLM but does not say how they are combined; a sum keeps c at width d as DiT does.
    - H0 = DiTBlocks(Linear(A^k) + positional embedding, c): eq. 13, at width d.
    - The width d enters the decoder at its first ChiResidualBlock, which maps d -> d/8 (its 1x1 skip conv handles the
      change). Eqs. 14-16 then give three stages of width d/8, d/4, d/2 with H_i = Stage_i(H_{i-1}) + E_{d/2^(4-i)},
      E_w = Conv1d_1x1(A^k) the input noisy action sequence projected to width w ("triple residual"). The "d" at the
      end of the paper's "d/8 -> d/4 -> d/2 -> d" is read as the DiT width the decoder starts from, since eq. 17
      maps H3 (width d/2) straight to the output.
    - Output: Conv1d(d/2 -> Da), eq. 17, predicting the noise.
    - Ablations (Table 3): --residual single keeps only E_{d/2}; none drops all three. --no-dit-blocks ("Only CNN1d")
      feeds Linear(A^k) + positional embedding straight into the decoder. --no-cnn-decoder ("Only DiT") maps H0 to the
      output with DiT's final adaLN layer (LayerNorm, scale and shift from c, Linear d -> Da).
    """

    def __init__(self, obs_dim: int, action_dim: int, horizon: int, obs_steps: int, d_model: int = 512,
                 n_heads: int = 8, n_dit_blocks: int = 2, n_res_blocks: int = 2, kernel_size: int = 5,
                 n_groups: int = 8, dit_blocks: bool = True, cnn_decoder: bool = True, film_shift: bool = False,
                 residual: str = "triple"):
        super().__init__()
        d = d_model
        self.use_dit, self.use_decoder, self.residual = dit_blocks, cnn_decoder, residual
        self.obs_mlp = nn.Sequential(nn.Linear(obs_steps * obs_dim, d), nn.Mish(), nn.Linear(d, d))
        self.step_mlp = nn.Sequential(SinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        self.action_in = nn.Linear(action_dim, d)
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, d))
        nn.init.normal_(self.pos_emb, std=0.02)
        self.blocks = nn.ModuleList(
            [DiTBlock(d, n_heads, film_shift) for _ in range(n_dit_blocks)] if dit_blocks else [])
        if cnn_decoder:
            widths = [d // 8, d // 4, d // 2]
            self.stages = nn.ModuleList()
            in_ch = d
            for width in widths:
                self.stages.append(nn.ModuleList([
                    ChiResidualBlock(in_ch if i == 0 else width, width, d, kernel_size, n_groups)
                    for i in range(n_res_blocks)]))
                in_ch = width
            used = {"triple": widths, "single": widths[-1:], "none": []}[residual]
            self.action_residuals = nn.ModuleDict({str(w): nn.Conv1d(action_dim, w, 1) for w in used})
            self.out = nn.Conv1d(widths[-1], action_dim, 1)
        else:
            self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
            self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
            self.out = nn.Linear(d, action_dim)

    def forward(self, noisy_actions: torch.Tensor, k: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        c = self.obs_mlp(obs.flatten(1)) + self.step_mlp(k)  # (B, d)
        h = self.action_in(noisy_actions) + self.pos_emb  # (B, H, d)
        for block in self.blocks:
            h = block(h, c)  # (B, H, d)
        if not self.use_decoder:
            scale, shift = self.final_modulation(c)[:, None, :].chunk(2, dim=-1)
            return self.out(self.final_norm(h) * (1 + scale) + shift)  # (B, H, Da)
        h = h.transpose(1, 2)  # (B, d, H): the decoder convolves over time
        a = noisy_actions.transpose(1, 2)  # (B, Da, H)
        for stage in self.stages:
            for res_block in stage:
                h = res_block(h, c)  # (B, w, H)
            key = str(h.shape[1])
            if key in self.action_residuals:
                h = h + self.action_residuals[key](a)  # triple residual: + E_w
        return self.out(h).transpose(1, 2)  # (B, H, Da)


def build_model(args, obs_dim: int, action_dim: int) -> DiT1dLnet:
    return DiT1dLnet(obs_dim, action_dim, args.horizon, args.obs_steps, args.d_model, args.n_heads,
                     args.n_dit_blocks, args.n_res_blocks, args.kernel_size, args.n_groups, args.dit_blocks,
                     args.cnn_decoder, args.film_shift, args.residual)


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
def task_metrics(tasks: list) -> dict:
    """Per-episode completed task lists -> p_i, the fraction of episodes that completed at least i distinct tasks
    (i = 1..7), the paper's score (p1 + p2 + p3 + p4) / 4, and Diffusion Policy's metric (kitchen_lowdim_runner),
    the mean over episodes of the distinct tasks completed / 7."""
    counts = np.array([len(set(t)) for t in tasks])
    p = {f"p{i}": float(np.mean(counts >= i)) for i in range(1, len(ALL_TASKS) + 1)}
    return {**p, "score": (p["p1"] + p["p2"] + p["p3"] + p["p4"]) / 4,
            "tasks_over_7": float(np.mean(counts / len(ALL_TASKS)))}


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
    repeated to fill the history, as the training windows repeat the first frame. Each executed position target
    becomes the env's velocity action with that step's observation (policy_to_env_action).

    An episode runs for `max_episode_steps` (280) steps, or until all 7 tasks are done; every task it completes
    counts (as D4RL and Diffusion Policy count them). A simulator error ends its episode with the tasks it had, is
    logged with its seed, and the evaluation goes on. Returns per-episode seeds, completed tasks (in order), scores
    (min(tasks, 4) / 4, whose mean is the paper's score), successes (4 or more tasks) and final observations,
    p1..p7, the score, Diffusion Policy's tasks / 7 and the success rate p4, the errors by seed, plus the median
    inference time per batched chunk and per batch-1 chunk.
    """
    model.eval()
    generator = torch.Generator(device=device).manual_seed(args.eval_seed)  # eval never touches the training RNG
    # --compile: one graph of static shapes for a denoising step (CUDA graphs on a GPU)
    denoise_step = compiled(diffusion.denoise_step, args, device) if args.compile else None
    num_envs = min(args.num_envs, args.eval_episodes)
    seeds = [args.eval_seed + i for i in range(args.eval_episodes)]
    action_dim = normalizer["action"].scale.numel()
    episode_tasks, chunk_ms, errors, final_obs = [], [], {}, []
    num_render = min(num_envs, args.video_episodes) if video_dir else 0
    envs = gym.vector.AsyncVectorEnv(  # MuJoCo steps in parallel, one worker process per env
        [lambda render=i < num_render: EpisodeGuard(make_eval_env(env_args, args.max_episode_steps, render))
         for i in range(num_envs)],
        context="forkserver", autoreset_mode=gym.vector.AutoresetMode.DISABLED)  # forkserver: not a fork of torch
    bar = tqdm(total=args.eval_episodes, desc=desc, leave=False, **PROGRESS_BAR)
    for first in range(0, args.eval_episodes, num_envs):
        round_seeds = seeds[first:first + num_envs]
        n = len(round_seeds)
        frames = {i: [] for i in range(min(n, num_render)) if first + i < args.video_episodes}  # recorded envs
        # a short last round leaves its other envs ended, so they are not stepped
        state, info = vector_call(envs, "reset", seed=round_seeds + [None] * (num_envs - n),
                                  options={"reset_mask": np.arange(num_envs) < n} if n < num_envs else None)
        done = take_errors(info, round_seeds, np.ones(n, dtype=bool), errors)  # (n,)
        tasks = [[] for _ in range(n)]
        bar.update(int(done.sum()))
        record_frames(envs, frames, ~done)
        history = np.repeat(state[:n, None], args.obs_steps, axis=1)  # (n, To, 59): the env's observations
        t = 0
        while t < args.max_episode_steps and not done.all():
            live = np.flatnonzero(~done)  # the unfinished episodes: only their actions are executed
            start = time.perf_counter()
            # Every env is planned, an ended episode on its last observations, so that the batch keeps one shape
            # through the evaluation (a compiled sampler never recompiles).
            padded = np.concatenate([history, np.repeat(history[-1:], num_envs - n, axis=0)])  # (N, To, 59)
            policy_history = policy_obs(padded, args.obs_type)  # (N, To, Do)
            obs_t = normalizer["obs"].normalize(torch.as_tensor(policy_history, device=device))
            chunk = diffusion.sample(model, obs_t, args.horizon, action_dim, generator, denoise_step=denoise_step)
            chunk = normalizer["action"].unnormalize(chunk).cpu().numpy()[live]  # (L, H, Da)
            if not np.isfinite(chunk).all():
                raise UserError("the policy produced non-finite actions; the weights have diverged: lower "
                                "--learning-rate")
            chunk_ms.append((time.perf_counter() - start) * 1000)
            executed = chunk[:, args.obs_steps - 1:args.obs_steps - 1 + args.action_steps]  # (L, Ta, 9)
            for j in range(args.action_steps):
                stepped = ~done  # the episodes this step moves on
                actions = np.zeros((num_envs, ROBOT_DIM))  # an ended episode's env ignores its action
                actions[np.flatnonzero(stepped)] = policy_to_env_action(
                    executed[stepped[live], j].astype(np.float64), history[stepped, -1], args.action_space)
                state, _, _, _, info = vector_call(envs, "step", actions)
                error = take_errors(info, round_seeds, stepped, errors)
                for i in np.flatnonzero(stepped & ~error):
                    tasks[i] = list(dict.fromkeys(info["episode_task_completions"][i]))  # each once, in order
                obs = np.where((stepped & ~error)[:, None], state[:n], history[:, -1])  # the ended keep their last
                ended = stepped & (error | np.array([len(t) == len(ALL_TASKS) for t in tasks]))
                done |= ended
                bar.update(int(ended.sum()))
                record_frames(envs, frames, stepped)
                history = np.concatenate([history[:, 1:], obs[:, None]], axis=1)
                t += 1
                if t >= args.max_episode_steps or done.all():
                    break
        bar.update(int((~done).sum()))  # the episodes that ran out of steps
        final_obs.extend(history[:, -1].tolist())
        episode_tasks.extend(tasks)
        for i in (i for i in frames if frames[i]):
            import imageio.v2 as imageio  # only needed for videos
            os.makedirs(video_dir, exist_ok=True)
            # fps 12.5: the control rate, so the video plays in real time
            imageio.mimsave(os.path.join(video_dir, f"episode_{round_seeds[i]}.mp4"), frames[i], fps=12.5)
    bar.close()
    envs.close()
    if len(errors) == args.eval_episodes:  # a systematic failure, not bad luck: never report it as a 0.0 score
        seed, error = next(iter(errors.items()))
        raise UserError(f"all {args.eval_episodes} evaluation episodes ended in a simulator error (seed {seed}: "
                        f"{error})")
    # Latency of one action chunk for a single env, the deployment case.
    single = normalizer["obs"].normalize(torch.as_tensor(policy_obs(history[:1], args.obs_type), device=device))
    single_ms = []
    for _ in range(5):
        start = time.perf_counter()
        diffusion.sample(model, single, args.horizon, action_dim, generator, denoise_step=denoise_step).cpu()
        single_ms.append((time.perf_counter() - start) * 1000)
    model.train()
    metrics = task_metrics(episode_tasks)
    return {"seeds": seeds, "tasks": episode_tasks, "scores": [min(len(t), 4) / 4 for t in episode_tasks],
            "successes": [len(t) >= 4 for t in episode_tasks], "errors": errors, "final_obs": final_obs, **metrics,
            "success_rate": metrics["p4"],
            "compiled_sampling": args.compile, "inference_ms_batch": float(np.median(chunk_ms)),
            "inference_ms_batch1": float(np.median(single_ms[1:]))}

def summarize(history: list) -> dict:
    """The paper's LAST (final evaluation) and MAX (best of the last 10 evaluations)."""
    last, window = history[-1], history[-10:]
    return {"last_step": last["step"], "last_score": last["score"], "last_success_rate": last["success_rate"],
            "max_score": max(e["score"] for e in window), "max_success_rate": max(e["success_rate"] for e in window)}


def log_evaluation(writer, result: dict, step: int):
    """An evaluation's metrics in TensorBoard, under eval/: the paper's score, p4 as the success rate, each p_i and
    Diffusion Policy's tasks / 7."""
    for key in ("score", "success_rate", "tasks_over_7", *(f"p{i}" for i in range(1, len(ALL_TASKS) + 1))):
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
        (min(args.obs_steps, args.action_steps, args.horizon) < 1,
         "--horizon, --obs-steps and --action-steps must all be at least 1"),
        (args.action_steps > args.horizon - args.obs_steps + 1,
         f"--action-steps {args.action_steps} does not fit: the executed actions start at index obs_steps-1="
         f"{args.obs_steps - 1}, so action_steps must be <= horizon - obs_steps + 1 = "
         f"{args.horizon - args.obs_steps + 1}"),
        (not (args.dit_blocks or args.cnn_decoder),
         "--no-dit-blocks and --no-cnn-decoder together leave no network; drop one of them"),
        (args.d_model % args.n_heads != 0, f"--d-model {args.d_model} is not divisible by --n-heads {args.n_heads}"),
        (args.cnn_decoder and args.d_model % 8 != 0,
         f"--d-model {args.d_model} must be divisible by 8 (the decoder widths are d/8, d/4, d/2)"),
        (args.cnn_decoder and (args.d_model // 8) % args.n_groups != 0,
         f"GroupNorm cannot split width d/8={args.d_model // 8} into --n-groups {args.n_groups}; choose --d-model a "
         f"multiple of {8 * args.n_groups} or a smaller --n-groups"),
        (args.cnn_decoder and args.kernel_size % 2 == 0,
         f"--kernel-size {args.kernel_size} must be odd so the convolutions keep the horizon"),
        (min(args.n_res_blocks, args.n_dit_blocks) < 1,
         "--n-res-blocks and --n-dit-blocks must be at least 1 (use the ablation flags to drop a part)"),
        (min(args.diffusion_steps, args.batch_size, args.total_steps, args.eval_every, args.eval_episodes,
             args.num_envs, args.max_episode_steps) < 1,
         "--diffusion-steps, --batch-size, --total-steps, --eval-every, --eval-episodes, --num-envs and "
         "--max-episode-steps must be >= 1"),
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
