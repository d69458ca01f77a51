"""Re-evaluate every kept checkpoint of a run (runs/<run>/checkpoint_<step>.pt, from --keep-checkpoints) with other
evaluation flags, e.g. more episodes or another --eval-seed, and collect the results as a run of their own. For
Push-T's other initial states (gym-pusht's, CleanDiffuser's) use benchmarks/pusht_protocols.py.

Each checkpoint goes through the script that trained it with --eval-only (its own evaluation code, no dataset
needed). The evaluations land in runs/<env_id>__<exp_name>-<tag>__<seed>__<time>/eval.json, which
benchmarks/results_table.py and plot_learning_curves.py read like any run.

    python benchmarks/reevaluate_run.py runs/<run> --tag ep100 --flags="--eval-episodes 100 --num-threads 1"
"""
import glob
import json
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Optional

import torch
import tyro

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Args:
    run: tyro.conf.Positional[str]
    """the run folder holding checkpoint_<step>.pt files"""
    tag: str
    """added to the exp_name of the new run (e.g. ep100)"""
    script: Optional[str] = None
    """the script that trained the run (default: the one its checkpoints name)"""
    flags: str = ""
    """flags for every --eval-only call, as one string: --flags="--eval-episodes 100 --num-threads 1\""""


if __name__ == "__main__":
    args = tyro.cli(Args)
    checkpoints = sorted(glob.glob(os.path.join(args.run, "checkpoint_*.pt")),
                         key=lambda p: int(re.search(r"checkpoint_(\d+)\.pt$", p).group(1)))
    if not checkpoints:
        print(f"error: {args.run} holds no checkpoint_<step>.pt (the run needs --keep-checkpoints)", file=sys.stderr)
        raise SystemExit(2)
    first = torch.load(checkpoints[0], map_location="cpu", weights_only=False)
    script = args.script or first.get("script")
    if script is None:
        print("error: the checkpoints do not name their script; pass --script", file=sys.stderr)
        raise SystemExit(2)
    saved = first["args"]
    name = f"{saved['env_id']}__{saved['exp_name']}-{args.tag}__{saved['seed']}__{int(time.time())}"
    out_dir = os.path.join("runs", name)
    os.makedirs(out_dir)
    evaluations = []
    for path in checkpoints:
        work = os.path.join(out_dir, "eval_only")
        os.makedirs(work, exist_ok=True)
        cmd = [sys.executable, os.path.join(REPO, script), "--eval-only", "--checkpoint", os.path.abspath(path),
               "--seed", str(saved["seed"]), *shlex.split(args.flags)]
        proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            raise SystemExit(proc.returncode)
        [result_dir] = glob.glob(os.path.join(work, "runs", "*"))
        with open(os.path.join(result_dir, "eval.json")) as f:
            report = json.load(f)
        result = report["evaluations"][0]
        evaluations.append(result)
        os.rename(result_dir, os.path.join(out_dir, f"eval_{result['step']}"))
        print(f"step {result['step']}: score {result['score']:.3f} success {result['success_rate']:.3f}", flush=True)
    with open(os.path.join(out_dir, "eval.json"), "w") as f:
        json.dump({"dataset": report.get("dataset"), "evaluations": evaluations,
                   "source_run": os.path.basename(os.path.normpath(args.run)), "eval_only_flags": args.flags}, f,
                  indent=2)
    print(f"-> {out_dir}/eval.json")
