"""Hash a dataset the way runs recorded it before they kept only its path and size (eval.json's `dataset`).

`sha256` is the SHA-256 of the file's bytes; for a folder, such as Push-T's zarr store, of every file's relative
path (posix), a NUL byte and its bytes, in sorted order. With --content SCRIPT it adds `content_sha256`, the hash of
the arrays that script trains on (for each of observations, actions, episode ends and the training episodes: its
numpy dtype string, a space, its shape, a NUL byte, its bytes), read with the script's own loader and its data flags
(--flags). It follows the demos, not the file: two writes of the same demos hash the same (an HDF5 file stores its
creation times), another selection of episodes or observation keys does not.

    python benchmarks/dataset_hash.py data/pusht/pusht_cchi_v7_replay.zarr
    python benchmarks/dataset_hash.py data/pusht/pusht_cchi_v7_replay.zarr --content dit1dlnet_pusht.py
    python benchmarks/dataset_hash.py data/robomimic/lift/ph/low_dim_v15.hdf5 --content dit1dlnet_robomimic.py \\
        --flags="--env-id lift-ph"
"""
import hashlib
import importlib.util
import json
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import tyro

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    path: tyro.conf.Positional[str]
    """a dataset file, or a folder (a zarr store)"""
    content: Optional[str] = None
    """also hash the arrays this script (e.g. dit1dlnet_pusht.py) loads from the dataset"""
    flags: str = ""
    """the script's data flags, as one string: --flags="--env-id lift-ph --max-train-episodes 100\""""


def file_sha256(path: str) -> str:
    """SHA-256 of a file's bytes, or of a folder's files: each one's relative posix path, NUL, bytes, sorted."""
    root = Path(path)
    files = sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else [root]
    digest = hashlib.sha256()
    for file in files:
        if root.is_dir():
            digest.update(file.relative_to(root).as_posix().encode() + b"\0")
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def content_sha256(arrays) -> str:
    """SHA-256 of arrays: each one's dtype string, a space, its shape, a NUL byte and its C-order bytes, in order."""
    digest = hashlib.sha256()
    for a in map(np.ascontiguousarray, arrays):
        digest.update(f"{a.dtype.str} {a.shape}\0".encode() + a.tobytes())
    return digest.hexdigest()


def training_arrays(script_name: str, path: str, flags: list) -> list:
    """[observations, actions, episode ends, training episodes] as `script_name` trains on them from `path`."""
    spec = importlib.util.spec_from_file_location(Path(script_name).stem, REPO / script_name)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    args = tyro.cli(script.Args, args=["--dataset-path", path, *flags])
    try:
        data = script.load_dataset(args)
    except script.UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2)
    episodes = script.select_episodes(data["episode_ends"], args.max_train_episodes, args.seed)
    return [data["obs"], data["action"], data["episode_ends"], episodes]


if __name__ == "__main__":
    args = tyro.cli(Args)
    if not Path(args.path).exists():
        print(f"error: {args.path} does not exist", file=sys.stderr)
        raise SystemExit(2)
    if args.content is not None and not (REPO / args.content).is_file():
        print(f"error: --content {args.content} is not a script of this repository", file=sys.stderr)
        raise SystemExit(2)
    report = {"path": str(Path(args.path).resolve()), "sha256": file_sha256(args.path)}
    if args.content is not None:
        report["content_sha256"] = content_sha256(training_arrays(args.content, args.path, shlex.split(args.flags)))
    print(json.dumps(report, indent=2))
