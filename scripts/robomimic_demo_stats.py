"""How demonstrations differ between robomimic datasets (e.g. ph against mh, or our generated files against the
official ones): per file and per operator class (the mask/better, okay, worse filters of mh files), the number of
demos, their lengths, how jerky the commanded motion is, and how often the operator holds still.

The motion is the commanded end-effector position of every arm, `actions_abs[:, :3]` (and [:, 7:10] for the second
arm), at robomimic's 20 Hz (dt = 0.05 s). Files without `actions_abs` (the official ones) use the delta
`actions[:, :3]` times 0.05 m, the displacement the delta controller is asked for, which is the same quantity up to
the controller's tracking.
  * jerk: the mean norm of the third difference of the position over dt^3 (m/s^3);
  * idle: the fraction of steps whose commanded position moves less than 1 mm (pauses, waiting).

    python scripts/robomimic_demo_stats.py data/robomimic/square/{ph,mh}/low_dim_v15.hdf5
"""
import json
import sys
from dataclasses import dataclass
from typing import List, Optional

import h5py
import numpy as np
import tyro

DT = 0.05  # robomimic's control period (20 Hz)


@dataclass
class Args:
    files: tyro.conf.Positional[List[str]]
    """robomimic HDF5 files"""
    out: Optional[str] = None
    """also write the statistics as JSON here"""


def positions(demo: h5py.Group) -> np.ndarray:
    """(T, arms, 3) commanded positions of every arm (absolute where the file has them, else integrated deltas)."""
    if "actions_abs" in demo:
        a = np.asarray(demo["actions_abs"], dtype=np.float64)
        return a.reshape(len(a), -1, 7)[:, :, :3]
    a = np.asarray(demo["actions"], dtype=np.float64)
    return np.cumsum(a.reshape(len(a), -1, 7)[:, :, :3] * 0.05, axis=0)


def demo_stats(demo: h5py.Group) -> dict:
    p = positions(demo)
    step = np.linalg.norm(np.diff(p, axis=0), axis=-1)  # (T-1, arms)
    jerk = np.linalg.norm(np.diff(p, n=3, axis=0), axis=-1) / DT ** 3 if len(p) > 3 else np.zeros((0, p.shape[1]))
    return {"length": len(p), "jerk": float(jerk.mean()) if jerk.size else 0.0,
            "idle": float((step < 1e-3).mean()) if step.size else 0.0}


def summarize(rows: List[dict]) -> dict:
    lengths = np.array([r["length"] for r in rows])
    return {"demos": len(rows), "length_mean": float(lengths.mean()), "length_std": float(lengths.std()),
            "length_min": int(lengths.min()), "length_max": int(lengths.max()),
            "jerk_mean": float(np.mean([r["jerk"] for r in rows])),
            "idle_mean": float(np.mean([r["idle"] for r in rows]))}


def file_stats(path: str) -> dict:
    with h5py.File(path, "r") as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
        rows = {n: demo_stats(f["data"][n]) for n in names}
        groups = {"all": summarize(list(rows.values()))}
        for cls in ("better", "okay", "worse"):
            if f"mask/{cls}" in f:
                members = [m.decode() for m in f[f"mask/{cls}"][()]]
                if members:
                    groups[cls] = summarize([rows[m] for m in members])
    return groups


if __name__ == "__main__":
    args = tyro.cli(Args)
    table = {}
    lines = ["| file | demos | length mean ± std (min-max) | jerk m/s^3 | idle steps |", "|---|---|---|---|---|"]
    for path in args.files:
        try:
            table[path] = file_stats(path)
        except (OSError, KeyError) as exc:
            print(f"error: {path}: {exc}", file=sys.stderr)
            raise SystemExit(2)
        for group, s in table[path].items():
            label = path if group == "all" else f"{path} [{group}]"
            lines.append(f"| {label} | {s['demos']} | {s['length_mean']:.0f} ± {s['length_std']:.0f} "
                         f"({s['length_min']}-{s['length_max']}) | {s['jerk_mean']:.2f} | {s['idle_mean']:.2f} |")
    print("\n".join(lines))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(table, f, indent=2)
