"""Aggregate runs the paper's way: per run LAST = the final evaluation and MAX = the best of the last 10
evaluations (score and success rate separately), then mean ± standard deviation over the seeds of each method.

A run is a folder runs/<env_id>__<exp_name>__<seed>__<time>/ (or a copy under docs/runs/) holding eval.json; runs
with the same env_id and exp_name are seeds of one method. LAST and MAX are recomputed here from the evaluations,
not read from the summary the run wrote. Each group lists the SHA-256 of the data its seeds learned from (eval.json's
`dataset`, recorded since 2026-12-15: `content_sha256`, the hash of the loaded arrays, where every seed recorded it
(runs since 2026-12-17), else the file's `sha256`), and a warning says when the seeds of one method learned from
different data. The content hash follows the demos: two regenerations of one dataset hash the same, though their
files do not.

Franka Kitchen runs (their evaluations carry p1..p7) get a second table, the paper's Table 2: LAST and MAX of
p1..p4 (the score is (p1 + p2 + p3 + p4) / 4 and the success rate p4). A third table gives each run's speed where
its evaluations record it: training steps/s (the final step over the training seconds, evaluations excluded), the
median over evaluations of one chunk's inference time at batch 1, and the range of a whole evaluation's seconds.

    python benchmarks/results_table.py                                   # every run kept under docs/runs/
    python benchmarks/results_table.py runs/pusht__evidence_* --out /tmp/results.json
"""
import glob
import json
import os
import statistics
import sys
from dataclasses import dataclass, field
from typing import List, Optional

import tyro


@dataclass
class Args:
    runs: tyro.conf.Positional[List[str]] = field(default_factory=list)
    """run folders (default: docs/runs/*)"""
    out: Optional[str] = None
    """also write the table as JSON here"""
    window: int = 10
    """MAX is the best of this many final evaluations (the paper: 10)"""


def last_and_max(evaluations: list, window: int = 10) -> dict:
    evaluations = sorted(evaluations, key=lambda e: e["step"])
    last, recent = evaluations[-1], evaluations[-window:]
    metrics = ["score", "success_rate"] + [f"p{i}" for i in range(1, 5) if f"p{i}" in last]
    return {"last_step": last["step"], "evaluations": len(evaluations),
            **{f"last_{m}": last[m] for m in metrics}, **{f"max_{m}": max(e[m] for e in recent) for m in metrics}}


def mean_std(values: list) -> tuple:
    """Mean and sample standard deviation (n - 1; 0 for a single seed)."""
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def aggregate(runs: List[str], window: int = 10) -> dict:
    """{(env_id, exp_name): {"seeds": [...], "runs": [...], "protocols": [...], metric: (mean, std)}}"""
    groups = {}
    for run in runs:
        name = os.path.basename(os.path.normpath(run))
        parts = name.split("__")
        if len(parts) < 4:
            raise ValueError(f"{run} is not named <env_id>__<exp_name>__<seed>__<time>")
        env_id, exp_name, seed = parts[0], parts[1], int(parts[2])
        with open(os.path.join(run, "eval.json")) as f:
            report = json.load(f)
        evaluations = report["evaluations"]
        group = groups.setdefault((env_id, exp_name), {"seeds": [], "runs": [], "protocols": set(), "per_run": [],
                                                       "datasets": []})
        if report.get("dataset"):
            group["datasets"].append(report["dataset"])
        group["seeds"].append(seed)
        group["runs"].append(name)
        group["protocols"].update(e.get("eval_states", "gym" if env_id == "pusht" else "-") for e in evaluations)
        group["per_run"].append(last_and_max(evaluations, window))
    for group in groups.values():
        for metric in group["per_run"][0]:
            if metric.startswith(("last_", "max_")) and metric != "last_step":
                group[metric] = mean_std([r[metric] for r in group["per_run"]])
        group["protocols"] = sorted(group["protocols"])
        # one kind of hash per group: the content hash where every seed recorded it, else the file's
        kind = "content_sha256" if all("content_sha256" in d for d in group["datasets"]) else "sha256"
        group["datasets"] = sorted({d[kind] for d in group["datasets"]})
    return groups


def markdown(groups: dict) -> str:
    lines = ["| benchmark | method (exp_name) | seeds | protocol | evaluations | LAST score | LAST success | MAX score "
             "| MAX success |", "|---|---|---|---|---|---|---|---|---|"]
    for (env_id, exp_name), g in sorted(groups.items()):
        cells = [f"{g[m][0]:.3f} ± {g[m][1]:.3f}" for m in ("last_score", "last_success_rate", "max_score",
                                                             "max_success_rate")]
        evaluations = sorted({r["evaluations"] for r in g["per_run"]})
        lines.append(f"| {env_id} | {exp_name} | {', '.join(map(str, sorted(g['seeds'])))} | "
                     f"{', '.join(g['protocols'])} | {', '.join(map(str, evaluations))} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def p_markdown(groups: dict) -> str:
    """Table 2: p1..p4 of the Franka Kitchen groups, LAST / MAX (mean over seeds)."""
    kitchen = {k: g for k, g in groups.items() if "last_p1" in g}
    if not kitchen:
        return ""
    lines = ["| benchmark | method (exp_name) | seeds | p1 LAST / MAX | p2 LAST / MAX | p3 LAST / MAX | p4 LAST / MAX |",
             "|---|---|---|---|---|---|---|"]
    for (env_id, exp_name), g in sorted(kitchen.items()):
        cells = [f"{g[f'last_p{i}'][0]:.3f} / {g[f'max_p{i}'][0]:.3f}" for i in range(1, 5)]
        lines.append(f"| {env_id} | {exp_name} | {', '.join(map(str, sorted(g['seeds'])))} | " + " | ".join(cells)
                     + " |")
    return "\n".join(lines)


def speed_markdown(runs: List[str]) -> str:
    """Per run: training steps/s, median ms per chunk at batch 1, and the seconds of its evaluations."""
    lines = ["| run | final step | training steps/s | ms per chunk, batch 1 (median) | seconds per evaluation |",
             "|---|---|---|---|---|"]
    for run in runs:
        with open(os.path.join(run, "eval.json")) as f:
            evaluations = sorted(json.load(f)["evaluations"], key=lambda e: e["step"])
        last = evaluations[-1]
        if not last.get("train_seconds") or "inference_ms_batch1" not in last:
            continue
        eval_seconds = [e["eval_seconds"] for e in evaluations if "eval_seconds" in e]
        lines.append(f"| {os.path.basename(os.path.normpath(run))} | {last['step']} | "
                     f"{last['step'] / last['train_seconds']:.1f} | "
                     f"{statistics.median(e['inference_ms_batch1'] for e in evaluations):.0f} | "
                     f"{min(eval_seconds):.0f}-{max(eval_seconds):.0f} |")
    return "\n".join(lines) if len(lines) > 2 else ""


if __name__ == "__main__":
    args = tyro.cli(Args)
    runs = args.runs or sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "docs", "runs", "*")))
    runs = [r for r in runs if os.path.isfile(os.path.join(r, "eval.json"))]
    if not runs:
        print("error: no run folder with an eval.json given (or under docs/runs/)", file=sys.stderr)
        raise SystemExit(2)
    try:
        groups = aggregate(runs, args.window)
    except (ValueError, KeyError, json.JSONDecodeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2)
    for (env_id, exp_name), g in sorted(groups.items()):
        if len(g["datasets"]) > 1:
            print(f"warning: the seeds of {env_id} {exp_name} learned from {len(g['datasets'])} different datasets "
                  f"(SHA-256 {', '.join(s[:12] for s in g['datasets'])}); their mean mixes them (where a seed "
                  f"predates 2026-12-17 the files' hashes are compared, and those differ between regenerations of the "
                  f"same demos)", file=sys.stderr)
    print(markdown(groups))
    if p_markdown(groups):
        print("\n" + p_markdown(groups))
    if speed_markdown(runs):
        print("\n" + speed_markdown(runs))
    if args.out:
        with open(args.out, "w") as f:
            json.dump([{"env_id": k[0], "exp_name": k[1], **v} for k, v in sorted(groups.items())], f, indent=2)
