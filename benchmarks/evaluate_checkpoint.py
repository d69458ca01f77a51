"""Evaluate a checkpoint with the evaluation code of the script that wrote it, and write the result as a run folder.

The checkpoint names its script (dit1dlnet_pusht.py, diffusion_bc_kitchen.py, bc_rnn.py, ...). That script is
imported from this repository, the evaluated network (the EMA weights; BC-RNN's trained ones) is built from the
checkpoint's architecture flags and weights, and the script's own `evaluate` rolls it out. No dataset is needed:
the normalizer statistics, and on robomimic and Kitchen the env_args that build the evaluation env, come from the
checkpoint. Every flag of the script may follow the checkpoint; its
default is the value the run trained with, so without flags the run's own evaluation is repeated. The architecture
flags are fixed by the checkpoint.

    python benchmarks/evaluate_checkpoint.py runs/<run>/checkpoint.pt
    python benchmarks/evaluate_checkpoint.py runs/<run>/checkpoint.pt --eval-episodes 100 --eval-seed 0 --capture-video

The result lands in runs/<env_id>__<exp_name>__<seed>__<time>__eval/eval.json (and TensorBoard), in the layout of a
training run's eval.json with one evaluation; results_table.py leaves such `__eval` folders out of its tables.
benchmarks/pusht_protocols.py and reevaluate_run.py build on the functions here.
"""
import dataclasses
import importlib.util
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ("dit1dlnet_pusht.py", "diffusion_policy_unet.py", "diffusion_bc.py",
           "dit1dlnet_robomimic.py", "diffusion_policy_unet_robomimic.py", "diffusion_bc_robomimic.py",
           "dit1dlnet_kitchen.py", "diffusion_policy_unet_kitchen.py", "diffusion_bc_kitchen.py", "bc_rnn.py")


class UserError(Exception):
    """A problem with the user's input: reported as one line, without a traceback."""


def load_script(name: str):
    """Import one of the repository's scripts as a module (its training loop sits behind `if __name__`). The
    repository goes on sys.path, which multiprocessing hands to the evaluation's env worker processes: they import
    the script's env classes by name."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    return importlib.import_module(name[:-len(".py")])


def load(path: str) -> tuple:
    """(script module, checkpoint) for a checkpoint file, checked by the script that wrote it."""
    if not os.path.isfile(path):
        raise UserError(f"{path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise UserError(f"{path} is not a readable checkpoint ({type(exc).__name__})")
    name = ckpt.get("script") if isinstance(ckpt, dict) else None
    if name not in SCRIPTS:
        raise UserError(f"{path} was not written by a script of this repository ({', '.join(SCRIPTS)})")
    script = load_script(name)
    try:
        return script, script.load_checkpoint(path)  # the script's own checks: its keys and architecture flags
    except script.UserError as exc:
        raise UserError(str(exc))


def eval_args(script, ckpt: dict, argv: list):
    """The script's Args as the run trained with them, with the flags in `argv` on top. The architecture flags
    cannot change: the weights are built for them."""
    import tyro

    names = {f.name for f in dataclasses.fields(script.Args)}
    saved = script.Args(**{k: v for k, v in ckpt["args"].items() if k in names})
    args = tyro.cli(script.Args, default=saved, args=argv, prog="evaluate_checkpoint.py CHECKPOINT")
    changed = [f"--{k.replace('_', '-')}" for k in script.ARCH_KEYS if getattr(args, k) != getattr(saved, k)]
    if changed:
        raise UserError(f"{', '.join(changed)}: fixed by the checkpoint (architecture flags); drop them")
    try:
        script.check_args(args)  # e.g. --num-envs 0
    except script.UserError as exc:
        raise UserError(str(exc))
    return args


def build_policy(script, ckpt: dict, args, device) -> tuple:
    """(network, normalizer, sampler) as the run evaluated them: the EMA weights and the DDPM of the diffusion
    scripts; BC-RNN's trained weights, and no sampler (its evaluate takes none). The dims come from the normalizer
    statistics."""
    normalizer = {k: script.Normalizer(v["low"], v["high"]).to(device) for k, v in ckpt["normalizer"].items()}
    obs_dim, action_dim = (normalizer[k].low.numel() for k in ("obs", "action"))
    network = script.build_model(args, obs_dim, action_dim).to(device).requires_grad_(False)
    network.load_state_dict(ckpt["ema"] if "ema" in ckpt else ckpt["model"])
    return network, normalizer, script.DDPM(args.diffusion_steps, device) if hasattr(script, "DDPM") else None


def evaluate_checkpoint(script, ckpt: dict, path: str, args, video_dir=None, desc: str = "eval", **kwargs) -> dict:
    """One evaluation of the checkpoint through the script's `evaluate`, as a training run records it, with the
    checkpoint's path. `kwargs` go to `evaluate` (Push-T: `states`, the initial states)."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.num_threads > 0:
        torch.set_num_threads(args.num_threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = args.tf32  # as the scripts set it
    network, normalizer, diffusion = build_policy(script, ckpt, args, device)
    sampler = () if diffusion is None else (diffusion,)
    env = (ckpt["env_args"],) if "env_args" in ckpt else ()  # robomimic and Kitchen build their env from these
    start = time.time()
    try:
        result = script.evaluate(network, normalizer, *sampler, *env, args, device, video_dir, desc=desc, **kwargs)
    except script.UserError as exc:
        raise UserError(str(exc))
    result.update(step=ckpt["step"], checkpoint=os.path.abspath(path), eval_seconds=round(time.time() - start, 1))
    return result


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1].startswith("-"):
        print(__doc__.strip().split("\n\n")[2], file=sys.stderr)
        raise SystemExit(0 if sys.argv[1:2] in (["-h"], ["--help"]) else 2)
    try:
        script, ckpt = load(sys.argv[1])
        args = eval_args(script, ckpt, sys.argv[2:])
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2)
    from torch.utils.tensorboard import SummaryWriter

    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}__eval"
    run_dir = os.path.join("runs", run_name)
    if os.path.exists(run_dir):
        print(f"error: {run_dir} already exists; wait a second and start again", file=sys.stderr)
        raise SystemExit(2)
    os.makedirs(run_dir)
    try:
        result = evaluate_checkpoint(script, ckpt, sys.argv[1], args,
                                     os.path.join(run_dir, "videos") if args.capture_video else None)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2)
    eval_path = os.path.join(run_dir, "eval.json")
    device = "cuda" if torch.cuda.is_available() and args.cuda else "cpu"
    script.write_json(eval_path, {"dataset": ckpt.get("dataset"),
                                  "run": {"device": script.describe_device(torch.device(device), args),
                                          "tf32": args.tf32, "amp": getattr(args, "amp", "none"),
                                          "compile": getattr(args, "compile", False)},
                                  "evaluations": [result], "summary": script.summarize([result])})
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n%s" % "\n".join(
        f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items()))
    script.log_evaluation(writer, result, ckpt["step"])
    writer.close()
    print(f"step={ckpt['step']} score={result['score']:.3f} success_rate={result['success_rate']:.3f} "
          f"({args.eval_episodes} episodes from seed {args.eval_seed}, {result['eval_seconds']:.1f} s, "
          f"{result['inference_ms_batch1']:.1f} ms per chunk at batch 1) -> {eval_path}")
