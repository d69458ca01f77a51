"""Plot evaluation score and success rate against training step from one or more runs' eval.json.

    python benchmarks/plot_learning_curves.py runs/<run_a> runs/<run_b> --labels DiT1dLnet UNet --out docs/curve.png
"""
import json
import os
import sys
from dataclasses import dataclass, field
from typing import List

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args:
    runs: tyro.conf.Positional[List[str]]
    """run folders (or eval.json files) to plot"""
    labels: List[str] = field(default_factory=list)
    """one legend label per run (default: the run folder names)"""
    out: str = "docs/learning_curve.png"
    """where to write the PNG"""
    title: str = "Push-T, 50 evaluation episodes per point"
    """the figure's title"""


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.labels and len(args.labels) != len(args.runs):
        print(f"error: {len(args.labels)} --labels for {len(args.runs)} runs; give one label per run", file=sys.stderr)
        raise SystemExit(2)
    fig, (ax_score, ax_success) = plt.subplots(1, 2, figsize=(11, 4))
    for index, run in enumerate(args.runs):
        path = run if run.endswith(".json") else os.path.join(run, "eval.json")
        if not os.path.isfile(path):
            print(f"error: {path} does not exist", file=sys.stderr)
            raise SystemExit(2)
        with open(path) as f:
            evaluations = json.load(f)["evaluations"]
        label = args.labels[index] if args.labels else os.path.basename(os.path.dirname(os.path.abspath(path)))
        steps = [e["step"] for e in evaluations]
        ax_score.plot(steps, [e["score"] for e in evaluations], marker="o", label=label)
        ax_success.plot(steps, [e["success_rate"] for e in evaluations], marker="o", label=label)
    for ax, name in ((ax_score, "score (max coverage / 0.95, clipped)"),
                     (ax_success, "success rate (coverage > 0.95)")):
        ax.set_xlabel("training step")
        ax.set_ylabel(name)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(args.title)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
