"""Plot evaluation score and success rate against training step from one or more runs' eval.json.

Runs given the same label are seeds of one method: they are drawn as their mean, with the band between the lowest
and the highest seed shaded.

    python benchmarks/plot_learning_curves.py runs/<run_a> runs/<run_b> --labels DiT1dLnet UNet --out docs/curve.png
    python benchmarks/plot_learning_curves.py runs/*dit*__{0,1,2}__* --labels DiT DiT DiT --out docs/seeds.png
"""
import json
import os
import sys
from dataclasses import dataclass, field
from typing import List

import matplotlib
import numpy as np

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
    groups = {}  # label -> [(steps, scores, success rates)], in the order the labels first appear
    for index, run in enumerate(args.runs):
        path = run if run.endswith(".json") else os.path.join(run, "eval.json")
        if not os.path.isfile(path):
            print(f"error: {path} does not exist", file=sys.stderr)
            raise SystemExit(2)
        with open(path) as f:
            evaluations = sorted(json.load(f)["evaluations"], key=lambda e: e["step"])
        label = args.labels[index] if args.labels else os.path.basename(os.path.dirname(os.path.abspath(path)))
        groups.setdefault(label, []).append(([e["step"] for e in evaluations], [e["score"] for e in evaluations],
                                             [e["success_rate"] for e in evaluations]))
    for label, seeds in groups.items():
        steps = seeds[0][0]
        if any(s[0] != steps for s in seeds):
            print(f"error: the runs labelled {label} were evaluated at different steps", file=sys.stderr)
            raise SystemExit(2)
        name = label if len(seeds) == 1 else f"{label} ({len(seeds)} seeds: mean, min-max)"
        for ax, column in ((ax_score, 1), (ax_success, 2)):
            values = np.array([s[column] for s in seeds])  # (seeds, evaluations)
            line, = ax.plot(steps, values.mean(0), marker="o", label=name)
            if len(seeds) > 1:
                ax.fill_between(steps, values.min(0), values.max(0), color=line.get_color(), alpha=0.2)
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
