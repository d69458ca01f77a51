"""Aggregate runs the paper's way: per run LAST = the final evaluation and MAX = the best of the last 10
evaluations (score and success rate separately), then mean ± standard deviation over the seeds of each method.

A run is a folder runs/<env_id>__<exp_name>__<seed>__<time>/ (or a copy under docs/runs/) holding eval.json; runs
with the same env_id and exp_name are seeds of one method. LAST and MAX are recomputed here from the evaluations,
not read from the summary the run wrote. Each group lists the data its seeds learned from (eval.json's `dataset`), by
the strongest record that every seed of the group holds: `content_sha256`, the hash of the loaded arrays (it follows
the demos: two regenerations of one dataset hash the same, though their files do not), else the file's `sha256`
(older runs recorded these two hashes), else the path and the size in bytes (what runs record now;
benchmarks/dataset_hash.py computes both hashes), else the path alone. A warning says when the seeds of one method
learned from different data.

Franka Kitchen runs (their evaluations carry p1..p7) get a second table, the paper's Table 2: LAST and MAX of
p1..p4 (the score is (p1 + p2 + p3 + p4) / 4 and the success rate p4). A third table gives each run's speed where
its evaluations record it: training steps/s (the final step over the training seconds, evaluations excluded), the
median over evaluations of one chunk's inference time at batch 1, and the range of a whole evaluation's seconds.

A folder that holds no eval.json (a grid's runs/) stands for the run folders in it: eval-only runs (`__eval`) are left
out, and of several folders of one seed (a run started again) the one evaluated furthest counts. The runs that
benchmarks/paper_grid.py names (exp_name: a script's stem or its CPU recipe's, plus _<ablation>) are also set out as
the paper's Tables 1-3, beside the paper's numbers.

    python benchmarks/results_table.py                                   # every run kept under docs/runs/
    python benchmarks/results_table.py runs                              # a grid's runs: Tables 1-3 vs the paper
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


def tasks_over_7(evaluation: dict) -> float:
    """Diffusion Policy's Kitchen metric, the mean of distinct completed tasks / 7: as recorded, or from the
    episodes' task lists (eval.json files written before it was recorded)."""
    if "tasks_over_7" in evaluation:
        return evaluation["tasks_over_7"]
    return statistics.fmean(len(set(tasks)) / 7 for tasks in evaluation["tasks"])


def last_and_max(evaluations: list, window: int = 10) -> dict:
    evaluations = sorted(evaluations, key=lambda e: e["step"])
    if "tasks" in evaluations[-1]:  # Kitchen
        evaluations = [{**e, "tasks_over_7": tasks_over_7(e)} for e in evaluations]
    last, recent = evaluations[-1], evaluations[-window:]
    metrics = ["score", "success_rate"] + [f"p{i}" for i in range(1, 5) if f"p{i}" in last]
    metrics += ["tasks_over_7"] if "tasks_over_7" in last else []
    return {"last_step": last["step"], "evaluations": len(evaluations),
            **{f"last_{m}": last[m] for m in metrics}, **{f"max_{m}": max(e[m] for e in recent) for m in metrics}}


def mean_std(values: list) -> tuple:
    """Mean and sample standard deviation (n - 1; 0 for a single seed)."""
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


DATASET_KINDS = ("content_sha256", "sha256", "bytes", "path")  # the strongest record first


def dataset_labels(datasets: list) -> tuple:
    """(kind, sorted distinct labels) of a group's dataset records, compared by the strongest kind every one holds:
    one kind per group, never one seed's hash against another's size."""
    kind = next((k for k in DATASET_KINDS if all(k in d for d in datasets)), "path")
    if kind == "bytes":
        return kind, sorted({f"{d['path']} ({d['bytes']} bytes)" for d in datasets})
    return kind, sorted({d[kind] for d in datasets})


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
        group["dataset_kind"], group["datasets"] = dataset_labels(group["datasets"])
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
    """Table 2: p1..p4 and Diffusion Policy's tasks / 7 of the Franka Kitchen groups, LAST / MAX, mean ± std over
    seeds."""
    kitchen = {k: g for k, g in groups.items() if "last_p1" in g}
    if not kitchen:
        return ""
    lines = ["| benchmark | method (exp_name) | seeds | p1 LAST / MAX | p2 LAST / MAX | p3 LAST / MAX | p4 LAST / MAX "
             "| tasks / 7 LAST / MAX |", "|---|---|---|---|---|---|---|---|"]
    for (env_id, exp_name), g in sorted(kitchen.items()):
        cells = [" / ".join(f"{g[m][0]:.3f} ± {g[m][1]:.3f}" if m in g else "-" for m in (f"last_{key}", f"max_{key}"))
                 for key in ("p1", "p2", "p3", "p4", "tasks_over_7")]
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


def expand_runs(paths: List[str]) -> List[str]:
    """The run folders the arguments name: a folder with an eval.json is one; any other folder gives the run folders
    in it, without eval-only runs, and per (env_id, exp_name, seed) the one whose last evaluation is furthest."""
    runs = []
    for path in paths:
        if os.path.isfile(os.path.join(path, "eval.json")):
            runs.append(path)
            continue
        furthest = {}
        for report in sorted(glob.glob(os.path.join(path, "*", "eval.json"))):
            run = os.path.dirname(report)
            parts = os.path.basename(run).split("__")
            if len(parts) != 4:  # eval-only runs end in __eval; other folders are not runs
                continue
            try:
                with open(report) as f:
                    step = max(e["step"] for e in json.load(f)["evaluations"])
            except (ValueError, KeyError, TypeError):
                print(f"warning: {report} holds no evaluations; left out", file=sys.stderr)
                continue
            if tuple(parts[:3]) not in furthest or step >= furthest[tuple(parts[:3])][0]:
                furthest[tuple(parts[:3])] = (step, run)
        runs += sorted(run for _, run in furthest.values())
    return runs


def paper_markdown(groups: dict) -> str:
    """Tables 1-3 of the paper, ours (mean ± std over seeds) beside the paper's (a mean over 3 seeds), for the groups
    benchmarks/paper_grid.py names. Table 1: LAST and MAX score (Kitchen: (p1 + p2 + p3 + p4) / 4, Appendix A.2);
    Table 2: MAX of p1..p4; Table 3: MAX score of each ablation, the Full model being Table 1's DiT1dLnet."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from paper_grid import (METHODS, PAPER_TABLE1, PAPER_TABLE2, PAPER_TABLE3, ROWS, TABLE3_ROWS, VARIANT_LABELS,
                            classify)

    placed = sorted(((classify(*key), key, g) for key, g in groups.items() if classify(*key)),
                    key=lambda x: (list(ROWS).index(x[0][0]), list(METHODS).index(x[0][1]), x[1][1]))
    if not placed:
        return ""
    cell = lambda g, m: f"{g[m][0]:.3f} ± {g[m][1]:.3f}"  # noqa: E731
    seeds = lambda g: ", ".join(map(str, sorted(g["seeds"])))  # noqa: E731
    out = ["Table 1: LAST and MAX score, mean ± std over seeds; the paper's LAST / MAX beside them", "",
           "| task | method | exp_name | seeds | LAST | MAX | paper LAST / MAX |", "|---|---|---|---|---|---|---|"]
    means = {}  # (method, recipe) -> {row: [(LAST, MAX)]}
    for (row, method, variant, recipe), (env_id, exp_name), g in placed:
        if variant == "full":
            paper = PAPER_TABLE1[row][method]
            out.append(f"| {row} | {METHODS[method]} | {exp_name} | {seeds(g)} | {cell(g, 'last_score')} | "
                       f"{cell(g, 'max_score')} | {paper[0]:.3f} / {paper[1]:.3f} |")
            means.setdefault((method, recipe), {}).setdefault(row, []).append((g["last_score"][0],
                                                                               g["max_score"][0]))
    for (method, recipe), rows in sorted(means.items(), key=lambda x: (list(METHODS).index(x[0][0]), x[0][1])):
        ours = [statistics.fmean(v[i] for v in values) for values in rows.values() for i in (0, 1)]
        paper = [statistics.fmean(PAPER_TABLE1[row][method][i] for row in rows) for i in (0, 1)]
        out.append(f"| average of {len(rows)} of {len(ROWS)} tasks | {METHODS[method]} | {recipe} recipe | | "
                   f"{statistics.fmean(ours[0::2]):.3f} | {statistics.fmean(ours[1::2]):.3f} | "
                   f"{paper[0]:.3f} / {paper[1]:.3f} |")
    kitchen = [(c, k, g) for c, k, g in placed if c[0] == "relay-kitchen" and c[2] == "full" and "max_p1" in g]
    if kitchen:
        out += ["", "Table 2 (Kitchen): MAX of p1..p4, mean ± std over seeds; the paper's in brackets", "",
                "| method | env_id | exp_name | seeds | p1 | p2 | p3 | p4 |", "|---|---|---|---|---|---|---|---|"]
        for (_, method, _, _), (env_id, exp_name), g in kitchen:
            out.append(f"| {METHODS[method]} | {env_id} | {exp_name} | {seeds(g)} | " + " | ".join(
                f"{cell(g, f'max_p{i}')} ({PAPER_TABLE2[method][i - 1]:.3f})" for i in range(1, 5)) + " |")
    if any(c[2] != "full" for c, _, _ in placed):  # Table 3, where there is an ablation to set beside the full model
        ablations = sorted([(c, k, g) for c, k, g in placed if c[1] == "dit1dlnet" and c[0] in TABLE3_ROWS],
                           key=lambda x: (list(VARIANT_LABELS).index(x[0][2]), TABLE3_ROWS.index(x[0][0]), x[1][1]))
        out += ["", "Table 3: MAX score of each DiT1dLnet variant, mean ± std over seeds; the paper's beside it", "",
                "| variant | task | exp_name | seeds | MAX | paper MAX |", "|---|---|---|---|---|---|"]
        for (row, _, variant, _), (env_id, exp_name), g in ablations:
            out.append(f"| {VARIANT_LABELS[variant]} | {row} | {exp_name} | {seeds(g)} | {cell(g, 'max_score')} | "
                       f"{PAPER_TABLE3[variant][row]:.3f} |")
    return "\n".join(out)


if __name__ == "__main__":
    args = tyro.cli(Args)
    runs = args.runs or sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "docs", "runs", "*")))
    runs = expand_runs(runs)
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
            named = {"content_sha256": "SHA-256", "sha256": "SHA-256", "bytes": "path and size", "path": "path"}
            labels = [s[:12] if g["dataset_kind"].endswith("sha256") else s for s in g["datasets"]]
            note = {"sha256": " (the files' hashes: regenerations of the same demos differ there)",
                    "bytes": " (by path and size: benchmarks/dataset_hash.py tells whether the bytes differ)",
                    "path": " (by path alone: the seeds' records share no hash and no size)"}.get(g["dataset_kind"], "")
            print(f"warning: the seeds of {env_id} {exp_name} learned from {len(g['datasets'])} different datasets "
                  f"({named[g['dataset_kind']]} {', '.join(labels)}); their mean mixes them{note}", file=sys.stderr)
    print(markdown(groups))
    if p_markdown(groups):
        print("\n" + p_markdown(groups))
    if speed_markdown(runs):
        print("\n" + speed_markdown(runs))
    if paper_markdown(groups):
        print("\n" + paper_markdown(groups))
    if args.out:
        with open(args.out, "w") as f:
            json.dump([{"env_id": k[0], "exp_name": k[1], **v} for k, v in sorted(groups.items())], f, indent=2)
