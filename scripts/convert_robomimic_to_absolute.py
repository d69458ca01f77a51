"""Add absolute end-effector actions to a robomimic low-dim HDF5 file, converted from its delta actions.

The absolute-action scripts (dit1dlnet_robomimic.py, diffusion_policy_unet_robomimic.py) learn `actions_abs`: per
demo (T, 7 per arm) [position 3, axis-angle 3, gripper 1], the world-frame grip-site pose the controller is sent to.
robomimic's official files hold only delta `actions`, recorded on robosuite's default controller. Diffusion Policy
converts them once, offline (its robomimic_abs_action script, RobomimicAbsoluteActionConverter), and so does this
tool, so that loading a dataset is only reading it.

That controller (OSC_POSE, input_type "delta", input_ref_frame "base") reads a delta d in the robot's base frame B,
relative to the achieved grip-site pose (p, R) of that step, clipped to [-1, 1] and scaled by its output_max (0.05 m,
0.5 rad). Its target is

    position  p + B (0.05 clip(d_pos))
    rotation  Rot(B 0.5 clip(d_rot)) R

so putting the simulator in each recorded state gives the absolute action; the gripper command is the same in both.
Each written actions_abs dataset, and `data`, carries the attribute actions_abs_source, so a run can tell converted
targets from recorded ones. Nothing is written until every demo has converted.

    python scripts/convert_robomimic_to_absolute.py data/robomimic/lift/ph/low_dim_v15.hdf5        # in place
    python scripts/convert_robomimic_to_absolute.py FILE --output converted.hdf5                    # FILE untouched
    python scripts/convert_robomimic_to_absolute.py FILE --overwrite                                # redo actions_abs
"""
import importlib.util
import json
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import h5py
import numpy as np
import tyro
from scipy.spatial.transform import Rotation
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
# robosuite OSC_POSE's default output_max, with which robomimic's datasets were recorded: a delta action of 1 moves
# the target by 5 cm, or turns it by 0.5 rad.
DELTA_POS_SCALE, DELTA_ROT_SCALE = 0.05, 0.5
ARM_DIM = 7  # per arm, in the delta and the absolute actions alike: [pos 3, axis-angle 3, gripper 1]
SOURCE = "converted from actions along states by scripts/convert_robomimic_to_absolute.py"


@dataclass
class Args:
    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="FILE")]
    """a robomimic low-dim HDF5 file with delta `actions` and `states` in every data/demo_<i>"""
    output: Annotated[Optional[str], tyro.conf.arg(metavar="PATH")] = None
    """write a converted copy here and leave FILE untouched (default: add actions_abs to FILE itself)"""
    overwrite: bool = False
    """replace the actions_abs that FILE already has"""


class UserError(Exception):
    """A problem with the input: reported as one 'error:' line and exit status 2."""


def make_env(env_args: dict):
    """The robosuite env of env_args, built as dit1dlnet_robomimic.py builds it. Its controller does not matter here:
    only the simulator states and the poses they give are read."""
    # Imported here rather than at the top: the script imports torch (seconds), which bad input should not wait for.
    spec = importlib.util.spec_from_file_location("dit1dlnet_robomimic", REPO / "dit1dlnet_robomimic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    env = module.make_env(env_args)
    env.reset()
    return env


def delta_to_absolute(env, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(T, S) recorded states and (T, 7R) delta actions -> (T, 7R) absolute world-frame actions, R = len(env.robots)."""
    steps, arms = len(actions), len(env.robots)
    pos, rot, base = np.zeros((steps, arms, 3)), np.zeros((steps, arms, 3, 3)), np.zeros((steps, arms, 3, 3))
    for t, state in enumerate(states):
        env.sim.set_state_from_flattened(state)
        env.sim.forward()  # the site and body poses of that state
        for r, robot in enumerate(env.robots):
            site = robot.eef_site_id["right"]
            pos[t, r] = env.sim.data.site_xpos[site]
            rot[t, r] = env.sim.data.site_xmat[site].reshape(3, 3)
            base[t, r] = env.sim.data.body_xmat[env.sim.model.body_name2id(robot.robot_model.root_body)].reshape(3, 3)
    delta = np.asarray(actions, dtype=np.float64).reshape(steps, arms, ARM_DIM)  # (T, R, 7)
    clipped = np.clip(delta[..., :6], -1, 1)  # the controller's input range, before scaling
    target_pos = pos + np.einsum("trij,trj->tri", base, clipped[..., :3] * DELTA_POS_SCALE)  # (T, R, 3)
    turn = Rotation.from_rotvec(np.einsum("trij,trj->tri", base, clipped[..., 3:] * DELTA_ROT_SCALE).reshape(-1, 3))
    target_rot = (turn * Rotation.from_matrix(rot.reshape(-1, 3, 3))).as_rotvec().reshape(steps, arms, 3)
    return np.concatenate([target_pos, target_rot, delta[..., 6:]], axis=-1).reshape(steps, arms * ARM_DIM)


def read_file(path: str, overwrite: bool) -> tuple:
    """The env_args and the demo names of a file, after checking that every demo has what the conversion reads."""
    if not os.path.isfile(path):
        raise UserError(f"{path} does not exist")
    if not h5py.is_hdf5(path):
        raise UserError(f"{path} is not an HDF5 file")
    with h5py.File(path, "r") as f:
        if "data" not in f or "env_args" not in f["data"].attrs:
            raise UserError(f"{path} has no 'env_args' attribute on 'data'; it is not a robomimic dataset")
        try:
            env_args = json.loads(f["data"].attrs["env_args"])
        except (TypeError, ValueError):
            raise UserError(f"{path}: the 'env_args' attribute on 'data' is not JSON")
        for key in ("env_name", "env_kwargs"):
            if not isinstance(env_args, dict) or key not in env_args:
                raise UserError(f"{path}: the 'env_args' attribute on 'data' has no '{key}'")
        names = sorted((k for k in f["data"] if re.fullmatch(r"demo_\d+", k)), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise UserError(f"{path} has no 'data/demo_<i>' groups")
        for name in names:
            group, where = f["data"][name], f"data/{name}"
            for key in ("actions", "states"):
                if not isinstance(group.get(key), h5py.Dataset):
                    raise UserError(f"{path} has no '{where}/{key}'; the conversion needs the delta actions and "
                                    f"the simulator states of every demo")
            if "actions_abs" in group and not overwrite:
                raise UserError(f"{path} already has '{where}/actions_abs'; pass --overwrite to replace it")
            actions, states = group["actions"].shape, group["states"].shape
            if len(actions) != 2 or actions[0] == 0 or actions[1] % ARM_DIM:
                raise UserError(f"{path}: '{where}/actions' has shape {actions}, expected (T, 7 per arm)")
            if len(states) != 2 or states[0] != actions[0]:
                raise UserError(f"{path}: '{where}/states' has shape {states}, expected ({actions[0]}, S), one "
                                f"simulator state per action")
    return env_args, names


def convert(path: str, env_args: dict, names: list) -> dict:
    """Every demo's actions_abs, by demo name."""
    try:
        env = make_env(env_args)
    except Exception as exc:  # an env_name or env_kwargs that this robosuite does not know
        raise UserError(f"{path}: robosuite cannot build '{env_args['env_name']}' from env_args ({first_line(exc)})")
    try:
        state_dim = len(env.sim.get_state().flatten())  # time, qpos, qvel
        converted = {}
        with h5py.File(path, "r") as f:
            for name in tqdm(names, desc="converting", unit="demo"):
                group, where = f["data"][name], f"data/{name}"
                if group["actions"].shape[1] != ARM_DIM * len(env.robots):
                    raise UserError(f"{path}: '{where}/actions' has shape {group['actions'].shape}, expected "
                                    f"(T, {ARM_DIM * len(env.robots)}) for the {len(env.robots)} arm(s) of "
                                    f"{env_args['env_name']}")
                # a longer state would be cut short silently by set_state_from_flattened
                if group["states"].shape[1] != state_dim:
                    raise UserError(f"{path}: '{where}/states' has {group['states'].shape[1]} columns, but "
                                    f"robosuite's {env_args['env_name']} has states of {state_dim}; they were "
                                    f"recorded with another model or robosuite version")
                try:
                    converted[name] = delta_to_absolute(env, group["states"][()], group["actions"][()])
                except Exception as exc:  # e.g. a state the simulator cannot take
                    raise UserError(f"{path}: converting '{where}/actions' failed in robosuite ({first_line(exc)})")
    finally:
        env.close()
    return converted


def first_line(exc: Exception) -> str:
    return f"{type(exc).__name__}: {str(exc).splitlines()[0]}" if str(exc) else type(exc).__name__


def write(path: str, converted: dict):
    with h5py.File(path, "r+") as f:
        for name, actions_abs in converted.items():
            group = f["data"][name]
            if "actions_abs" in group:  # --overwrite
                del group["actions_abs"]
            group.create_dataset("actions_abs", data=actions_abs)  # (T, 7R)
            group["actions_abs"].attrs["actions_abs_source"] = SOURCE
        f["data"].attrs["actions_abs_source"] = SOURCE


def main(args: Args):
    env_args, names = read_file(args.path, args.overwrite)
    if args.output is not None and not Path(args.output).resolve().parent.is_dir():
        raise UserError(f"--output {args.output}: the folder {Path(args.output).parent} does not exist")
    in_place = args.output is None or (Path(args.output).exists() and os.path.samefile(args.path, args.output))
    if in_place and not os.access(args.path, os.W_OK):
        raise UserError(f"{args.path} is not writable; pass --output to write a converted copy")
    converted = convert(args.path, env_args, names)
    if in_place:
        write(args.path, converted)
        target = args.path
    else:  # through a temporary file beside the output, so that an interrupted copy never poses as a converted file
        folder = Path(args.output).resolve().parent
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{Path(args.output).name}.", suffix=".tmp")
        os.close(fd)
        try:
            shutil.copy(args.path, tmp)  # with FILE's permission bits, not mkstemp's owner-only ones
            write(tmp, converted)
            os.replace(tmp, args.output)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        target = args.output
    print(f"wrote actions_abs of {len(converted)} demos ({sum(len(a) for a in converted.values())} steps) to {target}")


if __name__ == "__main__":
    try:
        main(tyro.cli(Args))
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
