"""How close the kept demos of a transport file came to the transport expert's failure points, read from the file.

The mh expert's failures (docs/robomimic_data.md) come from robot1's wrist pinned at its joint limit, from hammer
grasps that were retried, and from a hammer let go too high above the target bin's floor. A change to the expert that
only steps in past some threshold leaves a file's kept demos as they are if none of them crosses it; this reads, for
each demo, the quantities such a threshold would test:

    closes          how many times each arm's gripper was commanded shut (the plan closes each twice: lid and hammer
                    for robot0, trash cube and hammer for robot1; more means a grasp was retried or, for mh, the
                    operator let go and grasped again)
    wrist_close     robot1's wrist (Panda joint 6) when it closes on the hammer, in rad (its upper limit is 3.7525)
    limit_steps     steps at which each arm's wrist was within 0.01 rad of that limit
    release_height  the hammer's lowest point above the target bin's floor when robot1 opens its hand over the bin (m)

It resets the env to each demo's model_file and recorded states, as `--validate` does, and replays nothing.

    python scripts/transport_demo_margins.py data/robomimic/transport/ph/low_dim_v15.hdf5
"""
import importlib.util
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import h5py
import numpy as np
import tyro

REPO = Path(__file__).resolve().parents[1]
WRIST, AT_LIMIT = 5, 0.01  # Panda joint 6 (0-based 5 of 7); within this many rad of its upper limit is "at" it


def load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


gen = load("generate_robomimic_demos", REPO / "scripts" / "generate_robomimic_demos.py")


@dataclass
class Args:
    path: tyro.conf.Positional[str]
    """a transport file written by scripts/generate_robomimic_demos.py"""
    demos: Optional[int] = None
    """only the first N demos"""


def closes(grip: np.ndarray) -> np.ndarray:
    """Steps at which a gripper command (-1 open, +1 closed) switches to closed."""
    shut = grip > 0
    return np.flatnonzero(shut & ~np.concatenate([[False], shut[:-1]]))


def hammer_height(env) -> float:
    """The hammer's lowest point above the target bin's floor (m), in the env's current state."""
    sim, tr = env.sim, env.transport
    base = tr.target_bin_base_geom_ids[0]
    floor = sim.data.geom_xpos[base][2] + sim.model.geom_size[base][2]
    return round(gen.lowest_point(sim, tr.payload_body_id) - floor, 4)


def demo_margins(env, states: np.ndarray, actions_abs: np.ndarray, model_file: str) -> dict:
    env.reset()
    env.reset_from_xml_string(model_file)
    env.sim.reset()
    sim = env.sim
    m = sim.model
    wrists = [m.joint_name2id(r.robot_joints[WRIST]) for r in env.robots]
    adr = [int(m.jnt_qposadr[j]) for j in wrists]
    upper = [float(m.jnt_range[j][1]) for j in wrists]
    qpos = states[:, 1:1 + m.nq]  # a flattened MuJoCo state is [time, qpos, qvel]
    shut = [closes(actions_abs[:, 7 * arm + 6]) for arm in range(2)]
    opened = np.flatnonzero((actions_abs[1:, 13] < 0) & (actions_abs[:-1, 13] > 0)) + 1  # robot1 opening
    sim.set_state_from_flattened(states[opened[-1]])
    sim.forward()
    return {"steps": len(actions_abs), "closes": [len(s) for s in shut],
            "wrist_close": round(float(qpos[shut[1][-1], adr[1]]), 4),
            "limit_steps": [int((qpos[:, a] > u - AT_LIMIT).sum()) for a, u in zip(adr, upper)],
            "release_height": hammer_height(env)}


def summary(rows: list) -> dict:
    h = np.array([r["release_height"] for r in rows])
    w = np.array([r["wrist_close"] for r in rows])
    return {"demos": len(rows),
            "retried_closes": [sum(r["closes"][arm] > 2 for r in rows) for arm in range(2)],
            "wrist_close_min_median_max": [round(float(v), 3) for v in (w.min(), np.median(w), w.max())],
            "wrist_at_limit_at_close": int((w > 3.7525 - AT_LIMIT).sum()),
            "any_limit_steps": [sum(r["limit_steps"][arm] > 0 for r in rows) for arm in range(2)],
            "release_height_min_median_max": [round(float(v), 3) for v in (h.min(), np.median(h), h.max())]}


def main(args: Args):
    with h5py.File(args.path, "r") as f:
        env_args, names = gen.check_structure(f)
        env = gen.make_env(env_args["env_name"], env_args["env_kwargs"])
        classes = {c: {n.decode() for n in f["mask"][c][()]} for c in ("better", "okay", "worse") if f"mask/{c}" in f}
        rows = {}
        for name in names[:args.demos]:
            g = f["data"][name]
            row = demo_margins(env, g["states"][()], g["actions_abs"][()], g.attrs["model_file"])
            row["class"] = next((c for c, members in classes.items() if name in members), "ph")
            rows[name] = row
            print(json.dumps({"demo": name, **row}), flush=True)
    for cls in dict.fromkeys(r["class"] for r in rows.values()):
        print(json.dumps({"class": cls, **summary([r for r in rows.values() if r["class"] == cls])}))


if __name__ == "__main__":
    main(tyro.cli(Args))
