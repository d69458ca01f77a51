"""Re-evaluate every kept checkpoint of a run (runs/<run>/checkpoint_<step>.pt, from --keep-checkpoints) with other
evaluation flags, e.g. more episodes or another --eval-seed, and collect the results as a run of their own. For
Push-T's other initial states (gym-pusht's, CleanDiffuser's) use benchmarks/pusht_protocols.py.

Each checkpoint goes through benchmarks/evaluate_checkpoint.py: the evaluate() of the script that trained it, no
dataset needed. The evaluations land in runs/<env_id>__<exp_name>-<tag>__<seed>__<time>/eval.json, which
benchmarks/results_table.py and plot_learning_curves.py read like any run.

    python benchmarks/reevaluate_run.py runs/<run> --tag ep100 --flags="--eval-episodes 100 --num-threads 1"
"""
import glob
import os
import re
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import evaluate_checkpoint as checkpoints  # noqa: E402  (the checkpoint's network and its script's evaluate)


@dataclass
class Args:
    run: tyro.conf.Positional[str]
    """the run folder holding checkpoint_<step>.pt files"""
    tag: str
    """added to the exp_name of the new run (e.g. ep100)"""
    flags: str = ""
    """evaluation flags for every checkpoint, as evaluate_checkpoint.py takes them, in one string:
    --flags="--eval-episodes 100 --num-threads 1\""""


if __name__ == "__main__":
    args = tyro.cli(Args)
    checkpoints_found = sorted(glob.glob(os.path.join(args.run, "checkpoint_*.pt")),
                               key=lambda p: int(re.search(r"checkpoint_(\d+)\.pt$", p).group(1)))
    if not checkpoints_found:
        print(f"error: {args.run} holds no checkpoint_<step>.pt (the run needs --keep-checkpoints)", file=sys.stderr)
        raise SystemExit(2)
    out_dir, evaluations = None, []
    for path in checkpoints_found:
        try:
            script, ckpt = checkpoints.load(path)
            eval_args = checkpoints.eval_args(script, ckpt, shlex.split(args.flags))
            if out_dir is None:
                saved = ckpt["args"]
                out_dir = os.path.join("runs", f"{saved['env_id']}__{saved['exp_name']}-{args.tag}__{saved['seed']}__"
                                               f"{int(time.time())}")
                if os.path.exists(out_dir):
                    raise checkpoints.UserError(f"{out_dir} already exists; wait a second and start again")
                os.makedirs(out_dir)
            video_dir = os.path.join(out_dir, "videos", str(ckpt["step"])) if eval_args.capture_video else None
            result = checkpoints.evaluate_checkpoint(script, ckpt, path, eval_args, video_dir,
                                                     desc=f"eval @ {ckpt['step']}")
        except checkpoints.UserError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(2)
        evaluations.append(result)
        print(f"step {result['step']}: score {result['score']:.3f} success {result['success_rate']:.3f}", flush=True)
        script.write_json(os.path.join(out_dir, "eval.json"), {
            "dataset": ckpt.get("dataset"), "evaluations": evaluations, "summary": script.summarize(evaluations),
            "source_run": os.path.basename(os.path.normpath(args.run)), "eval_flags": args.flags})
    print(f"-> {out_dir}/eval.json")
