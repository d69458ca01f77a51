"""Scripted-expert demonstrations for robosuite 1.5 tasks, written in the robomimic v1.5 low-dim HDF5 format.

Usage (run from anywhere; paths are relative to the repository root, the folder above scripts/):

    python scripts/generate_robomimic_demos.py --task lift --num-demos 200              # proficient (ph)
    python scripts/generate_robomimic_demos.py --task can --num-demos 300 --quality mh  # mixed operators
    python scripts/generate_robomimic_demos.py --validate data/robomimic/lift/ph/low_dim_v15.hdf5

What it does
  * Builds the robosuite env with a Panda and the BASIC composite controller switched to ABSOLUTE world-frame
    pose input: an action is [x, y, z, axis-angle (3), gripper] with gripper -1 open / +1 closed.
  * A waypoint expert reads the true object poses from the simulator (approach above the object, descend, close,
    lift, carry to the target, release, retreat), interpolates between waypoints (linear in position, slerp in
    orientation) and keeps the gripper pointing down, with the yaw matched to the object (cube face, nut handle).
  * Only episodes that end in `env._check_success()` are kept; the expert success rate (kept / attempted), each
    failed attempt (its operator, its steps, and whether it ran out of steps or its plan ended unsolved) and the
    wall time are printed and stored as attrs on `data`.
  * `--quality mh` replays the same expert through three operator classes (better / okay / worse) that are slower,
    noisier (temporally correlated action noise) and hesitant (pauses, an occasional release-and-regrasp), and
    records the class in mask/better, mask/okay, mask/worse. Classes are assigned round-robin over kept demos.
  * `--validate PATH` checks the file structure, resets the env from each demo's model_file + states[0], replays
    actions_abs and reports replay success and the max |replayed - recorded| state deviation.

Stored actions
  * `actions_abs` (T, 7): the absolute world-frame commands that were executed.
  * `actions` (T, 7): the same command as a robosuite OSC_POSE *delta* action, i.e. what the default controller
    (input_type "delta", input_ref_frame "base", goal relative to the achieved pose) needs to reach that target:
    pos = R_base^T (p_target - p_eef) / 0.05 and rot = R_base^T axis-angle(R_target R_eef^T) / 0.5, clipped to
    [-1, 1] (0.05 m and 0.5 rad are the default output_max). p_eef, R_eef is the grip site pose at that step.
    scripts/convert_robomimic_to_absolute.py converts them back to actions_abs, as it converts robomimic's own
    files; tests/test_robomimic_conversion.py compares the result with the recorded actions_abs.
  * env_args stores the kwargs passed to robosuite.make, so its controller is the ABSOLUTE one (matches
    actions_abs). To roll out a policy trained on `actions`, set input_type "delta" and input_ref_frame "base".

Expert status (measured on a shared 2-core machine; commands and times in docs/robomimic_data.md)
  * lift: 20/20 attempts succeeded (ph), 12/12 (mh).   * can: 10/10 (ph), 6/6 (mh).
  * square: 10/10 (ph), 6/6 (mh).
  * transport (two Pandas, lid off, trash to the trash bin, hammer handed over and lowered into the target bin),
    capped at the 700 steps an evaluation episode gets: 200/201 (ph, seed 0) and 200/206 (mh, seed 4) since robot1's
    two low reaches are tilted towards its base (before: 200/202 and 200/211).
  * tool_hang (frame stood up with a tilted wrist and pushed into the stand, tool swung onto the frame's hook),
    capped at 700 steps: 20/21 (ph, seed 1), 30/33 (ph, seed 2).

Reproducibility: `--seed` seeds the env's own rng (object placement and the robot's initial joint noise; passed to
robosuite.make as `seed`), the global numpy rng and the operator noise, so the same command gives the same file.
"""
import json
import os
import sys
import time
from dataclasses import dataclass, field, replace
from itertools import chain
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Literal, Optional

import h5py
import numpy as np
import tyro
from scipy.spatial.transform import Rotation, Slerp

REPO = Path(__file__).resolve().parents[1]

OPEN, CLOSED = -1.0, 1.0
# Grip-site orientation with the fingers pointing straight down and yaw 0 (closing along world y), as at reset.
DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# robosuite OSC_POSE default output_max: a delta action of 1 means 5 cm / 0.5 rad.
DELTA_POS_SCALE, DELTA_ROT_SCALE = 0.05, 0.5
SUCCESS_HOLD = 5  # an episode ends once the task has been solved this many consecutive steps


@dataclass
class Args:
    task: Literal["lift", "can", "square", "tool_hang", "transport"] = "lift"
    """which robomimic task to generate (robosuite Lift, PickPlaceCan, NutAssemblySquare, ToolHang, TwoArmTransport)"""
    num_demos: int = 200
    """number of successful demonstrations to keep"""
    quality: Literal["ph", "mh"] = "ph"
    """ph: one proficient scripted operator; mh: mixed better/okay/worse operators recorded in the masks"""
    seed: int = 0
    """seed for numpy, the env's object placement and the operator noise"""
    out: Optional[str] = None
    """output file; default data/robomimic/<task>/<quality>/low_dim_v15.hdf5 under the repository root"""
    max_attempts: int = 0
    """give up after this many episodes (0: 3 * num_demos + 10)"""
    validate: Optional[str] = None
    """instead of generating, check this dataset and replay its actions_abs (other flags are ignored)"""


class DatasetError(Exception):
    """A malformed dataset: reported as one 'error:' line and a non-zero exit."""


# ----------------------------------------------------------------------------------------------------------------
# Rotations. robosuite quaternions in sim.data are (w, x, y, z); scipy uses (x, y, z, w).


def rot_z(yaw: float) -> np.ndarray:
    return Rotation.from_euler("z", yaw).as_matrix()


def down(yaw: float) -> np.ndarray:
    """Gripper pointing down, rotated by `yaw` about world z."""
    return rot_z(yaw) @ DOWN


def body_yaw(env, body_id: int) -> float:
    """Yaw of a body's x axis in the world xy plane."""
    xmat = env.sim.data.body_xmat[body_id].reshape(3, 3)
    return float(np.arctan2(xmat[1, 0], xmat[0, 0]))


def nearest_yaw(yaw: float, period: float, ref: float = 0.0) -> float:
    """The yaw + k * period closest to `ref` (symmetric grasps: pick the one needing the least wrist turn)."""
    return yaw + period * np.round((ref - yaw) / period)


def wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


# ----------------------------------------------------------------------------------------------------------------
# Operators: ph uses PROFICIENT; mh cycles through the three classes robomimic names better / okay / worse.


@dataclass
class Operator:
    name: str
    speed: float  # multiplies the number of interpolation steps per waypoint (bigger = slower)
    speed_jitter: float  # per-demo uniform +- jitter on speed
    noise_pos: float  # std (m) of the correlated position noise added to each action
    noise_rot: float  # std (rad) of the correlated orientation noise
    pause_prob: float  # chance of a pause after each waypoint
    regrasp_prob: float  # chance of opening, backing off and grasping again after a grasp


PROFICIENT = Operator("proficient", 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
OPERATORS = {
    "better": Operator("better", 1.2, 0.1, 0.002, 0.01, 0.05, 0.0),
    "okay": Operator("okay", 1.6, 0.2, 0.004, 0.02, 0.25, 0.15),
    "worse": Operator("worse", 2.0, 0.3, 0.006, 0.03, 0.4, 0.35),
}


class Arm:
    """Commanded pose of one arm plus helpers that yield interpolated absolute actions toward waypoints.

    The experts below are generators: each `yield from arm.move(...)` produces one 7-dim action per env step, and
    because generators run lazily, object poses read between moves are the poses at that moment of the episode.
    """

    def __init__(self, env, robot: int, op: Operator, rng: np.random.Generator, speed: float):
        self.env, self.op, self.rng, self.speed = env, op, rng, speed
        self.site = env.robots[robot].eef_site_id["right"]
        self.pos = env.sim.data.site_xpos[self.site].copy()
        self.rot = env.sim.data.site_xmat[self.site].reshape(3, 3).copy()
        self.grip = OPEN
        self.yaw0 = float(np.arctan2(-self.rot[0, 0], self.rot[1, 0]))  # yaw of the reset pose (DOWN has yaw 0)

    def eef(self):
        """Achieved grip-site pose (position (3,), rotation (3, 3))."""
        return (self.env.sim.data.site_xpos[self.site].copy(),
                self.env.sim.data.site_xmat[self.site].reshape(3, 3).copy())

    def action(self) -> np.ndarray:
        return np.concatenate([self.pos, Rotation.from_matrix(self.rot).as_rotvec(), [self.grip]])  # (7,)

    def move(self, pos, rot=None, grip=None, steps: int = 20, pause: bool = True) -> Iterator[np.ndarray]:
        rot = self.rot if rot is None else rot
        n = max(1, round(steps * self.speed))
        slerp = Slerp([0, 1], Rotation.from_matrix([self.rot, rot]))
        start = self.pos.copy()
        self.grip = self.grip if grip is None else grip
        for i in range(1, n + 1):
            s = i / n
            s = 3 * s ** 2 - 2 * s ** 3  # ease in/out: smooth starts and stops, like a person would move
            self.pos = start + s * (np.asarray(pos) - start)
            self.rot = slerp([s]).as_matrix()[0]
            yield self.action()
        if pause and self.rng.random() < self.op.pause_prob:  # hesitation
            yield from self.hold(int(self.rng.integers(5, 20)))

    def hold(self, steps: int, grip=None) -> Iterator[np.ndarray]:
        self.grip = self.grip if grip is None else grip
        for _ in range(steps):
            yield self.action()

    def settle(self, tol: float = 0.004, max_steps: int = 30) -> Iterator[np.ndarray]:
        """Hold the command until the hand is within `tol` metres of it (the arm lags behind moving targets). A noisy
        operator's hand never gets closer than its own tremor: the tolerance grows by 2.5 times the noise's std."""
        tol = tol + 2.5 * self.op.noise_pos
        for _ in range(max_steps):
            if np.linalg.norm(self.eef()[0] - self.pos) < tol:
                break
            yield self.action()

    def wait_still(self, body: int, tol: float = 0.001, max_steps: int = 40) -> Iterator[np.ndarray]:
        """Hold the command until `body` (e.g. a carried object swinging in the hand) moves less than `tol` metres
        in one step."""
        last = self.env.sim.data.body_xpos[body].copy()
        for _ in range(max_steps):
            yield self.action()
            now = self.env.sim.data.body_xpos[body].copy()
            if np.linalg.norm(now - last) < tol:
                break
            last = now

    def grasp(self, steps: int = 10) -> Iterator[np.ndarray]:
        """Close the gripper; a hesitant operator sometimes lets go, backs off 3 cm and grasps again."""
        yield from self.hold(steps, CLOSED)
        if self.rng.random() < self.op.regrasp_prob:
            yield from self.hold(steps, OPEN)
            grasp_pos = self.pos.copy()
            yield from self.move(grasp_pos + [0, 0, 0.03], steps=8, pause=False)
            yield from self.hold(int(self.rng.integers(3, 10)))
            yield from self.move(grasp_pos, steps=8, pause=False)
            yield from self.hold(steps, CLOSED)

    def release(self, steps: int = 10) -> Iterator[np.ndarray]:
        yield from self.hold(steps, OPEN)


# ----------------------------------------------------------------------------------------------------------------
# Experts, one generator per task. Heights are world z in metres; the table top is at z = 0.8 (Lift, Square) and
# the bins' floor at 0.8 (Can).


def expert_lift(env, arms: List[Arm]) -> Iterator[np.ndarray]:
    arm = arms[0]
    cube = env.sim.data.body_xpos[env.cube_body_id].copy()
    # Cube is 4-fold symmetric about z: close the fingers across a pair of faces.
    rot = down(nearest_yaw(body_yaw(env, env.cube_body_id), np.pi / 2))
    yield from arm.move(cube + [0, 0, 0.10], rot, OPEN, steps=30)
    cube = env.sim.data.body_xpos[env.cube_body_id].copy()
    yield from arm.move(cube + [0, 0, -0.005], steps=20)
    yield from arm.grasp()
    yield from arm.move(cube + [0, 0, 0.20], steps=30)
    yield from arm.hold(10)


def expert_can(env, arms: List[Arm]) -> Iterator[np.ndarray]:
    arm = arms[0]
    can_id = env.obj_body_id[env.obj_to_use]
    target = env.target_bin_placements[env.object_id]
    rot = down(0.0)  # a cylinder: any yaw grasps it
    can = env.sim.data.body_xpos[can_id].copy()
    yield from arm.move(can + [0, 0, 0.10], rot, OPEN, steps=30)
    can = env.sim.data.body_xpos[can_id].copy()
    yield from arm.move(can + [0, 0, 0.0], steps=20)
    yield from arm.grasp()
    yield from arm.move(arm.pos + [0, 0, 0.15], steps=20)
    # Carry high enough to clear the bin walls, then lower the can into the target compartment.
    yield from arm.move([target[0], target[1], arm.pos[2]], steps=40)
    hand_to_can = env.sim.data.body_xpos[can_id][2] - arm.eef()[0][2]
    yield from arm.move([target[0], target[1], target[2] + 0.1 - hand_to_can], steps=20)
    yield from arm.release()
    yield from arm.move(arm.pos + [0, 0, 0.15], steps=20)
    yield from arm.hold(10)


def expert_square(env, arms: List[Arm]) -> Iterator[np.ndarray]:
    arm = arms[0]
    nut = env.nuts[env.nut_id]
    nut_id = env.obj_body_id[nut.name]
    handle_site = env.sim.model.site_name2id(nut.important_sites["handle"])
    peg = env.sim.data.body_xpos[env.peg1_body_id].copy()  # the square nut goes on peg1
    # The handle sticks out along the nut's x axis; fingers close across it (grip yaw = nut yaw, mod pi).
    yaw = nearest_yaw(body_yaw(env, nut_id), np.pi)
    rot = down(yaw)
    handle = env.sim.data.site_xpos[handle_site].copy()
    yield from arm.move(handle + [0, 0, 0.10], rot, OPEN, steps=30)
    handle = env.sim.data.site_xpos[handle_site].copy()
    yield from arm.move(handle + [0, 0, -0.005], steps=20)
    yield from arm.grasp()
    yield from arm.move(arm.pos + [0, 0, 0.20], steps=25)
    # In-hand pose of the nut: turn the wrist so the nut's square hole lines up with the square peg (any multiple
    # of 90 degrees), and move the hand so that the nut's centre (not the hand) ends up above the peg.
    nut_yaw = body_yaw(env, nut_id)
    turn = wrap(np.pi / 2 * np.round(nut_yaw / (np.pi / 2)) - nut_yaw)
    offset = rot_z(turn) @ (env.sim.data.body_xpos[nut_id] - arm.eef()[0])
    above = np.array([peg[0] - offset[0], peg[1] - offset[1], arm.pos[2]])
    yield from arm.move(above, rot_z(turn) @ arm.rot, steps=50)
    # Closed-loop correction: the carried nut lags and may have slipped in the hand; re-centre it over the peg.
    for _ in range(3):
        yield from arm.settle()
        error = peg[:2] - env.sim.data.body_xpos[nut_id][:2]
        if np.abs(error).max() < 0.003:
            break
        yield from arm.move(arm.pos + [error[0], error[1], 0], steps=10, pause=False)
    offset = env.sim.data.body_xpos[nut_id] - arm.eef()[0]
    # Peg top is at z = 0.95; drop the nut's centre to just above the table.
    yield from arm.move([arm.pos[0], arm.pos[1], 0.84 - offset[2]], steps=30)
    yield from arm.release()
    yield from arm.move(arm.pos + [0, 0, 0.15], steps=20)
    yield from arm.hold(10)


def grip_yaw(arm: Arm, closing_yaw: float, period: float = np.pi) -> float:
    """Gripper yaw whose fingers close along the world direction `closing_yaw`, nearest the arm's reset yaw."""
    return nearest_yaw(closing_yaw - np.pi / 2, period, arm.yaw0)


def tip_towards(rot: np.ndarray, direction, degrees: float) -> np.ndarray:
    """`rot` turned by `degrees` about its own closing axis (the grip site's x), the way that tips the fingertips
    (its z axis) towards the horizontal world `direction` (xy)."""
    closing, approach = rot[:, 0], rot[:, 2]
    sign = np.sign(np.dot(np.cross(closing, approach)[:2], direction))
    return Rotation.from_rotvec(closing * sign * np.radians(degrees)).as_matrix() @ rot


def in_parallel(arms: List[Arm], *plans) -> Iterator[np.ndarray]:
    """Step several arms' plans together (one per arm, None = hold still) until all are done."""
    plans = [iter(p) if p is not None else iter(()) for p in plans] + [iter(())] * (len(arms) - len(plans))
    while True:
        actions, alive = [], False
        for arm, plan in zip(arms, plans):
            a = next(plan, None)
            alive |= a is not None
            actions.append(arm.action() if a is None else a)
        if not alive:
            return
        yield np.concatenate(actions)


def pick(env, arm: Arm, pos_fn, rot, lift_to: float, approach: float = 0.10, steps: int = 20) -> Iterator[np.ndarray]:
    """Top-down pick: above, down to pos_fn() (read again just before descending), close, up to z = lift_to.
    `steps` sets the pace of the approach; the descent and the lift take 60% of it."""
    yield from arm.move(pos_fn() + [0, 0, approach], rot, OPEN, steps=steps)
    yield from arm.move(pos_fn(), steps=round(0.6 * steps))
    yield from arm.grasp()
    yield from arm.move([arm.pos[0], arm.pos[1], lift_to], steps=round(0.6 * steps))


def place(arm: Arm, xy, z: float, carry_z: float, steps: int = 30) -> Iterator[np.ndarray]:
    """Carry to above xy at carry_z, lower to z, let go and rise back to carry_z (clear of the bin walls)."""
    yield from arm.move([xy[0], xy[1], carry_z], steps=steps)
    yield from arm.settle()
    yield from arm.move([xy[0], xy[1], z], steps=round(0.5 * steps))
    yield from arm.release()
    yield from arm.move([xy[0], xy[1], carry_z], steps=round(0.4 * steps))


def checked_grasp(env, arm: Arm, robot: int, obj, approach_pos_fn, tries: int = 3) -> Iterator[np.ndarray]:
    """Descend to approach_pos_fn(), close, and check (closed loop, from the simulator's contacts) that both finger
    pads touch `obj`; if not, open, rise 5 cm and try again from the object's pose at that moment, as an operator
    who sees a bad grip would. After `tries` misses the plan goes on and the episode fails on its own."""
    gripper = env.robots[robot].gripper["right"]
    for _ in range(tries):
        yield from arm.move(approach_pos_fn(), steps=15)
        yield from arm.settle()
        yield from arm.grasp()
        if env._check_grasp(gripper, obj):
            return
        yield from arm.release(8)
        yield from arm.move(arm.pos + [0, 0, 0.05], steps=8, pause=False)


def expert_transport(env, arms: List[Arm]) -> Iterator[np.ndarray]:
    """robot0 (y < 0) lifts the lid off the start bin and hands the hammer over the gap to robot1 (y > 0), which
    first moves the trash cube from the target bin to the trash bin and finally lowers the hammer into the target
    bin. The two arms work in parallel wherever the task allows it: robot0 takes the lid off, picks the hammer and
    brings it to the handover point while robot1 clears the trash; robot1 starts carrying the hammer away as soon as
    robot0's fingers are open and clear. The proficient plan takes about 490 (451-596 in the 200-demo ph file) of the
    700 steps an evaluation episode is allowed (docs/robomimic_data.md has the measured lengths)."""
    a0, a1 = arms
    tr = env.transport
    sim = env.sim
    bins = {n: sim.data.body_xpos[sim.model.body_name2id(tr.objects[n].root_body)].copy()
            for n in ("start_bin", "target_bin", "trash_bin")}
    carry = 1.05  # above the bin walls (top at z = 0.95) with the lid or the cube in the hand
    handle_rot = sim.data.geom_xmat[tr.lid_handle_geom_ids[0]].reshape(3, 3)
    lid_rot = down(grip_yaw(a0, np.arctan2(handle_rot[1, 0], handle_rot[0, 0])))
    lid_aside = [-0.20, bins["start_bin"][1]]  # empty table next to the start bin
    handover = np.array([0.0, -0.02, 1.10])  # where robot0 holds the hammer's centre, over the gap between tables
    pay = tr.payload_body_id
    hammer = tr.objects["payload"]

    def hammer_axis():  # the handle is the body's z axis; the head is at its +z end
        return sim.data.body_xmat[pay].reshape(3, 3)[:, 2].copy()

    def robot0_plan():
        """Lid off and aside, then the hammer by the handle at its centre of mass (5 cm from the head: held
        anywhere else the heavy head tips it in the fingers), turned so that the handle's free end points at robot1
        (+y), to the handover point over the gap."""
        yield from pick(env, a0, lambda: tr.lid_handle_pos - [0, 0, 0.005], lid_rot, carry)
        yield from place(a0, lid_aside, 0.86, carry)
        grasp0 = lambda: sim.data.xipos[pay].copy()  # noqa: E731  (the body's centre of mass, world frame)
        axis = hammer_axis()
        rot0 = down(grip_yaw(a0, np.arctan2(axis[1], axis[0]) + np.pi / 2))
        yield from a0.move(grasp0() + [0, 0, 0.15], rot0, OPEN, steps=30)  # 15 cm up: clear of the bin's walls
        yield from checked_grasp(env, a0, 0, hammer, grasp0)
        yield from a0.move([a0.pos[0], a0.pos[1], 1.10], steps=18)
        axis = hammer_axis()
        turn = wrap(np.pi / 2 - np.arctan2(-axis[1], -axis[0]))  # -axis (towards the handle's end) -> +y
        offset = rot_z(turn) @ (sim.data.body_xpos[pay] - a0.eef()[0])
        yield from a0.move(handover - offset, rot_z(turn) @ a0.rot, steps=50)
        yield from a0.settle()

    base1 = sim.data.body_xpos[sim.model.body_name2id(env.robots[1].robot_model.root_body)].copy()

    def trash_rot():
        """The trash cube lies low and close to robot1's base (about 0.4 m out, 8 cm below it), where a straight
        top-down hand needs more of robot1's wrist (Panda joint 6) than its 3.75 rad limit. On the limit the
        controller turns the other joints instead, the hand stops short of the cube, and the arm can stay twisted
        for the rest of the episode (docs/robomimic_data.md). So the fingers close across the pair of faces nearest
        the direction tangential to the base, and the hand tilts 15 degrees about that closing axis, fingertips
        towards the base: the finger pads stay parallel to the faces, and the wrist stays off its limit."""
        inwards = (base1 - sim.data.body_xpos[tr.trash_body_id])[:2]
        tangential = np.arctan2(inwards[1], inwards[0]) + np.pi / 2
        rot = down(grip_yaw(a1, nearest_yaw(body_yaw(env, tr.trash_body_id), np.pi / 2, tangential)))
        return tip_towards(rot, inwards, 15)

    def robot1_plan():
        """Trash cube into the trash bin (picked again from where it lies if it missed), then wait 25 cm clear of
        the handover point (it would block robot0)."""
        for _ in range(2):
            yield from pick(env, a1, lambda: sim.data.body_xpos[tr.trash_body_id].copy(), trash_rot(), carry)
            yield from place(a1, bins["trash_bin"][:2], 0.90, carry)
            if tr.trash_in_trash_bin:
                break
        yield from a1.move(handover + [0, 0.25, 0.12], down(a1.yaw0), steps=30)

    # 1. Both arms at once.
    yield from in_parallel(arms, robot0_plan(), robot1_plan())
    # 2. robot1 grasps the handle 3 cm from its free end and checks its grip before robot0 lets go.
    axis = hammer_axis()
    grasp1 = lambda: sim.data.body_xpos[pay] - 0.07 * hammer_axis()  # noqa: E731
    rot1 = down(grip_yaw(a1, np.arctan2(axis[1], axis[0]) + np.pi / 2))
    yield from in_parallel(arms, None, chain(a1.move(grasp1() + [0, 0, 0.06], rot1, OPEN, steps=25),
                                             checked_grasp(env, a1, 1, hammer, grasp1)))
    # 3. robot0 opens and rises out of the way; then robot1 lifts the hammer high while robot0 backs off. Held near
    # one end, the hammer hangs from the fingers or stays nearly level, its head away from robot1. Level, the 23 cm
    # hammer spans most of the 29 cm bin, and on the way down its head caught the far wall; so on the way over the bin
    # robot1 turns its hand 45 degrees about the closing axis, fingertips towards its base, which dips the head.
    yield from in_parallel(arms, chain(a0.release(12), a0.move(a0.pos + [0, 0, 0.06], steps=10, pause=False)))
    high = 1.30  # the hammer's lowest point clears the bin walls
    target = bins["target_bin"]
    offset = sim.data.body_xpos[pay] - a1.eef()[0]
    head_down = tip_towards(a1.rot, (base1 - a1.pos)[:2], 45)
    yield from in_parallel(arms, a0.move(a0.pos + [0, -0.12, 0], steps=12),
                           chain(a1.move([a1.pos[0], a1.pos[1], high], steps=25),
                                 a1.move([target[0] - offset[0], target[1] - offset[1], high], head_down, steps=35),
                                 a1.settle(max_steps=15), a1.wait_still(pay)))
    # 4. robot1 re-centres the hammer over the bin from its measured position (closed loop, as for the square nut),
    # lowers it until its lowest point touches the bin floor, and lets go.
    for _ in range(3):
        error = target[:2] - sim.data.body_xpos[pay][:2]
        if np.abs(error).max() < 0.006:
            break
        yield from in_parallel(arms, None, chain(a1.move(a1.pos + [error[0], error[1], 0], steps=10, pause=False),
                                                 a1.settle(max_steps=15), a1.wait_still(pay)))
    base = tr.target_bin_base_geom_ids[0]
    floor = sim.data.geom_xpos[base][2] + sim.model.geom_size[base][2]
    drop = lowest_point(sim, pay) - (floor - 0.01)
    yield from in_parallel(arms, None, chain(a1.move(a1.pos - [0, 0, drop], steps=25), a1.release(),
                                             a1.move(a1.pos + [0, 0, 0.10], steps=10)))
    yield from in_parallel(arms, a0.hold(5), a1.hold(5))


def stand_up_rotation(arm: Arm, axis_now: np.ndarray, approach_to: float) -> np.ndarray:
    """Hand orientation that turns a held object's `axis_now` (perpendicular to the closing axis) to point straight
    up: a 90-degree turn about the fingers' closing axis, then a turn about world z that points the hand (its
    approach axis, horizontal by then) along the world direction `approach_to` (radians)."""
    c = arm.rot[:, 0] / np.linalg.norm(arm.rot[:, 0])  # closing axis: the grip site's x
    up = np.array([0.0, 0.0, 1.0])
    theta = np.arctan2(np.dot(np.cross(axis_now, up), c), np.dot(axis_now, up))
    turn = Rotation.from_rotvec(c * theta).as_matrix()
    approach = turn @ arm.rot[:, 2]
    return rot_z(approach_to - np.arctan2(approach[1], approach[0])) @ turn @ arm.rot


def centre_on(arm: Arm, point_fn, target_xy, tol: float, tries: int, steps: int = 10) -> Iterator[np.ndarray]:
    """Closed loop: move the hand by the xy error between point_fn() (a point of the held object) and target_xy
    until it is below tol metres or the tries run out."""
    for _ in range(tries):
        yield from arm.settle(tol=0.001, max_steps=15)
        error = np.asarray(target_xy)[:2] - point_fn()[:2]
        if np.abs(error).max() < tol:
            return
        yield from arm.move(arm.pos + [error[0], error[1], 0], steps=steps, pause=False)


def expert_tool_hang(env, arms: List[Arm]) -> Iterator[np.ndarray]:
    """1. The frame (an L-shaped rod lying on the table) is grasped top-down at its grip, stood upright by a
    90-degree turn of the wrist (the hand ends up horizontal, pointing along -y), centred over the stand's mount
    from the measured tip position and pushed down into it (about 2 mm of clearance on each side).
    2. The tool is grasped top-down at its grip and held flat with its big hole around the hook's upturned tip, at
    the free end of the frame's top bar; then the hand swings the handle down through 90 degrees about the
    horizontal axis across the bar while the hole slides 1.5 cm along the bar, so that the bar ends up through the
    hole; the hand lets go and backs away. The end of the bar, with its upturned tip, is taller (2.0 cm) than the
    hole (1.96 cm across its flats): the hole cannot be slid straight on, it must go over the tip and swing."""
    arm = arms[0]
    sim = env.sim
    frame = env.obj_body_id["frame"]
    frame_grip = sim.model.geom_name2id("frame_grip_frame")
    tip = env.obj_site_id["frame_tip_site"]
    hole = env.obj_site_id["tool_hole1_center"]
    tool_grip = sim.model.body_name2id("tool_grip_main")
    walls = [sim.model.geom_name2id(f"stand_wall{i}") for i in range(4)]
    mount = np.mean([sim.data.geom_xpos[w] for w in walls], axis=0)  # centre of the square tube the rod goes in
    base_top = sim.data.geom_xpos[sim.model.geom_name2id("stand_base")][2] + 0.005

    # 1. The frame.
    rod = sim.data.body_xmat[frame].reshape(3, 3)[:, 2].copy()  # the frame's long rod, tip at its -z end
    closing = np.cross([0, 0, 1], rod)
    rot = down(grip_yaw(arm, np.arctan2(closing[1], closing[0])))
    grip = lambda: sim.data.geom_xpos[frame_grip].copy()  # noqa: E731
    yield from arm.move(grip() + [0, 0, 0.10], rot, OPEN, steps=25)
    yield from arm.move(grip() + [0, 0, -0.002], steps=15)
    yield from arm.grasp()
    yield from arm.move(arm.pos + [0, 0, 0.37], steps=30)  # stood up, the tip (19 cm below) clears the stand
    up = stand_up_rotation(arm, sim.data.body_xmat[frame].reshape(3, 3)[:, 2].copy(), -np.pi / 2)
    yield from arm.move(arm.pos, up, steps=50)
    tip_pos = lambda: sim.data.site_xpos[tip].copy()  # noqa: E731
    yield from centre_on(arm, tip_pos, mount, 0.002, 5, steps=12)
    yield from arm.move(arm.pos + [0, 0, mount[2] + 0.075 + 0.015 - tip_pos()[2]], steps=12)  # tip 1.5 cm above
    yield from centre_on(arm, tip_pos, mount, 0.001, 5, steps=8)
    yield from arm.move(arm.pos + [0, 0, base_top + 0.005 - tip_pos()[2]], steps=25)  # down to the stand's floor
    yield from arm.release()
    yield from arm.move(arm.pos - 0.08 * arm.rot[:, 2], steps=12)  # straight back, out of the way of the frame

    # 2. The tool.
    hang = sim.data.site_xpos[env.obj_site_id["frame_hang_site"]].copy()
    corner = sim.data.site_xpos[env.obj_site_id["frame_intersection_site"]].copy()
    bar = hang - corner
    bar[2] = 0
    bar /= np.linalg.norm(bar)  # along the top bar, towards its free end
    hook_tip = sim.data.geom_xpos[sim.model.geom_name2id("frame_hook_frame")].copy()
    bar_geom = sim.model.geom_name2id("frame_horizontal_frame")
    bar_top = sim.data.geom_xpos[bar_geom][2] + sim.model.geom_size[bar_geom][2]
    hole_pos = lambda: sim.data.site_xpos[hole].copy()  # noqa: E731
    tool_grip_pos = lambda: sim.data.xpos[tool_grip].copy()  # noqa: E731
    handle = hole_pos() - tool_grip_pos()
    rot = down(grip_yaw(arm, np.arctan2(handle[1], handle[0]) + np.pi / 2))  # close across the handle
    yield from arm.move(arm.pos + [-0.05, 0, 0.15], down(arm.yaw0), steps=25)
    yield from arm.move(np.r_[tool_grip_pos()[:2], 1.15], rot, steps=25)
    yield from arm.move(tool_grip_pos() + [0, 0, 0.06], steps=15)
    yield from arm.settle(max_steps=10)
    yield from arm.move(tool_grip_pos() + [0, 0, -0.002], steps=12)
    yield from arm.settle(max_steps=10)
    yield from arm.grasp()
    yield from arm.move(arm.pos + [0, 0, 0.30], steps=20)
    # Flat, the handle pointing along the bar away from the frame, the hole over the hook's tip.
    to_hole = hole_pos() - arm.eef()[0]
    turn = rot_z(np.arctan2(-bar[1], -bar[0]) - np.arctan2(to_hole[1], to_hole[0]))
    offset = turn @ to_hole
    yield from arm.move(np.r_[hook_tip[:2] - offset[:2], 1.12], turn @ arm.rot, steps=30)
    yield from centre_on(arm, hole_pos, hook_tip, 0.002, 4)
    yield from arm.move(arm.pos + [0, 0, bar_top + 0.0045 - hole_pos()[2]], steps=18)  # resting on the bar's top
    # The swing: the tool turns about the horizontal axis across the bar, the hole moving 1.5 cm along the bar
    # towards the frame and 1.2 cm down.
    across = np.cross(bar, [0, 0, -1.0])
    across /= np.linalg.norm(across)
    hole0, pos0, rot0 = hole_pos(), arm.pos.copy(), arm.rot.copy()
    hole1 = hole0 - 0.015 * bar - [0, 0, 0.012]
    n = max(1, round(45 * arm.speed))
    for i in range(1, n + 1):
        s = i / n
        s = 3 * s ** 2 - 2 * s ** 3
        swing = Rotation.from_rotvec(across * s * np.pi / 2).as_matrix()
        arm.pos = hole0 + s * (hole1 - hole0) + swing @ (pos0 - hole0)
        arm.rot = swing @ rot0
        yield arm.action()
    yield from arm.hold(5)
    yield from arm.release()
    yield from arm.move(arm.pos - 0.08 * arm.rot[:, 2], steps=10)
    yield from arm.hold(10)


def lowest_point(sim, body: int) -> float:
    """World z of the lowest point of a body's collision geoms (boxes exactly, other shapes by their bounding
    sphere)."""
    m, d = sim.model, sim.data
    low = np.inf
    for gid in np.flatnonzero((m.geom_bodyid == body) & (m.geom_contype > 0)):
        if m.geom_type[gid] == 6:  # box: its eight corners
            corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * m.geom_size[gid]
            low = min(low, float((d.geom_xpos[gid][2] + corners @ d.geom_xmat[gid].reshape(3, 3)[2]).min()))
        else:
            low = min(low, float(d.geom_xpos[gid][2] - m.geom_rbound[gid]))
    return low


# Tasks accepted on the command line that have no scripted expert (yet), with the reason.
NO_EXPERT: Dict[str, str] = {}


@dataclass
class Task:
    env_name: str
    expert: Callable
    max_steps: int  # episode cap (at 20 Hz): an episode not solved by then is a failed attempt
    robots: object = "Panda"
    extra_kwargs: Dict = field(default_factory=dict)
    # How much of an mh operator's extra slowness (speed - 1, the speed jitter) and hesitation (the chances of a
    # pause and of a regrasp) applies on this task, and how much of its hand noise; 1 for the short tasks.
    # Transport's proficient plan already takes ~490 of the 700 steps an evaluation allows, and its mid-air handover
    # has millimetres to spare, so its operators differ in pace and hesitation by a quarter as much, in noise by half.
    # (A fifth as much in pace was tried and kept no more demos on new states; docs/robomimic_data.md.)
    mh_pace: float = 1.0
    mh_noise: float = 1.0


TASKS: Dict[str, Task] = {
    "lift": Task("Lift", expert_lift, 400),
    "can": Task("PickPlaceCan", expert_can, 600),
    "square": Task("NutAssemblySquare", expert_square, 700),
    "tool_hang": Task("ToolHang", expert_tool_hang, 700),
    "transport": Task("TwoArmTransport", expert_transport, 700, robots=["Panda", "Panda"], mh_pace=0.25,
                      mh_noise=0.5),
}


# ----------------------------------------------------------------------------------------------------------------
# Environment


def absolute_controller(robot: str = "Panda") -> dict:
    from robosuite.controllers import load_composite_controller_config

    cfg = load_composite_controller_config(controller="BASIC", robot=robot)
    for part in ("right", "left"):
        if part in cfg["body_parts"]:
            cfg["body_parts"][part]["input_type"] = "absolute"
            # The default "base" frame would misplace world-frame targets.
            cfg["body_parts"][part]["input_ref_frame"] = "world"
    return cfg


def env_kwargs_for(task: Task) -> dict:
    return dict(robots=task.robots, controller_configs=absolute_controller(), has_renderer=False,
                has_offscreen_renderer=False, use_camera_obs=False, use_object_obs=True, reward_shaping=False,
                control_freq=20, ignore_done=True, **task.extra_kwargs)


def make_env(env_name: str, env_kwargs: dict, seed: Optional[int] = None):
    import robosuite

    return robosuite.make(env_name, **env_kwargs, **({} if seed is None else {"seed": seed}))


def obs_keys(env) -> List[str]:
    keys = ["object"]
    for i in range(len(env.robots)):
        keys += [f"robot{i}_eef_pos", f"robot{i}_eef_quat", f"robot{i}_gripper_qpos", f"robot{i}_joint_pos",
                 f"robot{i}_joint_vel", f"robot{i}_gripper_qvel"]
    return keys


REQUIRED_OBS = ("object", "eef_pos", "eef_quat", "gripper_qpos")


def low_dim(obs: dict, keys: List[str]) -> Dict[str, np.ndarray]:
    return {k: np.array(obs["object-state" if k == "object" else k], dtype=np.float64) for k in keys}


def delta_action(env, robot: int, a: np.ndarray) -> np.ndarray:
    """Absolute world-frame command -> OSC_POSE delta action in the robot's base frame (see module docstring).
    The sim must be forwarded to the current state first, as robosuite's controller is."""
    site = env.robots[robot].eef_site_id["right"]
    p = env.sim.data.site_xpos[site]
    r = env.sim.data.site_xmat[site].reshape(3, 3)
    base = env.sim.data.body_xmat[env.sim.model.body_name2id(env.robots[robot].robot_model.root_body)]
    base = base.reshape(3, 3)
    dpos = base.T @ (a[:3] - p) / DELTA_POS_SCALE
    # the turn from the achieved to the target orientation, as a rotation vector in the base frame
    drot = base.T @ Rotation.from_matrix(Rotation.from_rotvec(a[3:6]).as_matrix() @ r.T).as_rotvec() / DELTA_ROT_SCALE
    return np.concatenate([np.clip(dpos, -1, 1), np.clip(drot, -1, 1), a[6:7]])


# ----------------------------------------------------------------------------------------------------------------
# One episode


def rollout(env, task: Task, op: Operator, rng: np.random.Generator,
            failures: Optional[list] = None) -> Optional[dict]:
    """Run the expert once; return the recorded episode if it ends in success, else None (and append to `failures`
    how the attempt failed: the steps it took, and whether it ran out of steps or its plan ended unsolved)."""
    obs = env.reset()
    keys = obs_keys(env)
    speed = (1 + (op.speed - 1) * task.mh_pace) * (1 + rng.uniform(-1, 1) * op.speed_jitter * task.mh_pace)
    op = replace(op, pause_prob=op.pause_prob * task.mh_pace, regrasp_prob=op.regrasp_prob * task.mh_pace,
                 noise_pos=op.noise_pos * task.mh_noise, noise_rot=op.noise_rot * task.mh_noise)
    arms = [Arm(env, i, op, rng, speed) for i in range(len(env.robots))]
    plan = task.expert(env, arms)
    ep = dict(states=[], actions_abs=[], actions=[], rewards=[], dones=[], obs=[], next_obs=[])
    noise = np.zeros((len(arms), 6))
    sigma = np.array([op.noise_pos] * 3 + [op.noise_rot] * 3)  # stationary std of the AR(1) noise below
    solved, plan_ended = 0, False
    for _ in range(task.max_steps):
        a = next(plan, None)
        if a is None:
            plan_ended = True
            break
        # Correlated (AR(1)) noise drifts like a hand would instead of jittering every step.
        noise = 0.8 * noise + 0.6 * rng.normal(size=noise.shape) * sigma
        a = np.array(a, dtype=np.float64).reshape(len(arms), 7)
        for i in range(len(arms)):
            a[i, :3] += noise[i, :3]
            a[i, 3:6] = (Rotation.from_rotvec(noise[i, 3:]) * Rotation.from_rotvec(a[i, 3:6])).as_rotvec()
        # After env.step, MuJoCo's site poses still describe the state before the last physics step; robosuite's
        # controller sees fresh ones (env.step runs sim.forward before it sets the goal), and so must delta_action.
        env.sim.forward()
        ep["states"].append(env.sim.get_state().flatten())
        ep["obs"].append(low_dim(obs, keys))
        ep["actions_abs"].append(a.reshape(-1))
        ep["actions"].append(np.concatenate([delta_action(env, i, a[i]) for i in range(len(arms))]))
        obs, reward, _, _ = env.step(a.reshape(-1))
        ep["next_obs"].append(low_dim(obs, keys))
        ep["rewards"].append(reward)
        solved = solved + 1 if env._check_success() else 0
        ep["dones"].append(int(solved >= SUCCESS_HOLD))
        if solved >= SUCCESS_HOLD:
            break
    if solved == 0:  # only episodes that end solved are kept
        if failures is not None:
            failures.append({"operator": op.name, "steps": len(ep["actions"]), "ran_out_of_steps": not plan_ended})
        return None
    ep["dones"][-1] = 1
    ep["model_file"] = env.sim.model.get_xml()
    return ep


# ----------------------------------------------------------------------------------------------------------------
# Writing


def split_masks(names: List[str], rng: np.random.Generator) -> Dict[str, List[str]]:
    """90/10 train/valid split (at least one valid demo when there are two or more)."""
    n_valid = max(1, round(0.1 * len(names))) if len(names) >= 2 else 0
    perm = rng.permutation(len(names))
    valid = sorted((names[i] for i in perm[:n_valid]), key=lambda s: int(s.split("_")[1]))
    return {"train": [n for n in names if n not in valid], "valid": valid}


def write_demo(group: h5py.Group, ep: dict):
    T = len(ep["actions"])
    group.attrs["num_samples"] = T
    group.attrs["model_file"] = ep["model_file"]
    group.create_dataset("states", data=np.array(ep["states"]))  # (T, S)
    group.create_dataset("actions", data=np.array(ep["actions"]))  # (T, 7 per arm) delta OSC
    group.create_dataset("actions_abs", data=np.array(ep["actions_abs"]))  # (T, 7 per arm) absolute world
    group.create_dataset("rewards", data=np.array(ep["rewards"], dtype=np.float64))  # (T,)
    group.create_dataset("dones", data=np.array(ep["dones"], dtype=np.int64))  # (T,)
    for which in ("obs", "next_obs"):
        for k in ep[which][0]:
            group.create_dataset(f"{which}/{k}", data=np.stack([o[k] for o in ep[which]]))  # (T, D)


def generate(args: Args):
    if args.task in NO_EXPERT:
        raise DatasetError(f"no scripted expert for task '{args.task}': {NO_EXPERT[args.task]}")
    task = TASKS[args.task]
    out = Path(args.out) if args.out else REPO / "data" / "robomimic" / args.task / args.quality / "low_dim_v15.hdf5"
    out.parent.mkdir(parents=True, exist_ok=True)
    max_attempts = args.max_attempts or 3 * args.num_demos + 10
    np.random.seed(args.seed)  # in case anything draws from the global numpy rng (placement uses the env's rng)
    rng = np.random.default_rng(args.seed + 1)  # operator noise, pauses, regrasps, the train/valid split
    kwargs = env_kwargs_for(task)
    env = make_env(task.env_name, kwargs, seed=args.seed)
    classes = list(OPERATORS) if args.quality == "mh" else [None]

    from tqdm import tqdm

    start = time.time()
    tmp = out.with_suffix(".hdf5.tmp")  # renamed on completion, so a crash never leaves a half file at `out`
    names, op_of, total, attempts, failures = [], {}, 0, 0, []
    with h5py.File(tmp, "w") as f, tqdm(total=args.num_demos, desc=f"{args.task}-{args.quality}") as bar:
        data = f.create_group("data")
        while len(names) < args.num_demos and attempts < max_attempts:
            cls = classes[len(names) % len(classes)]  # round-robin keeps the classes balanced among kept demos
            attempts += 1
            ep = rollout(env, task, OPERATORS[cls] if cls else PROFICIENT, rng, failures)
            if ep is None:
                failures[-1]["attempt"] = attempts
                continue
            name = f"demo_{len(names)}"
            write_demo(data.create_group(name), ep)
            names.append(name)
            op_of[name] = cls
            total += len(ep["actions"])
            bar.update(1)
            bar.set_postfix(success=f"{len(names) / attempts:.2f}")
        elapsed = time.time() - start
        env_args = {"env_name": task.env_name, "type": 1, "env_version": "1.5.2", "env_kwargs": kwargs}
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["total"] = total
        data.attrs["attempts"] = attempts
        data.attrs["expert_success_rate"] = len(names) / max(attempts, 1)
        data.attrs["failed_attempts"] = json.dumps(failures)
        data.attrs["generation_seconds"] = elapsed
        data.attrs["seed"] = args.seed
        data.attrs["quality"] = args.quality
        masks = split_masks(names, rng)
        if args.quality == "mh":
            for cls in OPERATORS:
                members = [n for n in names if op_of[n] == cls]
                masks[cls] = members
                masks[f"{cls}_train"] = [n for n in members if n in masks["train"]]
                masks[f"{cls}_valid"] = [n for n in members if n in masks["valid"]]
        for k, v in masks.items():
            f.create_dataset(f"mask/{k}", data=np.array(v, dtype="S"))
    summary = (f"kept {len(names)} / {attempts} attempts: expert success rate {len(names) / max(attempts, 1):.3f}, "
               f"{total} samples, {elapsed:.1f} s")
    for fail in failures:  # what blocked the expert, per failed attempt
        print(f"failed attempt {fail['attempt']} ({fail['operator']} operator): "
              + ("ran out of steps" if fail["ran_out_of_steps"] else "the plan ended unsolved")
              + f" after {fail['steps']} steps")
    if len(names) < args.num_demos:
        # A short dataset never lands where the training scripts look for data: it is kept beside it, named so.
        partial = out.with_suffix(".partial.hdf5")
        os.replace(tmp, partial)
        print(f"{summary} -> {partial}")
        print(f"error: only {len(names)} of {args.num_demos} demos succeeded within {attempts} attempts; the "
              f"{len(names)} kept are in {partial}, not in {out}", file=sys.stderr)
        sys.exit(1)
    os.replace(tmp, out)
    print(f"{summary} -> {out}")


# ----------------------------------------------------------------------------------------------------------------
# Validation


def require(node, key: str, where: str):
    if key not in node:
        raise DatasetError(f"missing key '{where}/{key}'" if where else f"missing key '{key}'")
    return node[key]


def require_attr(node, key: str, where: str):
    if key not in node.attrs:
        raise DatasetError(f"missing attribute '{key}' on '{where}'")
    return node.attrs[key]


def check_structure(f: h5py.File) -> tuple:
    """Raise DatasetError on the first missing key or inconsistent shape; return (env_args, demo names)."""
    data = require(f, "data", "")
    try:
        env_args = json.loads(require_attr(data, "env_args", "data"))
    except json.JSONDecodeError as e:
        raise DatasetError(f"attribute 'env_args' on 'data' is not JSON ({e})")
    for k in ("env_name", "type", "env_kwargs"):
        if k not in env_args:
            raise DatasetError(f"missing key '{k}' in data.attrs['env_args']")
    require_attr(data, "total", "data")
    demos = sorted((k for k in data if k.startswith("demo_")), key=lambda s: int(s.split("_")[1]))
    if not demos:
        raise DatasetError("no 'data/demo_<i>' groups")
    n_robots = len(env_args["env_kwargs"]["robots"]) if isinstance(env_args["env_kwargs"]["robots"], list) else 1
    for name in demos:
        g, where = data[name], f"data/{name}"
        T = int(require_attr(g, "num_samples", where))
        require_attr(g, "model_file", where)
        for key, width in (("states", None), ("actions", 7 * n_robots), ("actions_abs", 7 * n_robots),
                           ("rewards", 0), ("dones", 0)):
            ds = require(g, key, where)
            if ds.shape[0] != T or (width == 0 and ds.ndim != 1) or (width and ds.shape[1:] != (width,)):
                raise DatasetError(f"'{where}/{key}' has shape {ds.shape}, expected {T} rows"
                                   + (f" of {width}" if width else ""))
        for which in ("obs", "next_obs"):
            grp = require(g, which, where)
            keys = ["object"] + [f"robot{i}_{k}" for i in range(n_robots) for k in REQUIRED_OBS[1:]]
            for key in keys:
                if require(grp, key, f"{where}/{which}").shape[0] != T:
                    raise DatasetError(f"'{where}/{which}/{key}' does not have {T} rows")
    mask = require(f, "mask", "")
    for key in ("train", "valid"):
        require(mask, key, "mask")
    return env_args, demos


def validate(path: str):
    if not Path(path).is_file():
        raise DatasetError(f"no such file: {path}")
    with h5py.File(path, "r") as f:
        env_args, demos = check_structure(f)
        env = make_env(env_args["env_name"], env_args["env_kwargs"])
        ok, worst, worst_qpos = 0, 0.0, 0.0
        for name in demos:
            g = f["data"][name]
            states, actions = g["states"][()], g["actions_abs"][()]
            env.reset()
            env.reset_from_xml_string(g.attrs["model_file"])
            env.sim.reset()
            env.sim.set_state_from_flattened(states[0])
            env.sim.forward()
            # OSC's nullspace target is the joint configuration at reset, which is not part of the sim state.
            for robot in env.robots:
                for arm in robot.arms:
                    ctrl = robot.part_controllers[arm]
                    ctrl.update_initial_joints(env.sim.data.qpos[ctrl.qpos_index])
            # Deviation of the full flattened state (time, qpos, qvel) and of qpos alone: velocities jump at
            # contacts, where MuJoCo's solver warm start (not part of the state) makes tiny differences grow.
            dev = dev_qpos = 0.0
            nq = env.sim.model.nq
            for t, a in enumerate(actions):
                env.step(a)
                if t + 1 < len(states):
                    diff = np.abs(env.sim.get_state().flatten() - states[t + 1])
                    dev, dev_qpos = max(dev, float(diff.max())), max(dev_qpos, float(diff[1:1 + nq].max()))
            success = bool(env._check_success())
            ok += success
            worst, worst_qpos = max(worst, dev), max(worst_qpos, dev_qpos)
            print(f"{name}: {len(actions)} steps, replay success {success}, "
                  f"max state deviation {dev:.2e} (qpos {dev_qpos:.2e})")
    print(f"replay success rate {ok / len(demos):.3f} ({ok}/{len(demos)}), "
          f"max state deviation {worst:.2e} (qpos {worst_qpos:.2e})")
    if ok < len(demos):
        raise DatasetError(f"{len(demos) - ok} of {len(demos)} demos no longer succeed when replayed: {path} does "
                           f"not match this robosuite/MuJoCo, or it is damaged")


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
