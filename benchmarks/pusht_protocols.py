"""Re-evaluate Push-T checkpoints from the initial states of another protocol than the scripts' own (`dp`, Diffusion
Policy's test states), and collect the evaluations as a run of their own.

    gym     episode i starts from the state gym-pusht's reset(seed=eval_seed + i) draws (gymnasium's PCG64 seeding),
            set with reset_to_state as the dp states are (the block's position before its angle).
    single  CleanDiffuser's protocol (pipelines/dp_pusht.py): numpy seeded with the training seed, then one env that
            draws its seed once, np.random.randint(0, 25536), and is never reseeded, so every episode starts from
            Diffusion Policy's state of that env seed (training seed 0: env seed 2732). Its env sets a state on a
            fresh pymunk space, the block's angle before its position.

Each checkpoint goes through benchmarks/evaluate_checkpoint.py, so through the evaluate() of the script that wrote it
(dit1dlnet_pusht.py, diffusion_policy_unet.py or diffusion_bc.py), with the run's own evaluation settings unless a flag
changes them; only the initial states differ. Pass one checkpoint, or a run folder: its checkpoint_<step>.pt files (from
--keep-checkpoints) and checkpoint.pt, one per step. The evaluations land in
runs/<env_id>__<exp_name>-<protocol>__<seed>__<time>/eval.json, which results_table.py and plot_learning_curves.py
read like any run (the protocol in the exp_name keeps it out of the original run's group).

    python benchmarks/pusht_protocols.py runs/pusht__dit1dlnet_pusht_cpu__0__1797130968 --protocol gym
    python benchmarks/pusht_protocols.py runs/<run>/checkpoint.pt --protocol single --eval-episodes 10
"""
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))  # also when imported from elsewhere (the tests)
import evaluate_checkpoint as checkpoints  # noqa: E402  (the checkpoint's network and its script's evaluate)

REPO = Path(__file__).resolve().parents[1]
load_script = checkpoints.load_script
PUSHT_SCRIPTS = ("dit1dlnet_pusht.py", "diffusion_policy_unet.py", "diffusion_bc.py")


@dataclass
class Args:
    path: tyro.conf.Positional[str]
    """a checkpoint, or a run folder holding checkpoint_<step>.pt and/or checkpoint.pt"""
    protocol: Literal["gym", "single"]
    """the initial states: gym = gym-pusht's reset(seed) draw; single = CleanDiffuser's one state"""
    seed: Optional[int] = None
    """the training seed that picks `single`'s state, also the seed of torch, numpy and random (default: the run's)"""
    eval_episodes: Optional[int] = None
    """episodes per checkpoint (default: the run's)"""
    eval_seed: Optional[int] = None
    """seed of the first episode (default: the run's)"""
    num_envs: Optional[int] = None
    """episodes run at once (default: the run's)"""
    max_episode_steps: Optional[int] = None
    """episode length limit (default: the run's)"""
    capture_video: bool = False
    """record the first episodes of each evaluation under <out>/videos/<step>"""
    cuda: bool = True
    """evaluate on the GPU when there is one"""
    num_threads: int = 0
    """torch CPU threads (0: torch's default)"""
    out_dir: str = "runs"
    """where the new run folder goes"""


# ------------------------------------------------------------------------------------------------- initial states
def gym_initial_state(seed: int) -> np.ndarray:
    """The state gym-pusht's reset(seed=seed) draws (its `np_random`, gymnasium's seeding of PCG64)."""
    rng, _ = gym.utils.seeding.np_random(seed)
    agent = [rng.integers(50, 450), rng.integers(50, 450)]
    block = [rng.integers(100, 400), rng.integers(100, 400)]
    return np.array(agent + block + [rng.uniform(-np.pi, np.pi)], dtype=np.float64)


def cleandiffuser_env_seed(seed: int) -> int:
    """The one env seed CleanDiffuser's Push-T pipeline draws for training seed `seed` (numpy's global RNG, seeded
    with the training seed, then np.random.randint(0, 25536) once, when the env is built)."""
    return int(np.random.RandomState(seed).randint(0, 25536))


def protocol_states(script, protocol: str, args) -> np.ndarray:
    """(eval_episodes, 5) initial states of the episodes, in episode order; episode i has seed eval_seed + i."""
    if protocol == "single":
        state = script.dp_initial_state(cleandiffuser_env_seed(args.seed))
        return np.repeat(state[None], args.eval_episodes, axis=0)
    return np.stack([gym_initial_state(seed) for seed in range(args.eval_seed, args.eval_seed + args.eval_episodes)])


def set_pusht_state(env, state):
    """Put an unwrapped PushTEnv in a state exactly.

    The block's angle is set before its position: pymunk rotates bodies about their centre of gravity, so setting
    the angle last (as gym-pusht's `reset_to_state` does) moves the block away from the given pose.
    """
    env.agent.position = list(state[:2])
    env.block.angle = float(state[4])
    env.block.position = list(state[2:4])
    env.space.step(env.dt)


class CleanDiffuserReset(gym.Wrapper):
    """gym-pusht whose reset(options={"reset_to_state": s}) ends as CleanDiffuser's env sets a state: after the
    env's own reset, a fresh space (`_setup`), then the block's angle before its position."""

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        if options is None or "reset_to_state" not in options:
            return obs, info
        env = self.env.unwrapped
        env._setup()
        set_pusht_state(env, options["reset_to_state"])
        return env.get_obs(), info


def evaluate_checkpoint(script, ckpt: dict, path: str, flags: Args, video_dir: Optional[str] = None) -> dict:
    """evaluate_checkpoint.py's evaluation of the checkpoint, at the run's own evaluation settings unless a flag here
    changes them, from the protocol's initial states (and, for `single`, with its setter)."""
    argv = [f"--num-threads={flags.num_threads}", "--cuda" if flags.cuda else "--no-cuda"]
    changed = ("seed", "eval_episodes", "eval_seed", "num_envs", "max_episode_steps")
    argv += [f"--{k.replace('_', '-')}={getattr(flags, k)}" for k in changed if getattr(flags, k) is not None]
    args = checkpoints.eval_args(script, ckpt, argv)  # checked as the script checks its flags
    make_env = script.make_env
    if flags.protocol == "single":
        script.make_env = lambda max_steps: (lambda: CleanDiffuserReset(make_env(max_steps)()))
    try:
        result = checkpoints.evaluate_checkpoint(script, ckpt, path, args, video_dir,
                                                 desc=f"{flags.protocol} @ {ckpt['step']}",
                                                 states=protocol_states(script, flags.protocol, args))
    finally:
        script.make_env = make_env
    result["eval_states"] = flags.protocol
    return result


# ------------------------------------------------------------------------------------------------ checkpoints
def checkpoint_files(path: str) -> list:
    """The checkpoint itself, or a run folder's checkpoint_<step>.pt by step, then its checkpoint.pt."""
    if os.path.isfile(path):
        return [path]
    kept = [p for p in Path(path).glob("checkpoint_*.pt") if re.fullmatch(r"checkpoint_\d+\.pt", p.name)]
    files = sorted(kept, key=lambda p: int(p.stem.split("_")[1])) + sorted(Path(path).glob("checkpoint.pt"))
    return [str(p) for p in files]


def fail(message: str):
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


if __name__ == "__main__":
    flags = tyro.cli(Args)
    if not os.path.exists(flags.path):
        fail(f"{flags.path} does not exist")
    files = checkpoint_files(flags.path)
    if not files:
        fail(f"{flags.path} holds no checkpoint_<step>.pt or checkpoint.pt (save them with --save-model "
             f"--keep-checkpoints)")
    try:  # the script that wrote it, whose evaluate() is the one to run
        name = torch.load(files[0], map_location="cpu", weights_only=False).get("script")
    except Exception as exc:
        fail(f"{files[0]} is not a readable checkpoint ({type(exc).__name__})")
    if name not in PUSHT_SCRIPTS:
        fail(f"{files[0]} was written by {name or 'an unknown script'}, not by a Push-T script "
             f"({', '.join(PUSHT_SCRIPTS)})")
    script = load_script(name)
    out, evaluations, seen = None, [], set()
    for path in files:
        try:
            ckpt = script.load_checkpoint(path)
        except script.UserError as exc:
            fail(str(exc))
        if ckpt["step"] in seen:  # checkpoint.pt is the last checkpoint_<step>.pt again
            continue
        seen.add(ckpt["step"])
        if out is None:
            saved = ckpt["args"]
            out = os.path.join(flags.out_dir, f"{saved['env_id']}__{saved['exp_name']}-{flags.protocol}__"
                                              f"{saved['seed']}__{int(time.time())}")
            if os.path.exists(out):
                fail(f"{out} already exists; wait a second and start again")
            os.makedirs(out)
        video_dir = os.path.join(out, "videos", str(ckpt["step"])) if flags.capture_video else None
        result = evaluate_checkpoint(script, ckpt, path, flags, video_dir)
        evaluations.append(result)
        evaluations.sort(key=lambda e: e["step"])
        script.write_json(os.path.join(out, "eval.json"), {
            "dataset": ckpt.get("dataset"), "evaluations": evaluations, "summary": script.summarize(evaluations),
            "protocol": flags.protocol, "source_run": ckpt["args"].get("run_name")})
        print(f"step {result['step']}: {flags.protocol} score {result['score']:.3f} success rate "
              f"{result['success_rate']:.3f} ({len(result['scores'])} episodes, {result['eval_seconds']:.1f} s)",
              flush=True)
    print(f"-> {out}/eval.json")
