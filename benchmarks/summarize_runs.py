"""Summarize finished runs as a Markdown table: steps, training time and speed, evaluation cost, LAST and MAX.

Training time excludes evaluations. It comes from eval.json's `train_seconds` when the run recorded it, and otherwise
from the TensorBoard event times (the loss logged just before each evaluation, minus the time spent evaluating).

    python benchmarks/summarize_runs.py runs/<run_a> runs/<run_b> --labels DiT1dLnet UNet --budget-minutes 60
"""
import json
import os
import statistics
import sys
from dataclasses import dataclass, field
from typing import List

import tyro


@dataclass
class Args:
    runs: tyro.conf.Positional[List[str]]
    """run folders to summarize"""
    labels: List[str] = field(default_factory=list)
    """one label per run (default: the folder names)"""
    budget_minutes: float = 60.0
    """also report the best evaluation reached within this much training time"""


def training_seconds_from_events(run_dir: str, eval_steps: List[int]) -> List[float]:
    """Cumulative training seconds at each evaluation step, from TensorBoard wall times."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    losses = {e.step: e.wall_time for e in acc.Scalars("losses/loss")}
    evals = {e.step: e.wall_time for e in acc.Scalars("eval/score")}
    start = min(e.wall_time for e in acc.Scalars("charts/num_parameters"))
    seconds, spent_evaluating = [], 0.0
    for step in eval_steps:
        before = losses[step]  # logged right before the evaluation (log_every divides eval_every)
        seconds.append(before - start - spent_evaluating)
        spent_evaluating += evals[step] - before
    return seconds


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.labels and len(args.labels) != len(args.runs):
        print(f"error: {len(args.labels)} --labels for {len(args.runs)} runs", file=sys.stderr)
        raise SystemExit(2)
    print("| method | steps | training time (min) | steps/s | 50-episode eval (s) | inference ms/chunk (batch 1) | "
          f"LAST score / success | MAX score / success | best within {args.budget_minutes:.0f} min (step) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for index, run in enumerate(args.runs):
        with open(os.path.join(run, "eval.json")) as f:
            evaluations = json.load(f)["evaluations"]
        steps = [e["step"] for e in evaluations]
        if all("train_seconds" in e for e in evaluations):
            train = [e["train_seconds"] for e in evaluations]
            eval_seconds = [e["eval_seconds"] for e in evaluations]
        else:
            train = training_seconds_from_events(run, steps)
            eval_seconds = None
        if eval_seconds is None:
            from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

            acc = EventAccumulator(run, size_guidance={"scalars": 0})
            acc.Reload()
            losses = {e.step: e.wall_time for e in acc.Scalars("losses/loss")}
            eval_seconds = [e.wall_time - losses[e.step] for e in acc.Scalars("eval/score")]
        last, window = evaluations[-1], evaluations[-10:]
        best_score = max(e["score"] for e in window)
        best_success = max(e["success_rate"] for e in window)
        within = [e for e, t in zip(evaluations, train) if t <= 60 * args.budget_minutes]
        budget = max(within, key=lambda e: e["score"]) if within else None
        label = args.labels[index] if args.labels else os.path.basename(run.rstrip("/"))
        print(f"| {label} | {steps[-1]} | {train[-1] / 60:.1f} | {steps[-1] / train[-1]:.1f} | "
              f"{statistics.median(eval_seconds):.1f} | "
              f"{statistics.median(e['inference_ms_batch1'] for e in evaluations):.1f} | "
              f"{last['score']:.3f} / {last['success_rate']:.2f} | {best_score:.3f} / {best_success:.2f} | "
              + (f"{budget['score']:.3f} / {budget['success_rate']:.2f} ({budget['step']})" if budget else "-") + " |")
