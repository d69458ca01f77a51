"""How far the episodes of a transport evaluation got, read from the final observation eval.json keeps of each one.

TwoArmTransport succeeds only when the hammer lies in the target bin and the trash cube in the trash bin, so a success
rate of 0 hides whether a policy did nothing or failed at the last step. This counts, per evaluation, the episodes
whose final state shows each sub-task done, in the order the task needs them:

    lid_off         the lid's handle is outside the start bin's footprint (robot0 took the lid off and away)
    trash_binned    robosuite's own trash-in-trash-bin flag
    hammer_out      the hammer's centre is outside the start bin's footprint (robot0 lifted it out)
    hammer_across   the hammer's centre is past the gap between the tables, on robot1's side (y > 0.1)
    hammer_binned   robosuite's own payload-in-target-bin flag

It reads the final state only: a hammer lifted and dropped back into the start bin counts as not out. The layout is
robosuite 1.5's TwoArmTransport object-state (41 values: payload pos 0:3, trash pos 7:10, lid handle pos 14:17, the
two flags at 27 and 28), which begins the observation of every robomimic run with the default obs keys. The start
bin's footprint is its nominal centre (0.2, -0.45), placed with a few millimetres of noise, +-0.15 m (the bin is 0.3 m
wide).

    python benchmarks/transport_progress.py docs/runs/transport-ph__*
"""
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List

import numpy as np
import tyro

START_BIN_XY = np.array([0.2, -0.45])
BIN_HALF_WIDTH = 0.15
OBJECT_STATE_DIM = 41
STAGES = ("lid_off", "trash_binned", "hammer_out", "hammer_across", "hammer_binned")


@dataclass
class Args:
    runs: tyro.conf.Positional[List[str]] = field(default_factory=list)
    """run folders holding eval.json (or the eval.json files themselves)"""


def outside_start_bin(xy: np.ndarray) -> bool:
    return bool(np.abs(np.asarray(xy) - START_BIN_XY).max() > BIN_HALF_WIDTH)


def stages(obs) -> Dict[str, bool]:
    """Which sub-tasks one transport observation (object-state first) shows done."""
    o = np.asarray(obs, dtype=np.float64)
    if o.shape[-1] < OBJECT_STATE_DIM:
        raise ValueError(f"an observation of {o.shape[-1]} values cannot begin with transport's {OBJECT_STATE_DIM}-value "
                         "object state; was the run trained with the default obs keys on transport?")
    payload, lid = o[0:3], o[14:17]
    return {"lid_off": outside_start_bin(lid[:2]), "trash_binned": bool(o[28] > 0.5),
            "hammer_out": outside_start_bin(payload[:2]), "hammer_across": bool(payload[1] > 0.1),
            "hammer_binned": bool(o[27] > 0.5)}


def progress(eval_json: Path) -> List[dict]:
    """One row per evaluation: its step, episode count, successes and how many final states show each stage."""
    rows = []
    for e in json.loads(eval_json.read_text())["evaluations"]:
        done = [stages(o) for o in e["final_obs"]]
        rows.append({"step": e["step"], "episodes": len(done), "successes": int(sum(e["successes"])),
                     **{s: sum(d[s] for d in done) for s in STAGES}})
    return rows


def main(args: Args):
    if not args.runs:
        sys.exit("error: name at least one transport run folder, e.g. docs/runs/transport-ph__*")
    print("| run | step | episodes | " + " | ".join(STAGES) + " | successes |")
    print("|---|---|---|" + "---|" * len(STAGES) + "---|")
    for run in args.runs:
        path = Path(run)
        path = path if path.suffix == ".json" else path / "eval.json"
        if not path.exists():
            sys.exit(f"error: {path} not found")
        for r in progress(path):
            print(f"| {path.parent.name} | {r['step']} | {r['episodes']} | "
                  + " | ".join(str(r[s]) for s in STAGES) + f" | {r['successes']} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
