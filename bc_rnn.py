"""BC-RNN (Mandlekar et al., CoRL 2021, "What Matters in Learning from Offline Human Demonstrations for Robot
Manipulation": robomimic's BC_RNN_GMM) on Push-T, in one file.

An LSTM reads the observations one frame at a time and, at every frame, outputs a 5-mode Gaussian mixture (GMM) over
the action. It learns by maximum likelihood on 10-frame windows, each started from a zero LSTM state. At test time it
acts once per env step, carrying its hidden state from step to step and zeroing it every 10 steps, as robomimic does.
No diffusion. Same data, evaluation protocol, logging and checkpoints as diffusion_bc.py; the network, its loss and
sampler, its flags and its one-action-per-step evaluation differ, and, as in robomimic, there is no EMA (the trained
weights are evaluated) and the learning rate is constant.

    python bc_rnn.py --seed 0            # robomimic's recipe (batch 100, 200,000 steps)
    python bc_rnn.py --help              # every flag

Data: the Diffusion Policy Push-T human demonstrations (pusht_cchi_v7_replay.zarr). Evaluation: gym-pusht. Push-T's
action is the agent's absolute target position, for every method. The settings are robomimic's paper config
(`generate_paper_configs.py`, `bc_config.py`), which Diffusion Policy's LSTM-GMM baseline also runs.
"""

# ---------------------------------------------------------------------------------------------------------- imports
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
    seq_length: int = 10
    """frames per training window, each window from a zero LSTM state (robomimic: train.seq_length 10)"""
    rnn_hidden_dim: int = 400
    """LSTM units per layer (robomimic's low-dim BC-RNN: 400)"""
    rnn_num_layers: int = 2
    """stacked LSTM layers (robomimic: 2)"""
    num_modes: int = 5
    """Gaussian modes of the action mixture (robomimic: gmm.num_modes 5)"""
    rnn_reset_every: int = 10
    """in evaluation, zero the LSTM state every this many env steps (robomimic: rnn.horizon 10); 0: never reset"""
    total_steps: int = 200_000
    """gradient steps (robomimic: 2000 epochs of 100 steps)"""
    batch_size: int = 100
    """batch size, in windows (robomimic)"""
    learning_rate: float = 1e-4
    """Adam learning rate, constant, without weight decay or gradient clipping (robomimic)"""
    eval_every: int = 20_000
    """evaluate (and checkpoint) every this many gradient steps; the final step is always evaluated (20,000: 10
    evaluations, so MAX, the best of the last 10, spans the run)"""
    eval_episodes: int = 50
    """episodes per evaluation (the standard protocol: 50)"""
    eval_seed: int = 100_000
    """seed of the first evaluation episode; episode i starts from Diffusion Policy's test state of eval_seed + i"""
    num_envs: int = 50
    """evaluation envs stepped together, with one batched LSTM step per env step"""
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
    tf32: bool = True
    """on a GPU, let float32 matmuls and convolutions use TF32 (`--no-tf32`: full float32); recorded in eval.json"""
    checkpoint_every: int = 0
    """with --save-model, also write the checkpoint every this many steps (0: only before each evaluation); a run
    stopped by SIGTERM or SIGUSR1 always writes one"""


# Architecture flags: a checkpoint can only be resumed or evaluated by a network built from the same values.
ARCH_KEYS = ("obs_type", "rnn_hidden_dim", "rnn_num_layers", "num_modes")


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
    """The windows the training loop draws from: `seq_length` frames starting at every frame of an episode, padded
    after its end by repeating the last frame (robomimic's SequenceDataset with pad_seq_length; no loss mask)."""
    return make_windows(episode_ends, episodes, args.seq_length, 0, args.seq_length - 1)


def window_tensors(frames: torch.Tensor, obs_all: torch.Tensor, action_all: torch.Tensor) -> tuple:
    """A batch of windows, (B, T) frame indices -> the observation of every frame (B, T, Do) and the action taken
    there (B, T, Da): one observation and one action per frame."""
    return obs_all[frames], action_all[frames]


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
class BCRNN(nn.Module):
    """robomimic's RNNGMMActorNetwork for low-dim observations: (B, T, Do) observations and an LSTM state (h, c) ->
    the action mixture at every step, means (B, T, K, Da), standard deviations (B, T, K, Da) and mode logits
    (B, T, K), and the LSTM state after the last step.

    - The observation enters the LSTM as it is: robomimic concatenates the low-dim keys with no encoder layers, and
      puts no MLP between the LSTM and the head (actor_layer_dims = ()).
    - Three linear heads read the top LSTM layer at each step: K means per action dim, squashed by tanh into the
      normalized action range [-1, 1]; K standard deviations, softplus + min_std (1e-4); and the K mixture logits.
    - In eval mode every standard deviation is exactly 1e-4 (robomimic's low_noise_eval), so a sampled action is the
      mean of a mode drawn from the logits, to within 1e-4.
    - A missing state is zeros, as at the start of every training window.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden_dim: int = 400, num_layers: int = 2, num_modes: int = 5,
                 min_std: float = 1e-4):
        super().__init__()
        self.num_modes, self.action_dim, self.min_std = num_modes, action_dim, min_std
        self.lstm = nn.LSTM(obs_dim, hidden_dim, num_layers, batch_first=True)
        self.mean = nn.Linear(hidden_dim, num_modes * action_dim)
        self.scale = nn.Linear(hidden_dim, num_modes * action_dim)
        self.logits = nn.Linear(hidden_dim, num_modes)

    def forward(self, obs: torch.Tensor, state: Optional[tuple] = None) -> tuple:
        out, state = self.lstm(obs, state)  # (B, T, hidden); h, c: (layers, B, hidden) each
        shape = (*out.shape[:2], self.num_modes, self.action_dim)
        means = torch.tanh(self.mean(out)).view(shape)  # (B, T, K, Da)
        if self.training:
            scales = (F.softplus(self.scale(out)) + self.min_std).view(shape)  # (B, T, K, Da)
        else:  # low_noise_eval: robomimic sets 1e-4 here, whatever min_std is
            scales = torch.full_like(means, 1e-4)
        return (means, scales, self.logits(out)), state  # logits: (B, T, K)


def build_model(args, obs_dim: int, action_dim: int) -> BCRNN:
    return BCRNN(obs_dim, action_dim, args.rnn_hidden_dim, args.rnn_num_layers, args.num_modes)


# ---------------------------------------------------------------------------------------------- loss and sampling
def gmm_log_prob(means: torch.Tensor, scales: torch.Tensor, logits: torch.Tensor,
                 actions: torch.Tensor) -> torch.Tensor:
    """The mixture's log-likelihood of `actions` (B, T, Da), with diagonal Gaussian modes (B, T, K, Da) and mode
    logits (B, T, K), per step (B, T):

        log p(a) = logsumexp_k [ log softmax(logits)_k + sum_d log N(a_d; mean_kd, scale_kd) ]

    robomimic's MixtureSameFamily(Categorical(logits), Independent(Normal(means, scales), 1)).log_prob. With
    scales near 1e-4 each dim can add up to -log(1e-4) - log(2 pi) / 2 = 8.3 nats, so a good fit has a negative
    loss."""
    z = (actions[..., None, :] - means) / scales  # (B, T, K, Da)
    log_normal = (-0.5 * z ** 2 - scales.log() - 0.5 * math.log(2 * math.pi)).sum(-1)  # (B, T, K)
    return torch.logsumexp(F.log_softmax(logits, dim=-1) + log_normal, dim=-1)  # (B, T)


def sample_gmm(means: torch.Tensor, scales: torch.Tensor, logits: torch.Tensor, generator) -> torch.Tensor:
    """One action (N, Da) from each of N mixtures, (N, K, Da), (N, K, Da), (N, K): a mode drawn from the logits, then
    a draw from that mode's Gaussian (robomimic samples the whole mixture, dist.sample()). Both draws come from
    `generator`, so an evaluation replays."""
    mode = torch.multinomial(logits.softmax(-1), 1, generator=generator)[:, 0]  # (N,)
    rows = torch.arange(len(mode), device=mode.device)
    mean, scale = means[rows, mode], scales[rows, mode]  # (N, Da)
    return mean + scale * torch.randn(mean.shape, generator=generator, device=mean.device)


# ------------------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(model, normalizer, args, device, video_dir: Optional[str] = None, desc: str = "eval",
             states: Optional[np.ndarray] = None):
    """Roll out the policy in `args.eval_episodes` episodes, `args.num_envs` at a time, one action per env step.

    Each step feeds every env's newest observation, with that env's LSTM state (h, c) from the step before, through
    one LSTM step, and executes one action drawn from the mixture. The state is zeroed every `rnn_reset_every`
    steps (robomimic's BC_RNN.get_action resets at counter % rnn.horizon == 0), as every training window starts
    from zeros; all envs of a round start together, so one step counter serves them all:

        time:        0     1     ...  9     10    11    ...  19    20
        obs in:      o     o     ...  o     o     o     ...  o     o        the newest observation only
        (h, c) in:   0     s_1   ...  s_9   0     s_11  ...  s_19  0        rnn_reset_every = 10 (0: only at t = 0)
        executed:    a     a     ...  a     a     a     ...  a     a        one action per step

    where s_t is the state the LSTM left after step t - 1. Episodes start from `states` ((eval_episodes, 5), default
    `initial_states(args)`). Returns the per-episode seeds, initial states, scores (max over the episode of
    clip(coverage / 0.95, 0, 1)) and successes (coverage > 0.95 at some step), plus the median inference time of
    one step (one LSTM step and one draw: BC-RNN's "chunk" is one action) for all envs and for a single env.
    """
    model.eval()  # low-noise: every standard deviation 1e-4
    generator = torch.Generator(device=device).manual_seed(args.eval_seed)  # eval never touches the training RNG
    num_envs = min(args.num_envs, args.eval_episodes)
    seeds = [args.eval_seed + i for i in range(args.eval_episodes)]
    states = initial_states(args) if states is None else states  # (E, 5)
    scores, successes, step_ms = [], [], []
    envs = gym.vector.SyncVectorEnv([make_env(args.max_episode_steps) for _ in range(num_envs)])
    bar = tqdm(total=args.eval_episodes, desc=desc, leave=False, **PROGRESS_BAR)
    for first in range(0, args.eval_episodes, num_envs):
        round_seeds = seeds[first:first + num_envs]
        n = len(round_seeds)
        state, _ = envs.reset(seed=round_seeds + [None] * (num_envs - n))  # also clears the vector env's autoreset
        for i in range(n):  # then each episode starts from its own initial state
            state[i] = envs.envs[i].reset(options={"reset_to_state": states[first + i]})[0]
        obs = state_to_obs(state, args.obs_type)  # (N, Do)
        done = np.zeros(num_envs, dtype=bool)
        done[n:] = True  # padding envs of a short last round
        best = np.zeros(num_envs)
        success = np.zeros(num_envs, dtype=bool)
        recorded = [i for i in range(n) if video_dir and first + i < args.video_episodes]  # the first episodes only
        frames = {i: [envs.envs[i].render()] for i in recorded}
        t = 0
        while t < args.max_episode_steps and not done.all():
            start = time.perf_counter()
            if t == 0 or args.rnn_reset_every > 0 and t % args.rnn_reset_every == 0:
                shape = (args.rnn_num_layers, num_envs, args.rnn_hidden_dim)
                hidden = (torch.zeros(shape, device=device), torch.zeros(shape, device=device))  # (h, c)
            obs_t = normalizer["obs"].normalize(torch.as_tensor(obs, device=device))[:, None]  # (N, 1, Do)
            (means, scales, logits), hidden = model(obs_t, hidden)  # row i of h, c is env i's
            action = sample_gmm(means[:, 0], scales[:, 0], logits[:, 0], generator)  # (N, Da)
            action = normalizer["action"].unnormalize(action).cpu().numpy()
            if not np.isfinite(action[~done]).all():
                raise UserError("the policy produced non-finite actions; the weights have diverged: lower "
                                "--learning-rate")
            step_ms.append((time.perf_counter() - start) * 1000)
            state, reward, terminated, truncated, _ = envs.step(action)  # every env, so one batch shape throughout
            live = ~done
            best[live] = np.maximum(best[live], reward[live])
            success[live] |= terminated[live]  # gym-pusht terminates exactly when coverage > 0.95
            for i in recorded:
                if live[i]:
                    frames[i].append(envs.envs[i].render())
            done |= live & (terminated | truncated)
            obs = state_to_obs(state, args.obs_type)
            t += 1
        scores.extend(best[:n].tolist())
        successes.extend(success[:n].tolist())
        for i in recorded:
            import imageio.v2 as imageio  # only needed for videos
            os.makedirs(video_dir, exist_ok=True)
            imageio.mimsave(os.path.join(video_dir, f"episode_{round_seeds[i]}.mp4"), frames[i], fps=10)
        bar.update(n)
    bar.close()
    envs.close()
    # Latency of one step for a single env, the deployment case: one LSTM step from a carried state, and one draw.
    single = normalizer["obs"].normalize(torch.as_tensor(obs[:1], device=device))[:, None]  # (1, 1, Do)
    single_hidden = (hidden[0][:, :1].contiguous(), hidden[1][:, :1].contiguous())
    single_ms = []
    for _ in range(5):
        start = time.perf_counter()
        (means, scales, logits), _ = model(single, single_hidden)
        sample_gmm(means[:, 0], scales[:, 0], logits[:, 0], generator).cpu()
        single_ms.append((time.perf_counter() - start) * 1000)
    model.train()
    return {"eval_states": "dp", "seeds": seeds, "initial_states": states.tolist(),
            "scores": scores, "successes": successes,
            "score": float(np.mean(scores)), "success_rate": float(np.mean(successes)),
            "rnn_reset_every": args.rnn_reset_every, "inference_ms_batch": float(np.median(step_ms)),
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
        (min(args.seq_length, args.rnn_hidden_dim, args.rnn_num_layers, args.num_modes) < 1,
         "--seq-length, --rnn-hidden-dim, --rnn-num-layers and --num-modes must all be at least 1"),
        (args.rnn_reset_every < 0, "--rnn-reset-every must be 0 (never reset) or more"),
        (min(args.batch_size, args.total_steps, args.eval_every, args.eval_episodes, args.num_envs) < 1,
         "--batch-size, --total-steps, --eval-every, --eval-episodes and --num-envs must be >= 1"),
    ]
    for bad, message in problems:
        if bad:
            raise UserError(message)


def describe_device(device, args) -> str:
    """The device a run trains on, as its first line names it."""
    if device.type == "cuda":
        return f"cuda:{torch.cuda.current_device()} ({torch.cuda.get_device_name()})"
    return "cpu (--cuda is on, but torch sees no usable GPU: training falls back to the CPU)" if args.cuda else "cpu"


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
    missing = [k for k in ("model", "optimizer", "step", "rng", "normalizer", "args")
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
    # the other scripts' record; no --amp or --compile here: torch.compile does not trace nn.LSTM (dynamo's
    # allow_rnn is off), which on a GPU cuDNN runs fused already
    run_info = {"device": describe_device(device, args), "tf32": args.tf32, "amp": "none", "compile": False}
    print(f"device: {run_info['device']}")

    # Data: the whole low-dim dataset lives on the device, normalized; batches are gathered by window index.
    episodes = select_episodes(data["episode_ends"], args.max_train_episodes, args.seed)
    windows = training_windows(data["episode_ends"], episodes, args)  # (W, T) frame indices
    obs_all = torch.as_tensor(data["obs"], device=device)  # (frames, Do)
    action_all = torch.as_tensor(data["action"], device=device)  # (frames, Da)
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
    model = build_model(args, obs_dim, action_dim).to(device)  # trained and evaluated: no EMA (robomimic)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"{type(model).__name__}: {n_params / 1e6:.3f}M parameters (obs {obs_dim}, action {action_dim}, "
          f"windows of {args.seq_length}) on {device}")
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=run_name, save_code=True)
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters",
                    "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{k}|{v}|" for k, v in vars(args).items()])))
    writer.add_scalar("charts/num_parameters", n_params, 0)

    # robomimic's optimizer: Adam at a constant learning rate, no weight decay (L2 0), no gradient clipping
    optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate,
                                 fused=True if device.type == "cuda" else None)  # one kernel per step on a GPU
    generator = torch.Generator(device=device).manual_seed(args.seed)  # the batches draw from this

    step, history, train_seconds = 0, [], 0.0  # training time excludes evaluations and accumulates across resumes
    if ckpt is not None:  # resume: every state the uninterrupted run would hold at this step
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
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
    # A checkpoint is written just before its evaluation (which changes no training state), so a run stopped during
    # an evaluation resumes at that step and evaluates it first.
    evaluate_now = ckpt is not None and (step % args.eval_every == 0 or step == args.total_steps) and \
        all(e["step"] != step for e in history)
    segment_start, segment_step = time.time(), step  # steps/s is measured between evaluations and checkpoints
    bar = tqdm(total=args.total_steps, initial=step, desc="train", dynamic_ncols=True, **PROGRESS_BAR)
    while step < args.total_steps or evaluate_now:
        # 3. The evaluation of the trained weights, when step 2 below has asked for one.
        if evaluate_now:
            eval_start = time.time()
            try:
                result = evaluate(model, normalizer, args, device, video_dir and os.path.join(video_dir, str(step)),
                                  desc=f"eval @ {step}")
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
        # 1. A batch of windows, each run through the LSTM from a zero state.
        frames = windows[torch.randint(0, len(windows), (args.batch_size,), generator=generator, device=device)]
        obs, actions = window_tensors(frames, obs_all, action_all)  # (B, T, Do), (B, T, Da)
        (means, scales, logits), _ = model(obs)  # (B, T, K, Da), (B, T, K, Da), (B, T, K)
        # 2. The mixture's negative log-likelihood, averaged over batch and time (algo/bc.py), and its gradient step.
        loss = -gmm_log_prob(means, scales, logits, actions).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        bar.update(1)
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
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], step)
            writer.add_scalar("charts/SPS", sps, step)
            bar.set_postfix(loss=f"{loss_value:.4f}", sps=f"{sps:.1f}", refresh=False)
        if evaluate_now or save_now:
            train_seconds += time.time() - segment_start
        # 4. The checkpoint: before each evaluation (--save-model), every --checkpoint-every steps, and on a signal.
        if save_now:
            path = os.path.join(run_dir, "checkpoint.pt")
            save_checkpoint(path, {
                "model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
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
