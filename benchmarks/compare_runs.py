"""Compare two methods' runs at their final (LAST) evaluation and say whether the difference is separated.

Each side is a set of run folders (one per seed) with eval.json. Two views of the same evaluations:
- over seeds: the per-seed LAST scores, mean ± std, Welch's t-test, and the exact permutation test of the seed means
  (with 3 seeds a side its smallest two-sided p is 0.1, so 3 seeds alone can never reach p < 0.05);
- over episodes: all seeds' final episodes pooled, Fisher's exact test on the success counts and the Mann-Whitney U
  test on the per-episode scores (this treats the seeds' episodes as one sample, so it ignores seed-to-seed spread).

The verdict: "A ahead" or "B ahead" where every seed of one side beats every seed of the other on the score and the
pooled episode tests give p < 0.01 for both the score and the success rate; "not separated" otherwise.

    python benchmarks/compare_runs.py --a docs/runs/kitchen-complete__dit1dlnet_kitchen_cpu__* \\
        --b docs/runs/kitchen-complete__diffusion_policy_unet_kitchen_cpu__* --labels DiT1dLnet UNet
"""
import itertools
import json
import os
import statistics
from dataclasses import dataclass, field
from typing import List

import tyro
from scipy import stats


@dataclass
class Args:
    a: List[str] = field(default_factory=list)
    """run folders of the first method (one per seed)"""
    b: List[str] = field(default_factory=list)
    """run folders of the second method"""
    labels: List[str] = field(default_factory=lambda: ["A", "B"])
    """names of the two methods in the output"""
    alpha: float = 0.01
    """the pooled episode tests' threshold for a separated difference"""


def final_evaluation(run: str) -> dict:
    with open(os.path.join(run, "eval.json")) as f:
        return max(json.load(f)["evaluations"], key=lambda e: e["step"])


def permutation_p(a: list, b: list) -> float:
    """Two-sided exact permutation test of the difference of means: the share of the splits of the pooled values
    into groups of len(a) and len(b) whose difference is at least as large as the observed one."""
    pooled, observed = a + b, abs(statistics.fmean(a) - statistics.fmean(b))
    splits = list(itertools.combinations(range(len(pooled)), len(a)))
    extreme = 0
    for chosen in splits:
        left = [pooled[i] for i in chosen]
        right = [pooled[i] for i in range(len(pooled)) if i not in chosen]
        extreme += abs(statistics.fmean(left) - statistics.fmean(right)) >= observed - 1e-12
    return extreme / len(splits)


def compare(a_runs: list, b_runs: list, alpha: float = 0.01) -> dict:
    finals = {side: [final_evaluation(r) for r in runs] for side, runs in (("a", a_runs), ("b", b_runs))}
    seed_scores = {side: [e["score"] for e in evals] for side, evals in finals.items()}
    episodes = {side: [s for e in evals for s in e["scores"]] for side, evals in finals.items()}
    successes = {side: sum(sum(e["successes"]) for e in evals) for side, evals in finals.items()}
    n = {side: len(episodes[side]) for side in finals}
    result = {"seeds": {side: len(v) for side, v in seed_scores.items()},
              "seed_scores": seed_scores,
              "mean_std": {side: (statistics.fmean(v), statistics.stdev(v) if len(v) > 1 else 0.0)
                           for side, v in seed_scores.items()},
              "episodes": n, "successes": successes,
              "fisher_p": float(stats.fisher_exact([[successes["a"], n["a"] - successes["a"]],
                                                    [successes["b"], n["b"] - successes["b"]]])[1]),
              "mannwhitney_p": float(stats.mannwhitneyu(episodes["a"], episodes["b"], alternative="two-sided")[1]),
              "permutation_p": permutation_p(seed_scores["a"], seed_scores["b"])}
    if len(seed_scores["a"]) > 1 and len(seed_scores["b"]) > 1:
        result["welch_p"] = float(stats.ttest_ind(seed_scores["a"], seed_scores["b"], equal_var=False)[1])
    pooled = result["fisher_p"] < alpha and result["mannwhitney_p"] < alpha
    if pooled and min(seed_scores["a"]) > max(seed_scores["b"]):
        result["verdict"] = "a ahead"
    elif pooled and min(seed_scores["b"]) > max(seed_scores["a"]):
        result["verdict"] = "b ahead"
    else:
        result["verdict"] = "not separated"
    return result


if __name__ == "__main__":
    args = tyro.cli(Args)
    if not args.a or not args.b or len(args.labels) != 2:
        raise SystemExit("error: pass --a RUN... and --b RUN... (one folder per seed) and two --labels")
    r = compare(args.a, args.b, args.alpha)
    la, lb = args.labels
    verdict = {"a ahead": f"{la} ahead", "b ahead": f"{lb} ahead", "not separated": "not separated"}[r["verdict"]]
    print(f"| {la} vs {lb} | seeds | LAST score per seed | mean ± std | successes / episodes |\n|---|---|---|---|---|")
    for side, label in (("a", la), ("b", lb)):
        mean, std = r["mean_std"][side]
        print(f"| {label} | {r['seeds'][side]} | {', '.join(f'{s:.3f}' for s in r['seed_scores'][side])} | "
              f"{mean:.3f} ± {std:.3f} | {r['successes'][side]} / {r['episodes'][side]} |")
    welch = f"Welch's t over seeds p = {r['welch_p']:.3g}, " if "welch_p" in r else ""
    print(f"\n{verdict}: {welch}exact permutation over seeds p = {r['permutation_p']:.3g}; pooled episodes: "
          f"Fisher's exact on successes p = {r['fisher_p']:.3g}, Mann-Whitney U on scores p = {r['mannwhitney_p']:.3g}")
