"""Bar chart of the Table 3 ablations: MAX score and MAX success rate (the best of the last 10 evaluations) per
variant, the bar at the mean over seeds, each seed a dot, the whisker one standard deviation.

Runs are grouped by their exp_name (the evidence runs: evidence_dit1dlnet, evidence_only_dit, ...), aggregated by
benchmarks/results_table.py, and drawn in the order given by --order (variants without runs are left out).

    python benchmarks/plot_ablations.py docs/runs/pusht__evidence_* --out docs/pusht_ablations.png
"""
import os
import sys
from dataclasses import dataclass, field
from typing import List

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import tyro  # noqa: E402
from results_table import aggregate  # noqa: E402  (this folder is on sys.path when the script runs)

LABELS = {"evidence_dit1dlnet": "full", "evidence_only_dit": "only DiT", "evidence_only_cnn": "only CNN1d",
          "evidence_film_shift": "FiLM shift", "evidence_single_residual": "single residual",
          "evidence_no_residual": "no residual", "evidence_unet": "UNet", "evidence_dbc": "DiffusionBC"}


@dataclass
class Args:
    runs: tyro.conf.Positional[List[str]]
    """run folders (each holding eval.json), named <env_id>__<exp_name>__<seed>__<time>"""
    order: List[str] = field(default_factory=lambda: list(LABELS))
    """exp_names in the order to draw them"""
    out: str = "docs/pusht_ablations.png"
    """where to write the PNG"""
    title: str = "Push-T ablations (Table 3): MAX over the 10 evaluations, 50 episodes each"


if __name__ == "__main__":
    args = tyro.cli(Args)
    runs = [r for r in args.runs if os.path.isfile(os.path.join(r, "eval.json"))]
    if not runs:
        print("error: none of the given folders holds an eval.json", file=sys.stderr)
        raise SystemExit(2)
    groups = {exp: g for (_, exp), g in aggregate(runs).items()}
    names = [n for n in args.order if n in groups] + sorted(set(groups) - set(args.order))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(names))
    for ax, metric, ylabel in ((axes[0], "max_score", "MAX score"), (axes[1], "max_success_rate", "MAX success rate")):
        means = [groups[n][metric][0] for n in names]
        stds = [groups[n][metric][1] for n in names]
        ax.bar(x, means, yerr=stds, capsize=4, color="tab:blue", alpha=0.6)
        for i, n in enumerate(names):
            seeds = [r[metric] for r in groups[n]["per_run"]]
            ax.plot([i] * len(seeds), seeds, "k.", markersize=6)
            ax.annotate(f"{means[i]:.3f}\n(n={len(seeds)})", (i, 0.02), ha="center", fontsize=7, color="white")
        ax.set_xticks(x, [LABELS.get(n, n) for n in names], rotation=30, ha="right")
        ax.set_ylabel(ylabel)
        ax.set_ylim(0, 1.02)
        ax.grid(axis="y", alpha=0.3)
    for n in names:  # the drawn values, so a reader (and the test) can check them against the figure
        g = groups[n]
        print(f"{LABELS.get(n, n)}: MAX score {g['max_score'][0]:.3f} ± {g['max_score'][1]:.3f}, MAX success "
              f"{g['max_success_rate'][0]:.3f} ± {g['max_success_rate'][1]:.3f} ({len(g['per_run'])} seeds)")
    fig.suptitle(args.title)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
