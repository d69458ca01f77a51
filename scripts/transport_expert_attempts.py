"""Where the scripted transport expert's attempts fail: run N attempts of one operator class and print, per attempt,
whether it was kept, its steps, the step at which each sub-task first showed done (benchmarks/transport_progress.py's
reading of the observation), where the hammer ended, how many steps each arm's wrist (Panda joint 6, the joint that
flexes the hand down) spent at its upper limit, with the last such step, and how high above the target bin's floor
the hammer was when robot1 last opened its hand. Nothing is written. The attempts run the generator's own `rollout`
(scripts/generate_robomimic_demos.py), seeded as it seeds them, but all of one operator class, so they are not the
attempts of a generator run with the same seed, which takes the classes in turn. `--mh-pace` and `--mh-noise` try
other values of transport's Task.mh_pace and Task.mh_noise on the same states.

    python scripts/transport_expert_attempts.py --operator worse --attempts 40 --seed 7
    python scripts/transport_expert_attempts.py --operator worse --attempts 36 --seed 7 --mh-pace 0.2
"""
import importlib.util
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import tyro

REPO = Path(__file__).resolve().parents[1]


def load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


progress = load("transport_progress", REPO / "benchmarks" / "transport_progress.py")
margins = load("transport_demo_margins", REPO / "scripts" / "transport_demo_margins.py")
gen = margins.gen  # the generator module, loaded once (margins loads it)


@dataclass
class Args:
    operator: Literal["proficient", "better", "okay", "worse"] = "worse"
    attempts: int = 40
    seed: int = 0
    """the env's and the operators' seed, as the generator's --seed"""
    mh_pace: Optional[float] = None
    """override transport's Task.mh_pace (how much of an mh operator's slowness and hesitation applies)"""
    mh_noise: Optional[float] = None
    """override transport's Task.mh_noise (how much of its hand noise applies)"""


# A wrist at its limit this long is stuck there, not passing through it while reaching low near the base (kept demos
# of the second revision's ph and mh files spent at most 26 steps at it, the third revision's none:
# scripts/transport_demo_margins.py).
STUCK = 100


def wrist_joints(env) -> list:
    """(qpos address, upper limit) of each arm's joint 6, looked up by the joint's name in the MuJoCo model."""
    m = env.sim.model
    out = []
    for robot in env.robots:
        jid = m.joint_name2id(robot.robot_joints[margins.WRIST])
        out.append((int(m.jnt_qposadr[jid]), float(m.jnt_range[jid][1])))
    return out


def attempt(env, task, op, rng) -> dict:
    """One expert attempt, watched step by step: kept or not, how it failed, when each sub-task first showed, and the
    steps (count, last) at which each arm's wrist was at its joint limit, and the hammer's height above the target
    bin's floor when robot1 last opened its hand."""
    first, steps, step = {}, [0], env.step
    limit_steps = [[] for _ in env.robots]
    grip1, released = [-1.0], [None]

    def watched(action):
        if grip1[0] > 0 > action[13]:  # robot1's gripper command switches to open: read before the step runs
            released[0] = margins.hammer_height(env)
        grip1[0] = action[13]
        out = step(action)
        steps[0] += 1
        for name, done in progress.stages(out[0]["object-state"]).items():
            if done and name not in first:
                first[name] = steps[0]
        for arm, (adr, upper) in enumerate(wrist_joints(env)):  # env.sim is rebuilt at each reset: look up per step
            if env.sim.data.qpos[adr] > upper - margins.AT_LIMIT:
                limit_steps[arm].append(steps[0])
        return out

    env.step = watched
    try:
        failures = []
        kept = gen.rollout(env, task, op, rng, failures) is not None
    finally:
        env.step = step
    hammer = env.sim.data.body_xpos[env.transport.payload_body_id]
    return {"kept": kept, "steps": steps[0], "failure": failures[0] if failures else None, "first": first,
            "hammer_end": np.round(hammer, 3).tolist(),
            "wrist_at_limit": [{"steps": len(s), "last": s[-1] if s else None} for s in limit_steps],
            "last_release_height": released[0]}


def transport_task(mh_pace: Optional[float] = None, mh_noise: Optional[float] = None):
    """The generator's transport task, with mh_pace / mh_noise replaced where given."""
    task = gen.TASKS["transport"]
    return replace(task, mh_pace=task.mh_pace if mh_pace is None else mh_pace,
                   mh_noise=task.mh_noise if mh_noise is None else mh_noise)


def main(args: Args):
    task = transport_task(args.mh_pace, args.mh_noise)
    env = gen.make_env(task.env_name, gen.env_kwargs_for(task), seed=args.seed)
    rng = np.random.default_rng(args.seed + 1)  # as the generator seeds its operator rng
    op = gen.PROFICIENT if args.operator == "proficient" else gen.OPERATORS[args.operator]
    kept, pinned = 0, {True: 0, False: 0}
    for i in range(args.attempts):
        start = time.time()
        record = attempt(env, task, op, rng)
        kept += record["kept"]
        pinned[record["kept"]] += record["wrist_at_limit"][1]["steps"] > STUCK
        print(json.dumps({"attempt": i + 1, **record, "seconds": round(time.time() - start, 1)}), flush=True)
    print(f"kept {kept} / {args.attempts} attempts of the {args.operator} operator (seed {args.seed}, mh_pace "
          f"{task.mh_pace}, mh_noise {task.mh_noise}); robot1's wrist at its joint limit for more than {STUCK} steps "
          f"in {pinned[True]} of the {kept} kept and {pinned[False]} of the {args.attempts - kept} failed")


if __name__ == "__main__":
    main(tyro.cli(Args))
