"""DiffusionBC (Pearce et al., ICLR 2023, "Imitating human behaviour with diffusion models") on Push-T, in one file.

A small denoiser predicts the DDPM noise of the next action from the last 2 observations. The default network is
Pearce's "MLP sieve": separate embeddings of the observations, the diffusion step and the noisy action feed a fully
connected net with residual skips that re-reads the raw step and noisy action after every hidden layer
(`--network transformer` is Pearce's transformer over the same embeddings). Sampling runs all 50 DDPM steps, then
"Diffusion-X": 8 extra denoising passes at the final noise level. Same data, evaluation, logging and checkpoints as
dit1dlnet_pusht.py; the network, its flags and the one-step action window differ.

    python diffusion_bc.py --seed 0            # the paper's recipe (Table A1)
    python diffusion_bc.py --help              # every flag

Data: the Diffusion Policy Push-T human demonstrations (pusht_cchi_v7_replay.zarr). Evaluation: gym-pusht. Push-T's
action is the agent's absolute target position, for every method. The robomimic twin is diffusion_bc_robomimic.py.
"""

# ---------------------------------------------------------------------------------------------------------- imports
import copy
import json
import math
import os
import random
import shutil
import signal
import sys
import tempfile
import time
import urllib.request
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, Optional

import gymnasium as gym
import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
import zarr
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm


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
    env_id: str = "pusht"
    """the benchmark; this file implements Push-T (gym_pusht/PushT-v0)"""
    dataset_path: Optional[str] = None
    """path of pusht_cchi_v7_replay.zarr (default: data/pusht/... here or beside this file, then the download)"""
    dataset_url: str = "https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip"
    """where the official dataset is downloaded from when no local copy is found"""
    obs_type: Literal["keypoints", "state"] = "keypoints"
    """keypoints: 9 block keypoints + agent xy (20 dims, Diffusion Policy low-dim); state: the 5-dim env state"""
    max_train_episodes: Optional[int] = None
    """train on a seeded random subset of this many episodes (Diffusion Policy used 90); default: all 206"""
    horizon: int = 1
    """number of predicted actions, starting at the newest observation (Table A1: 1)"""
    obs_steps: int = 2
    """number of past observations the policy sees (Table A1)"""
    action_steps: int = 1
    """number of predicted actions executed before replanning (Table A1: 1)"""
    network: Literal["mlp-sieve", "transformer"] = "mlp-sieve"
    """Pearce's denoiser: the MLP sieve (paper §2.2.1) or the transformer over embedding tokens (§2.2.2)"""
    embed_dim: int = 128
    """width of the observation, step and action embeddings (Pearce et al.)"""
    hidden_dim: int = 512
    """width of the MLP sieve's hidden layers (Pearce et al.)"""
    trans_dim: int = 64
    """token width of the transformer network (Pearce et al.)"""
    n_heads: int = 16
    """attention heads of the transformer network (Pearce et al.)"""
    n_layers: int = 4
    """encoder layers of the transformer network (Pearce et al.)"""
    diffusion_steps: int = 50
    """DDPM steps K, for training and sampling (Table A1: 50)"""
    extra_sample_steps: int = 8
    """Diffusion-X: extra denoising passes at the final noise level after the K steps (Table A1: 8)"""
    total_steps: int = 1_000_000
    """gradient steps (Table A1: 10^6)"""
    batch_size: int = 512
    """batch size (Table A1)"""
    learning_rate: float = 1e-3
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
    """seed of the first evaluation episode; episode i starts from Diffusion Policy's test state of eval_seed + i"""
    num_envs: int = 50
    """evaluation envs stepped together, with one batched denoising call per replanning step"""
    max_episode_steps: int = 300
    """step limit of an evaluation episode (Diffusion Policy: 300)"""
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
ARCH_KEYS = ("obs_type", "horizon", "obs_steps", "action_steps", "network", "embed_dim", "hidden_dim",
             "trans_dim", "n_heads", "n_layers", "diffusion_steps", "extra_sample_steps")


# ------------------------------------------------------------------------------------------------------ environment
# The dataset's 9 keypoints are fixed points of the T block, in the block's frame (pixels), moved rigidly by the block
# pose. These values are the median of R(-angle) (keypoint - position) over the 25,650 dataset frames; the unit test
# `test_keypoints_match_dataset` re-derives them.
KEYPOINTS_LOCAL = np.array([
    [9.269787, 90.040974], [-60.983472, -1.186730], [60.912755, -1.393363],
    [-0.270504, 25.543625], [-14.064927, 122.815854], [39.002738, 32.857404],
    [-39.966414, 32.729655], [-16.824344, 62.863179], [23.541461, -1.700288],
], dtype=np.float64)


def block_keypoints(block_pose: np.ndarray) -> np.ndarray:
    """(N, 3) block [x, y, angle] -> (N, 9, 2) keypoints in pixels."""
    cos, sin = np.cos(block_pose[:, 2:3]), np.sin(block_pose[:, 2:3])  # (N, 1)
    x, y = KEYPOINTS_LOCAL[None, :, 0], KEYPOINTS_LOCAL[None, :, 1]  # (1, 9)
    rotated = np.stack([cos * x - sin * y, sin * x + cos * y], axis=-1)  # (N, 9, 2)
    return block_pose[:, None, :2] + rotated


def state_to_obs(state: np.ndarray, obs_type: str) -> np.ndarray:
    """(N, 5) [agent_x, agent_y, block_x, block_y, block_angle] -> (N, obs_dim) policy observation.

    keypoints: [9 keypoints flattened (18), agent xy (2)], the order of Diffusion Policy's PushTLowdimDataset.
    """
    if obs_type == "state":
        return state.astype(np.float32)
    keypoints = block_keypoints(state[:, 2:5]).reshape(len(state), 18)  # (N, 18)
    return np.concatenate([keypoints, state[:, :2]], axis=-1).astype(np.float32)  # (N, 20)


def make_env(max_episode_steps: int):
    def thunk():
        # obs_type="state" gives the exact simulator pose; `state_to_obs` turns it into the policy's observation.
        return gym.make("gym_pusht/PushT-v0", obs_type="state", render_mode="rgb_array",
                        max_episode_steps=max_episode_steps, visualization_width=256, visualization_height=256)
    return thunk


def dp_initial_state(seed: int) -> np.ndarray:
    """Diffusion Policy's test state for `seed` (PushTEnv.reset): [agent x, agent y, block x, block y, block angle].

    DP draws it with the legacy np.random.RandomState(seed); gym-pusht's reset(seed) draws from gymnasium's PCG64
    generator instead, so the same seed gives another state there (benchmarks/pusht_protocols.py evaluates from
    those, and from CleanDiffuser's single state).
    """
    rs = np.random.RandomState(seed)
    agent = [rs.randint(50, 450), rs.randint(50, 450)]
    block = [rs.randint(100, 400), rs.randint(100, 400)]
    return np.array(agent + block + [rs.randn() * 2 * np.pi - np.pi], dtype=np.float64)


def initial_states(args) -> np.ndarray:
    """(eval_episodes, 5) initial states of the evaluation episodes; episode i starts from the state of seed
    eval_seed + i, set through gym-pusht's `reset_to_state`, which, like Diffusion Policy's test envs
    (`legacy_test: True` in its pusht_lowdim task), sets the block's position before its angle."""
    return np.stack([dp_initial_state(seed) for seed in range(args.eval_seed, args.eval_seed + args.eval_episodes)])


# ------------------------------------------------------------------------------------------------------------- data
DATASET_RELPATH = "pusht/pusht_cchi_v7_replay.zarr"


def data_roots() -> list:
    """Where datasets are looked for: data/ in the current directory, then data/ beside this file."""
    return list(dict.fromkeys([Path.cwd() / "data", Path(__file__).resolve().parent / "data"]))


def locate_dataset(args: Args) -> str:
    """--dataset-path, then data/pusht/... (in the current directory, then beside this file), then the download."""
    if args.dataset_path is not None:
        if not os.path.exists(args.dataset_path):
            raise UserError(f"--dataset-path {args.dataset_path} does not exist")
        return args.dataset_path
    roots = data_roots()
    for root in roots:
        if (root / DATASET_RELPATH).exists():
            return str(root / DATASET_RELPATH)
    target = Path(__file__).resolve().parent / "data" / DATASET_RELPATH
    try:
        download_dataset(args.dataset_url, target)
    except Exception as exc:  # any network or archive failure ends in the same clear message
        tried = ", ".join(str(root / DATASET_RELPATH) for root in roots)
        raise UserError(f"no Push-T dataset found (tried {tried}) and downloading {args.dataset_url} failed "
                        f"({type(exc).__name__}: {exc}); download pusht.zip by hand and pass --dataset-path")
    return str(target)


def download_dataset(url: str, target: Path):
    """Download pusht.zip with a progress bar and move its pusht_cchi_v7_replay.zarr to `target`."""
    with tempfile.TemporaryDirectory() as tmp:
        archive = os.path.join(tmp, "pusht.zip")
        with urllib.request.urlopen(url, timeout=30) as response, open(archive, "wb") as out:
            with tqdm(total=int(response.headers.get("Content-Length") or 0), unit="B", unit_scale=True,
                      desc="downloading pusht.zip") as bar:
                while chunk := response.read(1 << 20):
                    bar.update(out.write(chunk))
        with zipfile.ZipFile(archive) as zf:
            zf.extractall(tmp)
        found = list(Path(tmp).rglob(target.name))
        if not found:
            raise RuntimeError(f"the archive holds no {target.name}")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(found[0]), str(target))


def load_pusht_zarr(path: str) -> dict:
    """Read Diffusion Policy's replay buffer, data/{state,action,keypoint} and meta/episode_ends, and say in one line
    what is wrong with a damaged or partial download."""
    try:
        root = zarr.open_group(path, mode="r")
    except Exception as exc:
        raise UserError(f"{path} is not a readable zarr group ({type(exc).__name__}); re-download the dataset")
    arrays = {}
    for key, tail in (("data/state", (5,)), ("data/action", (2,)), ("data/keypoint", (9, 2)),
                      ("meta/episode_ends", ())):
        array = root.get(key)
        if array is None:
            raise UserError(f"{path} has no '{key}' array; the dataset is incomplete, re-download it")
        if tuple(array.shape[1:]) != tail:
            raise UserError(f"{path}: '{key}' has shape {tuple(array.shape)}, expected (N, *{tail})")
        if array.nchunks_initialized != array.nchunks:  # zarr silently fills a missing chunk with its fill value
            raise UserError(f"{path}: '{key}' is missing {array.nchunks - array.nchunks_initialized} of its "
                            f"{array.nchunks} chunks; the dataset is incomplete, re-download it")
        arrays[key.split("/")[1]] = np.asarray(array[:])
    n, ends = len(arrays["state"]), arrays["episode_ends"].astype(np.int64)
    if len(arrays["action"]) != n or len(ends) == 0 or ends[-1] != n or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise UserError(f"{path}: the lengths of state and action and meta/episode_ends disagree; re-download it")
    arrays["episode_ends"] = ends
    return arrays


def dataset_identity(path: str) -> dict:
    """Which data a run learned from, kept in its checkpoint and eval.json: the absolute path and the size in bytes
    (of every file, for a folder such as the zarr store). benchmarks/dataset_hash.py hashes the content."""
    root = Path(path)
    files = [p for p in root.rglob("*") if p.is_file()] if root.is_dir() else [root]
    return {"path": str(root.resolve()), "bytes": sum(f.stat().st_size for f in files)}


def load_dataset(args) -> dict:
    """The training data of the benchmark: per-frame observations and actions, and each episode's end index."""
    path = locate_dataset(args)
    data = load_pusht_zarr(path)
    return {"obs": state_to_obs(data["state"], args.obs_type), "action": data["action"].astype(np.float32),
            "episode_ends": data["episode_ends"], "source": dataset_identity(path)}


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
    """The windows the training loop draws from: the obs_steps observations and, from the newest of them on, the
    `horizon` actions to predict, padded by obs_steps - 1 frames before an episode and action_steps - 1 after it."""
    window = args.obs_steps - 1 + args.horizon
    return make_windows(episode_ends, episodes, window, args.obs_steps - 1, args.action_steps - 1)


def window_tensors(frames: torch.Tensor, obs_all: torch.Tensor, action_all: torch.Tensor, args) -> tuple:
    """A batch of windows, (B, obs_steps - 1 + horizon) frame indices -> what the policy sees, the observations of
    the first obs_steps frames (B, To, Do), and what it learns to predict, the actions from the newest observation
    on (B, H, Da)."""
    return obs_all[frames[:, :args.obs_steps]], action_all[frames[:, args.obs_steps - 1:]]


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
class TimeSiren(nn.Module):
    """Pearce's embedding of a scalar (the diffusion step k/K, or a token position): Linear, sine, Linear."""

    def __init__(self, dim: int):
        super().__init__()
        self.lin1 = nn.Linear(1, dim, bias=False)
        self.lin2 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lin2(torch.sin(self.lin1(x)))  # (B, 1) -> (B, dim)


class FCBlock(nn.Module):
    """Linear -> BatchNorm -> GELU (Pearce et al.)."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.block = nn.Sequential(nn.Linear(in_dim, out_dim), nn.BatchNorm1d(out_dim), nn.GELU())

    def forward(self, x):
        return self.block(x)


class DiffusionBCNet(nn.Module):
    """Pearce et al.'s denoiser eps(a^k, k, O): (B, H, Da), (B,), (B, To, Do) -> (B, H, Da).

    Each observation step goes through one shared embedding MLP, the noisy action (flattened, H x Da) through
    another, and k/K through a TimeSiren. Then:
    - mlp-sieve: h1 = FC([o_1 .. o_To, t, a]);  h_{i+1} = FC([h_i / sqrt2, a^k, k/K]) + h_i / sqrt2  (twice);
      out = Linear([h3, a^k, k/K]). The raw step and noisy action are re-concatenated after every hidden layer.
    - transformer: the To + 2 embeddings become tokens (projected to trans_dim, plus a TimeSiren position
      embedding), pass `n_layers` self-attention encoder layers, and are flattened into a Linear output.
    """

    def __init__(self, obs_dim: int, action_dim: int, horizon: int, obs_steps: int, network: str = "mlp-sieve",
                 embed_dim: int = 128, hidden_dim: int = 512, trans_dim: int = 64, n_heads: int = 16,
                 n_layers: int = 4, num_steps: int = 50):
        super().__init__()
        self.network, self.num_steps = network, num_steps  # the step input is k / num_steps
        y_dim = horizon * action_dim
        self.obs_embed = nn.Sequential(nn.Linear(obs_dim, embed_dim), nn.LeakyReLU(), nn.Linear(embed_dim, embed_dim))
        self.action_embed = nn.Sequential(nn.Linear(y_dim, embed_dim), nn.LeakyReLU(),
                                          nn.Linear(embed_dim, embed_dim))
        self.step_embed = TimeSiren(embed_dim)
        if network == "mlp-sieve":
            self.fc1 = FCBlock((obs_steps + 2) * embed_dim, hidden_dim)
            self.fc2 = FCBlock(hidden_dim + y_dim + 1, hidden_dim)
            self.fc3 = FCBlock(hidden_dim + y_dim + 1, hidden_dim)
            self.out = nn.Linear(hidden_dim + y_dim + 1, y_dim)
        else:
            self.to_token = nn.ModuleDict({name: nn.Linear(embed_dim, trans_dim) for name in ("obs", "step", "action")})
            self.position = TimeSiren(trans_dim)
            layer = nn.TransformerEncoderLayer(trans_dim, n_heads, 4 * trans_dim, dropout=0.0, activation="gelu",
                                               batch_first=True)
            self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
            self.out = nn.Linear((obs_steps + 2) * trans_dim, y_dim)

    def forward(self, noisy_actions: torch.Tensor, k: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        batch = noisy_actions.shape[0]
        a = noisy_actions.flatten(1)  # (B, H*Da)
        t = (k.float() / self.num_steps)[:, None]  # (B, 1), the step scaled to [0, 1)
        obs_e = self.obs_embed(obs)  # (B, To, e): one shared embedding per observation step
        step_e, action_e = self.step_embed(t), self.action_embed(a)  # (B, e)
        if self.network == "mlp-sieve":
            h = self.fc1(torch.cat([obs_e.flatten(1), step_e, action_e], dim=-1))  # (B, hidden)
            h = self.fc2(torch.cat([h / 1.414, a, t], dim=-1)) + h / 1.414
            h = self.fc3(torch.cat([h / 1.414, a, t], dim=-1)) + h / 1.414
            out = self.out(torch.cat([h, a, t], dim=-1))  # (B, H*Da)
        else:
            tokens = torch.cat([self.to_token["obs"](obs_e), self.to_token["step"](step_e)[:, None],
                                self.to_token["action"](action_e)[:, None]], dim=1)  # (B, To+2, trans_dim)
            positions = torch.arange(tokens.shape[1], device=a.device, dtype=torch.float32)[:, None]
            tokens = tokens + self.position(positions)[None]
            out = self.out(self.encoder(tokens).flatten(1))  # (B, H*Da)
        return out.view(batch, *noisy_actions.shape[1:])  # (B, H, Da)


def build_model(args, obs_dim: int, action_dim: int) -> DiffusionBCNet:
    return DiffusionBCNet(obs_dim, action_dim, args.horizon, args.obs_steps, args.network, args.embed_dim,
                          args.hidden_dim, args.trans_dim, args.n_heads, args.n_layers, args.diffusion_steps)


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
                     noise: Optional[torch.Tensor]) -> torch.Tensor:
        """One step of the sampler through the network, x_k -> x_{k-1}. k is a (1,) tensor rather than an int, so that
        one compiled graph (--compile) serves every step."""
        return self.step(model(x, k.expand(x.shape[0]), obs), k, x, noise)

    @torch.no_grad()
    def sample(self, model, obs: torch.Tensor, horizon: int, action_dim: int, generator, extra_steps: int = 0,
               denoise_step=None) -> torch.Tensor:
        """Draw normalized action chunks (B, H, Da) for observations (B, To, Do), through every step K-1 .. 0, then
        `extra_steps` more passes at the final level k = 0 ("Diffusion-X", Pearce et al. §5.1), each by
        `denoise_step` (self.denoise_step, or its torch.compile'd twin under --compile)."""
        shape = (obs.shape[0], horizon, action_dim)
        denoise_step = denoise_step or self.denoise_step
        x = torch.randn(shape, generator=generator, device=obs.device)
        for k in reversed(range(self.num_steps)):
            noise = torch.randn(shape, generator=generator, device=obs.device)
            x = denoise_step(model, x, torch.full((1,), k, device=obs.device), obs, noise)
        for _ in range(extra_steps):  # k = 0 adds no noise: each pass moves x to the network's clipped x0 estimate
            x = denoise_step(model, x, torch.zeros(1, device=obs.device, dtype=torch.long), obs, None)
        return x


# ------------------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(model, normalizer, diffusion, args, device, video_dir: Optional[str] = None, desc: str = "eval",
             states: Optional[np.ndarray] = None):
    """Roll out the policy in `args.eval_episodes` episodes, `args.num_envs` at a time, with receding horizon control.

    Each replanning step feeds the last `obs_steps` observations and executes `action_steps` of the `horizon`
    predicted actions; DiffusionBC's chunk starts at the newest observation:

        time:        t-1   t    t+1
        obs in:      o     o             obs_steps = 2 (o_{t-1}, o_t)
        predicted:         a             horizon = 1 (a_t)
        executed:          x             action_steps = 1 (a_t)

    Then the newest 2 observations are fed again at time t+1. At the start of an episode the first observation is
    repeated to fill the history, as the training windows repeat the first frame.

    Episodes start from `states` ((eval_episodes, 5), default `initial_states(args)`). Returns the per-episode seeds,
    initial states, scores (max over the episode of clip(coverage / 0.95, 0, 1)) and successes (coverage > 0.95 at
    some step), plus the median inference time per batched chunk and per batch-1 chunk.
    """
    model.eval()
    generator = torch.Generator(device=device).manual_seed(args.eval_seed)  # eval never touches the training RNG
    # --compile: one graph of static shapes for a denoising step (CUDA graphs on a GPU)
    denoise_step = compiled(diffusion.denoise_step, args, device) if args.compile else None
    num_envs = min(args.num_envs, args.eval_episodes)
    seeds = [args.eval_seed + i for i in range(args.eval_episodes)]
    states = initial_states(args) if states is None else states  # (E, 5)
    scores, successes, chunk_ms = [], [], []
    envs = gym.vector.SyncVectorEnv([make_env(args.max_episode_steps) for _ in range(num_envs)])
    bar = tqdm(total=args.eval_episodes, desc=desc, leave=False, **PROGRESS_BAR)
    for first in range(0, args.eval_episodes, num_envs):
        round_seeds = seeds[first:first + num_envs]
        n = len(round_seeds)
        state, _ = envs.reset(seed=round_seeds + [None] * (num_envs - n))  # also clears the vector env's autoreset
        for i in range(n):  # then each episode starts from its own initial state
            state[i] = envs.envs[i].reset(options={"reset_to_state": states[first + i]})[0]
        obs = state_to_obs(state, args.obs_type)  # (N, Do)
        history = np.repeat(obs[:, None], args.obs_steps, axis=1)  # (N, To, Do)
        done = np.zeros(num_envs, dtype=bool)
        done[n:] = True  # padding envs of a short last round
        best = np.zeros(num_envs)
        success = np.zeros(num_envs, dtype=bool)
        recorded = [i for i in range(n) if video_dir and first + i < args.video_episodes]  # the first episodes only
        frames = {i: [envs.envs[i].render()] for i in recorded}
        t = 0
        while t < args.max_episode_steps and not done.all():
            start = time.perf_counter()
            obs_t = normalizer["obs"].normalize(torch.as_tensor(history, device=device))
            chunk = diffusion.sample(model, obs_t, args.horizon, normalizer["action"].scale.numel(), generator,
                                     args.extra_sample_steps, denoise_step=denoise_step)
            chunk = normalizer["action"].unnormalize(chunk).cpu().numpy()  # (N, H, Da)
            if not np.isfinite(chunk[~done]).all():
                raise UserError("the policy produced non-finite actions; the weights have diverged: lower "
                                "--learning-rate")
            chunk_ms.append((time.perf_counter() - start) * 1000)
            for action in chunk[:, :args.action_steps].transpose(1, 0, 2):
                state, reward, terminated, truncated, _ = envs.step(action)  # action: (N, Da)
                live = ~done
                best[live] = np.maximum(best[live], reward[live])
                success[live] |= terminated[live]  # gym-pusht terminates exactly when coverage > 0.95
                for i in recorded:
                    if live[i]:
                        frames[i].append(envs.envs[i].render())
                done |= live & (terminated | truncated)
                history = np.concatenate([history[:, 1:], state_to_obs(state, args.obs_type)[:, None]], axis=1)
                t += 1
                if t >= args.max_episode_steps or done.all():
                    break
        scores.extend(best[:n].tolist())
        successes.extend(success[:n].tolist())
        for i in recorded:
            import imageio.v2 as imageio  # only needed for videos
            os.makedirs(video_dir, exist_ok=True)
            imageio.mimsave(os.path.join(video_dir, f"episode_{round_seeds[i]}.mp4"), frames[i], fps=10)
        bar.update(n)
    bar.close()
    envs.close()
    # Latency of one action chunk for a single env, the deployment case.
    single = normalizer["obs"].normalize(torch.as_tensor(history[:1], device=device))
    single_ms = []
    for _ in range(5):
        start = time.perf_counter()
        diffusion.sample(model, single, args.horizon, normalizer["action"].scale.numel(), generator,
                         args.extra_sample_steps, denoise_step=denoise_step).cpu()
        single_ms.append((time.perf_counter() - start) * 1000)
    model.train()
    return {"eval_states": "dp", "seeds": seeds, "initial_states": states.tolist(),
            "scores": scores, "successes": successes,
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
        (args.env_id != "pusht", f"--env-id {args.env_id} is not supported by this file; use --env-id pusht"),
        (min(args.obs_steps, args.action_steps, args.horizon) < 1,
         "--horizon, --obs-steps and --action-steps must all be at least 1"),
        (args.action_steps > args.horizon,
         f"--action-steps {args.action_steps} is more than the --horizon {args.horizon} predicted actions; lower it "
         f"or raise --horizon"),
        (args.network == "transformer" and args.trans_dim % args.n_heads != 0,
         f"--trans-dim {args.trans_dim} is not divisible by --n-heads {args.n_heads}"),
        (min(args.embed_dim, args.hidden_dim, args.trans_dim, args.n_layers) < 1,
         "--embed-dim, --hidden-dim, --trans-dim and --n-layers must be at least 1"),
        (args.extra_sample_steps < 0, "--extra-sample-steps must be 0 or more"),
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
    missing = [k for k in ("model", "ema", "optimizer", "lr_scheduler", "step", "rng", "normalizer", "args")
               if not isinstance(ckpt, dict) or k not in ckpt]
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
                result = evaluate(ema, normalizer, diffusion, args, device,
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
                "num_parameters": n_params, "train_seconds": train_seconds, "dataset": dataset})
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
