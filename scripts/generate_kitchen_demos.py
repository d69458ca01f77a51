"""Scripted-expert demonstrations for Franka Kitchen (gymnasium-robotics FrankaKitchen-v1), in the Minari layout.

Usage (run from anywhere; paths are relative to the repository root, the folder above scripts/):

    python scripts/generate_kitchen_demos.py --dataset complete --num-demos 100   # fixed order, as D4RL complete
    python scripts/generate_kitchen_demos.py --dataset mixed --num-demos 100      # random orders and subsets
    python scripts/generate_kitchen_demos.py --validate data/minari/dit1dlnet/kitchen-complete-v0

What it does
  * Drives the Franka arm of FrankaKitchen-v1 through the microwave, the kettle, the light switch and the slide
    cabinet, the four tasks of D4RL's kitchen-complete, with the env's own 9-dim action: a joint velocity in
    [-1, 1], applied as the servo target ctrl = q_obs + 2 a dt (dt = 0.08 s, q_obs the noisy observed joints).
  * The expert plans in joint space from the simulator's poses: for each task a pre-pose in front of the handle,
    solved offline by damped-least-squares IK from many starts (the solution quickest to reach, over the hand
    orientations the task allows), a joint-space move there, then straight Cartesian moves (pull the microwave
    door along its arc in a loose pinch, carry the kettle by its handle in a pinch from the side, push the light
    switch and the cabinet door) tracked by differential IK. Pushes stop once the simulator shows the joint far
    enough (closed-loop, the way a person watches the door).
  * The joints are stiff position servos behind heavy joint damping: in one 0.08 s step a joint covers only the
    fraction alpha = 1 - exp(-dt kp / damping) of the way to its ctrl (0.50 for the shoulder and elbow, 0.62 for
    the wrist), and gravity pulls the arm down at a = 0. So the command leads each joint target by 1/alpha and
    carries the gravity hold qfrc_bias / kp, and the timing stalls wherever the next target is further than the
    servos can follow: no action is ever clipped at +-1 (the dataset has no saturated spikes).
  * `--dataset complete`: every episode does microwave -> kettle -> light switch -> slide cabinet (D4RL's
    complete order), at a per-episode speed and with centimetre-scale noise on the pre-poses.
    `--dataset mixed`: the same tasks in a random order (80% of the episodes do all four, the others a random
    two or three), with a wider spread of speeds and noise, so that the data is multimodal as the human sets are.
  * An episode ends at the step its last planned task is completed (a task counts once its joints come within
    0.3 of the goal, the env's BONUS_THRESH); only episodes that complete every planned task within 280 steps (the
    env's step limit; `--max-steps 450`, the official mixed and partial sets' limit, keeps slower ones) are kept.
    The expert success rate (kept / attempted) and the wall time are printed and stored in the metadata.
  * `--validate PATH` checks the layout, resets the env with each episode's seed and replays its actions: every
    episode must complete its tasks again and reproduce its observations.

The layout (Minari's, as the official D4RL/kitchen/{complete,partial,mixed}-v2 datasets; `minari.load_dataset`
reads it with MINARI_DATASETS_PATH set to the folder above `dit1dlnet/`):

    <out>/data/metadata.json       dataset_id, total_episodes, total_steps, data_format "hdf5", the serialized
                                   observation and action spaces, env_spec (FrankaKitchen-v1 with the four tasks),
                                   minari_version, plus expert_success_rate, attempts, generation_seconds, seed
    <out>/data/main_data.hdf5      episode_<i>/ with attrs id, seed, total_steps, tasks (JSON, the planned order)
        actions                    (T, 9) the env's velocity action
        observations/observation   (T+1, 59) robot qpos 9, robot qvel 9, object qpos 21, object qvel 20
        observations/achieved_goal/<task>, observations/desired_goal/<task>   (T+1, d) per task of the env
        rewards (T,), terminations (T,), truncations (T,)
        infos/joint_target         (T+1, 9) the servo target MuJoCo got at each step (row 0: the initial joints),
                                   i.e. the absolute joint position command, clip(q_obs + 2 a dt, joint limits)
        infos/tasks_completed      (T+1,) how many of the env's tasks were completed so far

Expert status (2-core machine, one process): see docs/kitchen.md for the measured success rates and times.
Not scripted: the hinge cabinet, the two burners.
"""
import contextlib
import io
import json
import os
import shutil
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import gymnasium as gym
import h5py
import mujoco
import numpy as np
import tyro
from scipy.spatial.transform import Rotation, Slerp

with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about the Adroit envs' rewards
    import gymnasium_robotics
warnings.filterwarnings("ignore", message=".*share an object")  # the env checker: the constant desired_goal dict

gym.register_envs(gymnasium_robotics)

REPO = Path(__file__).resolve().parents[1]
ENV_ID = "FrankaKitchen-v1"
TASKS = ("microwave", "kettle", "light switch", "slide cabinet")  # D4RL kitchen-complete's tasks, in its order
MAX_STEPS = 280  # FrankaKitchen-v1's registered step limit
DT = 0.08  # env step: 40 MuJoCo steps of 2 ms
OPEN_W, CLOSED_W = 0.04, 0.0  # finger joint targets
# Planning speed per arm joint (rad per step); the actuators (87 N m shoulder/elbow, 12 N m wrist) against the
# joint damping (100 and 10 N m s/rad) cap the speed near 0.07 and 0.1.
VMAX = np.array([0.06, 0.05, 0.06, 0.06, 0.08, 0.08, 0.08])
KETTLE_GOAL_XY = np.array([-0.17, 0.68])  # where the kettle body is carried (goal -0.23, 0.75; it counts within
# 0.3, and the kettle drifts about 5 cm towards -x on the way: placed further left it jams against the microwave)

# Hand orientations, columns = the end_effector site's x, y, z axes in the world: z is the approach direction and
# y the axis the fingers open along.
FORWARD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # approach +y, fingers open along x
FORWARD_VERTICAL = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])  # approach +y, open along z


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# pushing with closed fingers: any roll about the approach axis will do
PUSH = [rot_y(a) @ FORWARD for a in (0.0, np.pi / 2, -np.pi / 2)]


@dataclass
class Args:
    dataset: Literal["complete", "mixed"] = "complete"
    """complete: the four tasks in D4RL's order; mixed: random orders and subsets, wider speed and noise spread"""
    num_demos: int = 100
    """number of successful demonstrations to keep"""
    tasks: Optional[list[str]] = None
    """plan these tasks, in this order, in every episode instead (e.g. `--tasks kettle "light switch"`)"""
    seed: int = 0
    """seed of the episodes (attempt i resets the env with seed + i) and of the expert's variations"""
    out: Optional[str] = None
    """dataset folder; default data/minari/dit1dlnet/kitchen-<dataset>-v0 under the repository root"""
    max_steps: int = 280
    """an episode is kept only if it completes its planned tasks within this many steps (280: FrankaKitchen-v1's
    limit and the evaluation's; the official Minari mixed and partial sets allow 450), and the dataset's env_spec
    gets this step limit"""
    max_attempts: int = 0
    """give up after this many episodes (0: 2 * num_demos + 10)"""
    validate: Optional[str] = None
    """instead of generating, check this dataset folder and replay its actions (other flags are ignored)"""


class DatasetError(Exception):
    """A malformed dataset or a failed generation: reported as one 'error:' line and a non-zero exit."""


# ----------------------------------------------------------------------------------------------------------------
# Kinematics: a scratch copy of the model, so that planning never touches the simulation.


class Kinematics:
    def __init__(self, model):
        self.m, self.d = model, mujoco.MjData(model)
        self.ee = model.site("end_effector").id
        self.lo = model.jnt_range[:7, 0] + 0.05  # keep clear of the joint limits
        self.hi = model.jnt_range[:7, 1] - 0.05
        self.jp, self.jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))

    def fk(self, q: np.ndarray) -> tuple:
        self.d.qpos[:7] = q
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)  # the Jacobians need it
        return self.d.site_xpos[self.ee].copy(), self.d.site_xmat[self.ee].reshape(3, 3).copy()

    def ik(self, q: np.ndarray, pos: np.ndarray, R: np.ndarray, iters: int = 8, posture=None, step: float = 0.1):
        """Damped least squares on position and orientation (the orientation error counts half), with a pull
        towards `posture` in the nullspace; returns (q, error)."""
        q = q.copy()
        for _ in range(iters):
            p, Rc = self.fk(q)
            e = np.concatenate([pos - p, 0.25 * sum(np.cross(Rc[:, i], R[:, i]) for i in range(3))])
            if np.abs(e).max() < 1e-5:
                break
            mujoco.mj_jacSite(self.m, self.d, self.jp, self.jr, self.ee)
            J = np.vstack([self.jp[:, :7], 0.5 * self.jr[:, :7]])
            JJ = J @ J.T + 1e-4 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJ, e)
            if posture is not None:
                dq = dq + (np.eye(7) - J.T @ np.linalg.solve(JJ, J)) @ (0.05 * (posture - q))
            dq *= min(1.0, step / max(np.abs(dq).max(), 1e-12))
            q = np.clip(q + dq, self.lo, self.hi)
        p, Rc = self.fk(q)
        return q, float(np.linalg.norm(pos - p) + 0.1 * np.linalg.norm(Rotation.from_matrix(R @ Rc.T).as_rotvec()))

    def ik_global(self, q_ref: np.ndarray, pos: np.ndarray, R: np.ndarray, rng: np.random.Generator,
                  tries: int = 16) -> np.ndarray:
        """The IK solution, from q_ref and from random starts, that is quickest to reach from q_ref (in steps at
        VMAX), preferring joints away from their limits."""
        best = None
        for start in [q_ref] + [rng.uniform(self.lo, self.hi) for _ in range(tries)]:
            q, err = self.ik(start, pos, R, iters=120, step=0.3)
            if err < 2e-3:
                margin = np.minimum(q - self.lo, self.hi - q).min()
                cost = (np.abs(q - q_ref) / VMAX).max() - 10.0 * min(margin, 0.2)
                if best is None or cost < best[0]:
                    best = (cost, q)
        if best is None:
            raise RuntimeError(f"no IK solution reaches {np.round(pos, 3)}")
        return best[1]


def smooth(s: float) -> float:
    return s * s * (3 - 2 * s)


def trapezoid(s: float, ramp: float = 0.25) -> float:
    """Position along a velocity trapezoid (accelerate over the first `ramp`, cruise, decelerate)."""
    v = 1.0 / (1.0 - ramp)
    if s < ramp:
        return 0.5 * v * s * s / ramp
    if s > 1.0 - ramp:
        return 1.0 - 0.5 * v * (1.0 - s) ** 2 / ramp
    return v * (s - 0.5 * ramp)


# ----------------------------------------------------------------------------------------------------------------
# The expert: joint targets from the plan, turned into the env's velocity action.


class Expert:
    def __init__(self, env, obs: dict, rng: np.random.Generator, speed: float = 1.0, noise: float = 0.0):
        self.env, self.u, self.rng, self.speed, self.noise = env, env.unwrapped, rng, speed, noise
        m = self.u.model
        self.kin = Kinematics(m)
        self.kp = m.actuator_gainprm[:9, 0]
        self.alpha = 1.0 - np.exp(-DT * self.kp / m.dof_damping[:9])  # fraction of the way covered in one step
        self.obs = obs
        self.q_des = self.u.data.qpos[:7].copy()
        self.grip = OPEN_W
        self.posture = self.q_des.copy()
        self.pose = self.kin.fk(self.q_des)
        self.offset, self.last_goal = np.zeros(3), None  # cart_move's correction of the hand position
        self.record = []  # (action, info) per step

    def qpos(self, joint: str) -> float:
        return float(self.u.data.qpos[self.u.model.jnt_qposadr[self.u.model.joint(joint).id]])

    def site(self, name: str) -> np.ndarray:
        return self.u.data.site_xpos[self.u.model.site(name).id].copy()

    def jitter(self, scale: float = 0.01) -> np.ndarray:
        return self.rng.normal(0.0, self.noise * scale, 3)

    def reachable(self) -> tuple:
        """The joint targets the servos can be given this step without clipping the action at +-1: the command
        leads the target by 1/alpha and carries the gravity hold, and |ctrl - q_obs| = 2 dt |a| <= 2 dt."""
        q_obs = self.obs["observation"][:7]
        hold = self.u.data.qfrc_bias[:7] / self.kp[:7]
        reach = self.alpha[:7] * (0.95 * 2 * DT)
        return q_obs - hold - reach, q_obs - hold + reach

    def step(self) -> dict:
        q_obs = self.obs["observation"][:9]
        target = np.concatenate([self.q_des, [self.grip, self.grip]])
        hold = self.u.data.qfrc_bias[:9] / self.kp
        a = np.clip((target + hold - q_obs) / self.alpha / (2 * DT), -1.0, 1.0)
        self.obs, reward, terminated, truncated, info = self.env.step(a)
        info = {**info, "reward": reward, "terminated": terminated, "truncated": truncated,
                "joint_target": self.u.data.ctrl[:9].copy(), "obs": self.obs}
        self.record.append((a, info))
        return info

    def follow(self, target, n: int, grip: Optional[float] = None, profile=smooth, until=None):
        """Track target(s) for s along `profile` over n steps. The timing stalls while the next target is out of
        the servos' reach (it is clipped to it), so no action saturates, also while pushing against a door; with
        `until`, the move ends as soon as until() holds."""
        g0, t, steps = self.grip, 0.0, 0
        while t < 1.0 or steps == 0:
            if until is not None and steps > 0 and until():
                break
            t_next = min(1.0, t + 1.0 / n)
            q_next = target(profile(t_next))
            lo, hi = self.reachable()
            q_clipped = np.clip(q_next, lo, hi)
            if np.abs(q_clipped - q_next).max() < 1e-3 or steps > 6 * n:
                t = t_next
            self.q_des = q_clipped
            if grip is not None:
                self.grip = g0 + smooth(t) * (grip - g0)
            steps += 1
            yield self.step()

    def joint_move(self, q_goal: np.ndarray, n: int, grip: Optional[float] = None):
        q0 = self.q_des.copy()
        n = max(2, round(n * self.speed), int(np.ceil(1.34 * self.speed * (np.abs(q_goal - q0) / VMAX).max())))
        yield from self.follow(lambda s: q0 + s * (q_goal - q0), n, grip, profile=trapezoid)
        self.posture = q_goal.copy()
        self.pose = self.kin.fk(self.q_des)

    def cart_move(self, pos: np.ndarray, R: np.ndarray, n: int, grip: Optional[float] = None, until=None):
        """Straight line in position, slerp in orientation, minimum-jerk timing over n steps."""
        n = max(2, round(n * self.speed))
        p0, R0 = self.pose
        slerp = Slerp([0, 1], Rotation.from_matrix([R0, R]))

        def target(s):
            goal = p0 + s * (pos - p0)
            # closed loop on the hand's position: the servos sag a little under gravity and loads, so the target
            # carries the integrated error of the hand as the simulator shows it (up to 3 cm)
            self.offset = np.clip(self.offset + 0.3 * (self.last_goal - self.site("end_effector")), -0.03, 0.03)
            self.last_goal = goal
            return self.kin.ik(self.q_des, goal + self.offset, slerp(s).as_matrix(), posture=self.posture)[0]

        self.last_goal = self.site("end_effector") if self.last_goal is None else self.last_goal
        yield from self.follow(target, n, grip, until=until)
        self.pose = (pos.copy(), R.copy()) if until is None else self.kin.fk(self.q_des)

    def hold(self, n: int, grip: Optional[float] = None):
        return self.cart_move(*self.pose, n, grip)

    def goto(self, pos: np.ndarray, Rs: list, n: int, grip: Optional[float] = None, then: tuple = ()):
        """Joint-space move to the pre-pose solution quickest to reach, over the allowed hand orientations Rs;
        `then` lists the positions the hand visits next at that orientation, whose joint-space cost counts too."""
        best = None
        for R in Rs:
            q = self.kin.ik_global(self.q_des, pos, R, self.rng)
            cost, qk = (np.abs(q - self.q_des) / VMAX).max(), q
            for p in then:
                qn, err = self.kin.ik(qk, p, R, iters=60, posture=q)
                cost += (np.abs(qn - qk) / VMAX).max() + (1e3 if err > 5e-3 else 0.0)
                qk = qn
            if best is None or cost < best[0]:
                best = (cost, q, R)
        _, q, R = best
        yield from self.joint_move(q, n, grip)
        self.pose = (pos.copy(), R.copy())
        self.offset, self.last_goal = np.zeros(3), None  # the closed loop starts afresh at each pre-pose


# ----------------------------------------------------------------------------------------------------------------
# The four tasks. Handle positions come from the env's sites; the microwave hinge from its joint anchor.


def microwave(ex: Expert):
    h = ex.site("microhandle_site")  # vertical bar on the door's free edge
    hinge = ex.u.data.xanchor[ex.u.model.joint("microwave").id][:2].copy()
    R = FORWARD
    yield from ex.goto(h + np.array([0.0, -0.12, 0.0]) + ex.jitter(), [R], 18, grip=OPEN_W)
    yield from ex.cart_move(h + np.array([0.0, -0.005, 0.0]), R, 8)
    yield from ex.hold(3, grip=0.012)  # a loose pinch: the bar can turn inside it as the door swings
    r = h[:2] - hinge
    for k in range(1, 7):  # pull along the door's arc to -0.6 rad, the hand keeping its orientation
        th = -0.1 * k
        c, s = np.cos(th), np.sin(th)
        xy = hinge + np.array([c * r[0] - s * r[1], s * r[0] + c * r[1]])
        yield from ex.cart_move(np.array([xy[0], xy[1], h[2]]), R, 3)
    yield from ex.hold(2, grip=OPEN_W)
    p, Rc = ex.pose
    yield from ex.cart_move(p + np.array([0.04, -0.02, 0.02]), Rc, 3)


def kettle(ex: Expert):
    h = ex.site("kettle_site")  # handle bar along x on top of the kettle
    body = ex.u.data.xpos[ex.u.model.body("kettle").id][:2].copy()
    Rs = [FORWARD_VERTICAL, FORWARD_VERTICAL @ np.diag([-1.0, -1.0, 1.0])]  # fingers above and below the bar
    yield from ex.goto(h + np.array([0.0, -0.12, 0.0]) + ex.jitter(), Rs, 18, grip=OPEN_W)
    R = ex.pose[1]
    yield from ex.cart_move(h, R, 8)
    yield from ex.hold(4, grip=CLOSED_W)
    lift = np.array([0.0, 0.0, 0.06])
    shift = np.append(KETTLE_GOAL_XY - body, 0.0) + np.append(ex.jitter(0.005)[:2], 0.0)
    yield from ex.cart_move(h + lift, R, 6)
    yield from ex.cart_move(h + lift + shift, R, 16)
    yield from ex.cart_move(h + shift, R, 6)
    yield from ex.hold(4, grip=OPEN_W)
    p, Rc = ex.pose
    yield from ex.cart_move(p + np.array([0.0, -0.08, 0.0]), Rc, 5)


def light_switch(ex: Expert):
    h = ex.site("light_site")  # the switch lever; pushed towards -x
    path = [h + np.array([0.06, 0.0, 0.0]), h + np.array([-0.17, 0.0, 0.0])]
    yield from ex.goto(h + np.array([0.06, -0.08, 0.0]) + ex.jitter(), PUSH, 18, grip=CLOSED_W, then=path)
    R = ex.pose[1]
    yield from ex.cart_move(path[0], R, 5)
    yield from ex.cart_move(path[1], R, 10, until=lambda: ex.qpos("light_switch") < -0.5)
    p, Rc = ex.pose
    yield from ex.cart_move(p + np.array([0.0, -0.06, 0.0]), Rc, 4)


def slide_cabinet(ex: Expert):
    h = ex.site("slide_site")  # the door's handle; the door slides towards +x
    path = [h + np.array([-0.07, 0.0, 0.0]), h + np.array([0.25, 0.0, 0.0])]
    yield from ex.goto(h + np.array([-0.07, -0.1, 0.0]) + ex.jitter(), PUSH, 18, grip=CLOSED_W, then=path)
    R = ex.pose[1]
    yield from ex.cart_move(path[0], R, 5)
    yield from ex.cart_move(path[1], R, 10, until=lambda: ex.qpos("slide_cabinet") > 0.3)
    p, Rc = ex.pose
    yield from ex.cart_move(p + np.array([0.0, -0.06, 0.0]), Rc, 4)


PLANS = {"microwave": microwave, "kettle": kettle, "light switch": light_switch, "slide cabinet": slide_cabinet}


# ----------------------------------------------------------------------------------------------------------------
# Episodes


def make_env(max_steps: int = MAX_STEPS):
    return gym.make(ENV_ID, tasks_to_complete=list(TASKS), max_episode_steps=max_steps)


def episode_style(dataset: str, rng: np.random.Generator) -> tuple:
    """(planned tasks, speed, noise) of one episode: speed multiplies the planned durations (bigger = slower),
    noise scales the centimetre jitter of the pre-poses."""
    if dataset == "complete":
        return list(TASKS), rng.uniform(0.9, 1.1), 0.5
    tasks = list(rng.permutation(TASKS))
    if rng.uniform() < 0.2:
        tasks = tasks[:int(rng.integers(2, 4))]
    return tasks, rng.uniform(0.8, 1.2), 1.0


def rollout(env, tasks: list, seed: int, rng: np.random.Generator, speed: float, noise: float,
            max_steps: int = MAX_STEPS) -> tuple:
    """Run the expert once: (the recorded episode if it completes every planned task within max_steps, else None;
    the step at which each task was completed)."""
    obs, reset_info = env.reset(seed=seed)
    ex = Expert(env, obs, rng, speed, noise)
    first_obs = obs
    done_at = {}

    def plan():
        for task in tasks:
            yield from PLANS[task](ex)

    try:
        for info in plan():
            for task in info["step_task_completions"]:
                done_at.setdefault(task, len(ex.record))
            if all(t in done_at for t in tasks) or len(ex.record) >= max_steps or info["terminated"]:
                break
    except RuntimeError:  # no IK solution (never seen with these plans); counted as a failed attempt
        return None, done_at
    if not all(t in done_at for t in tasks) or max(done_at.values()) > max_steps:
        return None, done_at
    T = max(done_at.values())  # the episode ends at the step its last planned task completes
    steps = [info for _, info in ex.record[:T]]
    observations = [first_obs] + [info["obs"] for info in steps]
    ep = {"actions": np.array([a for a, _ in ex.record[:T]]),
          "observation": np.array([o["observation"] for o in observations]),
          "achieved_goal": {k: np.array([o["achieved_goal"][k] for o in observations]) for k in TASKS},
          "desired_goal": {k: np.array([o["desired_goal"][k] for o in observations]) for k in TASKS},
          "rewards": np.array([info["reward"] for info in steps], dtype=np.float64),
          "terminations": np.array([info["terminated"] for info in steps], dtype=bool),
          "truncations": np.zeros(T, dtype=bool),
          "joint_target": np.array([first_obs["observation"][:9]] + [info["joint_target"] for info in steps]),
          "tasks_completed": np.array([0] + [len(info["episode_task_completions"]) for info in steps]),
          "tasks": tasks}
    ep["truncations"][-1] = not ep["terminations"][-1]  # a partial episode stops at its last task: truncated
    return ep, done_at


# ----------------------------------------------------------------------------------------------------------------
# Writing the Minari layout with h5py


def write_episode(group: h5py.Group, ep: dict, index: int, seed: int):
    group.attrs["id"] = index
    group.attrs["seed"] = seed
    group.attrs["total_steps"] = len(ep["actions"])
    group.attrs["tasks"] = json.dumps(ep["tasks"])
    group.create_dataset("actions", data=ep["actions"])
    obs = group.create_group("observations")
    obs.create_dataset("observation", data=ep["observation"])
    for key in ("achieved_goal", "desired_goal"):
        sub = obs.create_group(key)
        for task, value in ep[key].items():
            sub.create_dataset(task, data=value)
    for key in ("rewards", "terminations", "truncations"):
        group.create_dataset(key, data=ep[key])
    infos = group.create_group("infos")
    infos.create_dataset("joint_target", data=ep["joint_target"])
    infos.create_dataset("tasks_completed", data=ep["tasks_completed"])


def dataset_id_of(dataset: str) -> str:
    return f"dit1dlnet/kitchen-{dataset}-v0"


def generate(args: Args):
    import minari
    from minari.serialization import serialize_space
    from tqdm import tqdm

    unknown = [t for t in args.tasks or () if t not in TASKS]
    if unknown:
        raise DatasetError(f"no scripted expert for {', '.join(unknown)}; --tasks takes {', '.join(TASKS)}")
    out = Path(args.out) if args.out else REPO / "data" / "minari" / dataset_id_of(args.dataset)
    if (out / "data").exists():
        raise DatasetError(f"{out / 'data'} already exists; delete it or pass another --out")
    max_attempts = args.max_attempts or 2 * args.num_demos + 10
    rng = np.random.default_rng(args.seed)
    env = make_env(args.max_steps)
    tmp = out.with_name(out.name + ".tmp")  # renamed on completion, so a crash never leaves a half dataset
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "data").mkdir(parents=True)
    start = time.time()
    kept, attempts, total, lengths, per_task = 0, 0, 0, [], {t: [0, 0] for t in TASKS}
    with h5py.File(tmp / "data" / "main_data.hdf5", "w", track_order=True) as f, \
            tqdm(total=args.num_demos, desc=f"kitchen-{args.dataset}") as bar:
        while kept < args.num_demos and attempts < max_attempts:
            seed = args.seed + attempts
            tasks, speed, noise = episode_style(args.dataset, rng)
            tasks = list(args.tasks) if args.tasks else tasks
            attempts += 1
            ep, done_at = rollout(env, tasks, seed, rng, speed, noise, args.max_steps)
            for task in tasks:  # per task: completed / planned (a task cut off by the step limit failed)
                per_task[task][0] += task in done_at
                per_task[task][1] += 1
            if ep is None:
                continue
            write_episode(f.create_group(f"episode_{kept}"), ep, kept, seed)
            kept += 1
            total += len(ep["actions"])
            lengths.append(len(ep["actions"]))
            bar.update(1)
            bar.set_postfix(success=f"{kept / attempts:.2f}", steps=len(ep["actions"]))
    elapsed = time.time() - start
    spec = env.spec
    metadata = {
        "dataset_id": dataset_id_of(args.dataset), "total_episodes": kept, "total_steps": total,
        "data_format": "hdf5", "observation_space": serialize_space(env.observation_space),
        "action_space": serialize_space(env.action_space), "env_spec": spec.to_json(),
        "minari_version": minari.__version__, "author": ["dit1dlnet scripted expert"],
        "algorithm_name": "scripted joint-space expert (scripts/generate_kitchen_demos.py)",
        "description": f"{args.dataset}: " + ("the four kitchen-complete tasks in D4RL's order" if args.dataset ==
                                               "complete" else "the four tasks in random orders and subsets"),
        "requirements": ["gymnasium-robotics>=1.4", "mujoco==3.3.7"],
        "expert_success_rate": kept / max(attempts, 1), "attempts": attempts, "generation_seconds": elapsed,
        "seed": args.seed, "episode_length_mean": float(np.mean(lengths)) if lengths else 0.0,
        "episode_length_max": int(max(lengths)) if lengths else 0,
        "dataset_size": round((tmp / "data" / "main_data.hdf5").stat().st_size / 2 ** 20, 2),
        "task_success_rates": {t: c / n for t, (c, n) in per_task.items() if n},
    }
    with open(tmp / "data" / "metadata.json", "w") as f:
        json.dump(metadata, f)
    summary = (f"kept {kept} / {attempts} attempts: expert success rate {kept / max(attempts, 1):.3f} (per task: "
               + ", ".join(f"{t} {c}/{n}" for t, (c, n) in per_task.items() if n)
               + f"), {total} steps (episode length mean {metadata['episode_length_mean']:.1f}, max "
               f"{metadata['episode_length_max']}), {elapsed:.1f} s")
    if kept < args.num_demos:
        partial = out.with_name(out.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        os.replace(tmp, partial)
        print(f"{summary} -> {partial}")
        raise DatasetError(f"only {kept} of {args.num_demos} demos succeeded within {attempts} attempts; the {kept} "
                           f"kept are in {partial}, not in {out}")
    out.mkdir(parents=True, exist_ok=True)
    os.replace(tmp / "data", out / "data")
    shutil.rmtree(tmp)
    print(f"{summary} -> {out}")


# ----------------------------------------------------------------------------------------------------------------
# Validation


def require(node, key: str, where: str):
    if key not in node:
        raise DatasetError(f"missing key '{where}/{key}'" if where else f"missing key '{key}'")
    return node[key]


def data_folder(path: str) -> Path:
    """A Minari dataset folder (holding data/) or its data/ folder itself."""
    p = Path(path)
    if (p / "data" / "metadata.json").exists():
        return p / "data"
    if (p / "metadata.json").exists():
        return p
    raise DatasetError(f"{path} is not a Minari dataset folder (no data/metadata.json)")


def check_structure(folder: Path) -> tuple:
    """Raise DatasetError on the first missing key or inconsistent shape; return (metadata, episode names)."""
    try:
        metadata = json.loads((folder / "metadata.json").read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{folder / 'metadata.json'} is not JSON ({e})")
    for key in ("dataset_id", "total_episodes", "total_steps", "data_format", "observation_space", "action_space",
                "env_spec", "minari_version"):
        require(metadata, key, "metadata.json")
    if metadata["data_format"] != "hdf5":
        raise DatasetError(f"data_format is {metadata['data_format']!r}, expected 'hdf5'")
    if not (folder / "main_data.hdf5").exists():
        raise DatasetError(f"missing {folder / 'main_data.hdf5'}")
    with h5py.File(folder / "main_data.hdf5", "r") as f:
        names = sorted((k for k in f if k.startswith("episode_")), key=lambda s: int(s.split("_")[1]))
        if len(names) != metadata["total_episodes"] or not names:
            raise DatasetError(f"{len(names)} episode groups, metadata says {metadata['total_episodes']}")
        steps = 0
        for name in names:
            g = f[name]
            T = len(require(g, "actions", name))
            steps += T
            if g["actions"].shape != (T, 9):
                raise DatasetError(f"'{name}/actions' has shape {g['actions'].shape}, expected ({T}, 9)")
            if require(g, "observations/observation", name).shape != (T + 1, 59):
                raise DatasetError(f"'{name}/observations/observation' has shape "
                                   f"{g['observations/observation'].shape}, expected ({T + 1}, 59)")
            for key in ("rewards", "terminations", "truncations"):
                if require(g, key, name).shape != (T,):
                    raise DatasetError(f"'{name}/{key}' has shape {g[key].shape}, expected ({T},)")
            if not (g["terminations"][-1] or g["truncations"][-1]):
                raise DatasetError(f"'{name}' ends neither terminated nor truncated")
        if steps != metadata["total_steps"]:
            raise DatasetError(f"the episodes hold {steps} steps, metadata says {metadata['total_steps']}")
    return metadata, names


def validate(path: str):
    from gymnasium.envs.registration import EnvSpec

    folder = data_folder(path)
    metadata, names = check_structure(folder)
    env = gym.make(EnvSpec.from_json(metadata["env_spec"]))
    goals = env.unwrapped.goal
    ok, worst = 0, 0.0
    with h5py.File(folder / "main_data.hdf5", "r") as f:
        for name in names:
            g = f[name]
            actions, recorded = g["actions"][()], g["observations/observation"][()]
            if "tasks" in g.attrs:
                tasks = json.loads(g.attrs["tasks"])
            else:  # e.g. an official dataset: the tasks whose goal the recorded episode ends at
                achieved = {t: g[f"observations/achieved_goal/{t}"][-1] for t in goals}
                tasks = [t for t in goals if np.linalg.norm(achieved[t] - goals[t]) < 0.3]
            obs, _ = env.reset(seed=int(g.attrs["seed"]))
            dev = float(np.abs(obs["observation"] - recorded[0]).max())
            info = {"episode_task_completions": []}
            for t, a in enumerate(actions):
                obs, _, _, _, info = env.step(a)
                dev = max(dev, float(np.abs(obs["observation"] - recorded[t + 1]).max()))
            success = all(t in info["episode_task_completions"] for t in tasks)
            ok += success
            worst = max(worst, dev)
            print(f"{name}: {len(actions)} steps, tasks {tasks}, replay completes them: {success}, "
                  f"max observation deviation {dev:.2e}")
    print(f"replay success rate {ok / len(names):.3f} ({ok}/{len(names)}), max observation deviation {worst:.2e}")
    if ok < len(names):
        raise DatasetError(f"{len(names) - ok} of {len(names)} episodes no longer complete their tasks when "
                           f"replayed: {path} does not match this gymnasium-robotics/MuJoCo, or it is damaged")


def main():
    args = tyro.cli(Args)
    try:
        if args.validate:
            validate(args.validate)
        else:
            generate(args)
    except (DatasetError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
