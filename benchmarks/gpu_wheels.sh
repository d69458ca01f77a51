#!/usr/bin/env bash
# The wheels that benchmarks/gpu_check.py needs on an offline GPU node: CPython 3.12 on x86_64 Linux with torch, numpy,
# scipy, h5py, opencv-python-headless and the rest of docs/gpu.md's list already there, and no network. Everything
# sent with one job (the repository's files plus .whl/) must stay under 64 MiB, so three wheels are repacked here from
# their verified PyPI originals: pygame without its docs, examples and tests; robosuite with only the assets of the
# five robomimic tasks (Panda robots, their default grippers and mounts, the default arenas); gymnasium-robotics with
# only FrankaKitchen's assets. docs/gpu.md gives the steps and the measured sizes.
#
#   bash benchmarks/gpu_wheels.sh                          # download per benchmarks/gpu_wheels.txt into .whl/
#   bash benchmarks/gpu_wheels.sh --dry-run                # offline: the wheels, their sizes, and whether they fit
#   bash benchmarks/gpu_wheels.sh --groups "pusht kitchen" # another selection, e.g. for a second job
#   bash benchmarks/gpu_wheels.sh --refresh                # resolve the pins below on PyPI, rewrite the manifest
#
# Groups, in priority order: pusht (the three Push-T scripts, Table 4's model_size_latency.py and gpu_check.py itself),
# robomimic, kitchen. A group whose wheels would take the total over 64 MiB is skipped with a message. The default
# mode downloads each file of the manifest into a cache (GPU_WHEELS_CACHE, default ~/.cache/gpu_wheels), checks its
# size and sha256, repacks, and leaves in .whl/ exactly the selected wheels. PYTHON picks the interpreter (python3).
set -euo pipefail
cd "$(dirname "$0")/.."
exec "${PYTHON:-python3}" - "$@" <<'PY'
import argparse
import fnmatch
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import urllib.request
import zipfile
from pathlib import Path

MANIFEST = Path("benchmarks/gpu_wheels.txt")
DEST = Path(".whl")
LIMIT = 64 * 2**20  # what one job may carry: the repository's tracked and untracked-not-ignored files plus .whl/
GROUPS = ["pusht", "robomimic", "kitchen"]
# name==version (requirements.txt's pins, else the versions the tests run with) -> the groups that need it. Only
# packages the node lacks; opencv-python (gym-pusht, robosuite) is the node's opencv-python-headless. Left out on
# purpose: pyopengl (only MUJOCO_GL=egl/osmesa rendering, i.e. --capture-video), pynput, mink and qpsolvers
# (robosuite's teleoperation devices and whole-body IK, never imported by the five tasks).
PINS = {
    "tyro==1.0.17": "pusht", "docstring-parser==0.18.0": "pusht", "typeguard==4.7.0": "pusht",
    "zarr==3.1.5": "pusht", "numcodecs==0.16.6": "pusht", "donfig==0.8.1.post1": "pusht",
    "google-crc32c==1.9.1": "pusht",
    "gymnasium==1.4.0": "pusht", "farama-notifications==0.0.6": "pusht",
    "gym-pusht==0.1.8": "pusht", "pymunk==6.11.1": "pusht", "cffi==2.0.0": "pusht", "pycparser==3.0": "pusht",
    "pygame==2.6.1": "pusht", "shapely==2.2.0": "pusht",
    "mujoco==3.3.7": "robomimic,kitchen", "glfw==2.11.1": "robomimic,kitchen",
    "robosuite==1.5.2": "robomimic", "termcolor==3.4.0": "robomimic",
    "gymnasium-robotics==1.4.2": "kitchen", "pettingzoo==1.28.0": "kitchen", "minari==0.5.3": "kitchen",
}
# Repacks: a member is dropped when it matches a "drop" pattern, or lies under "within" and matches no "keep" pattern
# (fnmatch, '*' also crosses '/'). The robosuite and Kitchen keep-lists are the files MuJoCo and robosuite opened
# (strace) while building, resetting and stepping the five tasks and FrankaKitchen-v1, plus every XML file, the
# Panda's folder, the objects' meshes and all of FrankaKitchen's assets.
TEXTURES = ["brass-ambra", "bread", "ceramic", "cereal", "dark-wood", "light-gray-floor-tile", "light-gray-plaster",
            "light-wood", "red-wood", "soda", "steel-brushed", "steel-scratched"]
REPACK = {
    "pygame": {"drop": ["pygame/docs/*", "pygame/examples/*", "pygame/tests/*"]},
    "robosuite": {"within": "robosuite/models/assets/",
                  "keep": ["*.xml", "robots/panda/*", "bases/meshes/rethink_mount/pedestal.stl",
                           "grippers/meshes/panda_gripper/*.stl", "objects/meshes/*"]
                          + [f"textures/{t}.png" for t in TEXTURES]},
    "gymnasium_robotics": {"within": "gymnasium_robotics/envs/assets/", "keep": ["kitchen_franka/*", "LICENSE.md"]},
}
PLATFORMS = ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_24_x86_64", "manylinux_2_17_x86_64",
             "manylinux2014_x86_64", "manylinux1_x86_64"]
INSTALL = ("python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl"
           " && export PYTHONPATH=/tmp/site")


def project(filename: str) -> str:
    return filename.split("-")[0]


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"


def read_manifest() -> list:
    rows = []
    for line in MANIFEST.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            kind, groups, name, size, digest, source = line.split(maxsplit=5)
            rows.append({"kind": kind, "groups": groups.split(","), "file": name, "bytes": int(size),
                         "sha256": digest, "source": source})
    return rows


def tree_bytes(*git_args) -> int:
    names = subprocess.run(["git", "ls-files", "-z", *git_args], capture_output=True, check=True).stdout
    return sum(os.path.getsize(n) for n in names.decode().split("\0") if n and os.path.isfile(n))


def select(rows: list, groups: list, base: int):
    """The carried rows of the asked groups, taken group by group while the total stays under LIMIT."""
    chosen, skipped = [], []
    for group in groups:
        new = [r for r in rows if r["kind"] != "source" and group in r["groups"] and r not in chosen]
        extra = sum(r["bytes"] for r in new)
        total = base + sum(r["bytes"] for r in chosen) + extra
        if total <= LIMIT:
            chosen += new
        else:
            skipped.append(f"SKIPPED {group}: its {len(new)} wheels ({extra} bytes) would make {total} bytes "
                           f"({mib(total)}), over {LIMIT} (64 MiB); take it in another job, e.g. "
                           f"--groups \"pusht {group}\"")
    return chosen, skipped


def report(chosen: list, skipped: list, tracked: int, untracked: int) -> bool:
    wheels = sum(r["bytes"] for r in chosen)
    total = tracked + untracked + wheels
    for r in chosen:
        repacked = ", repacked" if r["kind"] == "repack" else ""
        print(f"  {r['bytes']:>10}  {r['file']}  [{','.join(r['groups'])}{repacked}]")
    for line in skipped:
        print(line)
    print(f"wheels: {len(chosen)} files, {wheels} bytes ({mib(wheels)})")
    print(f"tracked files: {tracked} bytes ({mib(tracked)}); untracked, not ignored: {untracked} bytes")
    fits = total <= LIMIT
    print(f"total that travels: {total} bytes ({mib(total)}) of {LIMIT} (64 MiB): "
          + (f"fits, {mib(LIMIT - total)} to spare" if fits else "DOES NOT FIT"))
    return fits


def fetch(row: dict, cache: Path) -> Path:
    path = cache / row["file"]
    if not (path.is_file() and path.stat().st_size == row["bytes"] and sha256(path) == row["sha256"]):
        print(f"download {row['source']}")
        with urllib.request.urlopen(row["source"], timeout=300) as response, open(f"{path}.part", "wb") as f:
            while block := response.read(1 << 20):
                f.write(block)
        os.replace(f"{path}.part", path)
        if path.stat().st_size != row["bytes"] or sha256(path) != row["sha256"]:
            sys.exit(f"{path}: size or sha256 differs from {MANIFEST}; delete it and retry, or --refresh")
    return path


def repack(source: Path, out: Path, rule: dict) -> None:
    """Copy the wheel without the dropped members (their RECORD lines too); member order and dates stay."""
    within, keep, drop = rule.get("within"), rule.get("keep", []), rule.get("drop", [])

    def dropped(name):
        if any(fnmatch.fnmatchcase(name, d) for d in drop):
            return True
        return bool(within) and name.startswith(within) and not any(
            fnmatch.fnmatchcase(name[len(within):], k) for k in keep)

    tmp = out.with_suffix(".part")
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if dropped(info.filename):
                continue
            data = zin.read(info)
            if info.filename.endswith(".dist-info/RECORD"):
                data = "".join(line for line in data.decode().splitlines(keepends=True)
                               if not dropped(line.rsplit(",", 2)[0])).encode()
            new = zipfile.ZipInfo(info.filename, info.date_time)
            new.external_attr, new.compress_type = info.external_attr, zipfile.ZIP_DEFLATED
            zout.writestr(new, data)
    os.replace(tmp, out)


def refresh(cache: Path) -> None:
    """Resolve every pin on PyPI (pip download, cp312 manylinux x86_64), record its URL, size and sha256 from PyPI's
    index (checked against the file), make the repacks, and rewrite the manifest."""
    env = {**os.environ, "PIP_CONFIG_FILE": os.devnull, "PIP_FIND_LINKS": "", "PIP_EXTRA_INDEX_URL": "",
           "PIP_CONSTRAINT": ""}  # PyPI itself, not a local mirror
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:",
                        "--python-version", "3.12", "--implementation", "cp", "--abi", "cp312",
                        *[a for p in PLATFORMS for a in ("--platform", p)], "--index-url", "https://pypi.org/simple",
                        "-d", tmp, *PINS], check=True, env=env)
        files = {re.sub(r"[-_.]+", "-", project(f).lower()): f for f in os.listdir(tmp)}
        lines = []
        for pin, groups in PINS.items():
            name = pin.split("==")[0]
            filename = files[re.sub(r"[-_.]+", "-", name.lower())]
            request = urllib.request.Request(f"https://pypi.org/simple/{name}/",
                                             headers={"Accept": "application/vnd.pypi.simple.v1+json"})
            entry = next(e for e in json.load(urllib.request.urlopen(request, timeout=60))["files"]
                         if e["filename"] == filename)
            path = Path(tmp) / filename
            assert entry["size"] == path.stat().st_size and entry["hashes"]["sha256"] == sha256(path), filename
            os.replace(path, cache / filename)
            row = f"{filename}  {entry['size']}  {entry['hashes']['sha256']}"
            if project(filename) in REPACK:
                repack(cache / filename, Path(tmp) / filename, REPACK[project(filename)])
                out = Path(tmp) / filename
                lines.append(f"source  -  {row}  {entry['url']}")
                lines.append(f"repack  {groups}  {filename}  {out.stat().st_size}  {sha256(out)}  repack:{filename}")
            else:
                lines.append(f"wheel  {groups}  {row}  {entry['url']}")
    header = ("# Written by `bash benchmarks/gpu_wheels.sh --refresh`; the default mode follows it.\n"
              "# kind groups file bytes sha256 source. kind: wheel (carried as PyPI has it), source (downloaded, not\n"
              "# carried: the original of a repack), repack (carried; made by the script's REPACK rule from its\n"
              "# source; its bytes and sha256 are as made with zlib " + __import__("zlib").ZLIB_VERSION + ").\n")
    MANIFEST.write_text(header + "".join(" ".join(line.split()) + "\n" for line in lines))
    print(f"wrote {MANIFEST}: {len(lines)} files")


parser = argparse.ArgumentParser(description="the wheels for benchmarks/gpu_check.py on an offline GPU node")
parser.add_argument("--dry-run", action="store_true", help="list the wheels and sizes per the manifest (offline)")
parser.add_argument("--refresh", action="store_true", help="re-resolve the pins on PyPI and rewrite the manifest")
parser.add_argument("--groups", default=" ".join(GROUPS), help=f"groups to carry, in priority order ({GROUPS})")
args = parser.parse_args()
groups = args.groups.replace(",", " ").split()
if any(g not in GROUPS for g in groups):
    sys.exit(f"--groups takes some of {' '.join(GROUPS)}, not {args.groups!r}")
cache = Path(os.environ.get("GPU_WHEELS_CACHE", Path.home() / ".cache" / "gpu_wheels"))
if args.refresh:
    cache.mkdir(parents=True, exist_ok=True)
    refresh(cache)
rows = read_manifest()
tracked, untracked = tree_bytes(), tree_bytes("--others", "--exclude-standard")
chosen, skipped = select(rows, groups, tracked + untracked)
if args.dry_run:
    fits = report(chosen, skipped, tracked, untracked)
    print(f"install on the node (after `bash benchmarks/gpu_wheels.sh` here): {INSTALL}")
    sys.exit(0 if fits else 1)

cache.mkdir(parents=True, exist_ok=True)
DEST.mkdir(exist_ok=True)
sources = {r["file"]: r for r in rows if r["kind"] == "source"}
for row in chosen:
    out = DEST / row["file"]
    if out.is_file() and sha256(out) == row["sha256"]:
        continue
    if row["kind"] == "wheel":
        shutil.copyfile(fetch(row, cache), out)
    else:
        source = fetch(sources[row["source"].removeprefix("repack:")], cache)
        print(f"repack {out} from {source}")
        repack(source, out, REPACK[project(row["file"])])
        if sha256(out) != row["sha256"]:
            print(f"note: {out} differs in its bytes from the manifest's (another zlib than the manifest's?); its "
                  f"members are the verified source's, by the REPACK rule")
for stale in set(DEST.glob("*.whl")) - {DEST / r["file"] for r in chosen}:
    print(f"remove {stale} (not in the selection)")
    stale.unlink()
fits = report(chosen, skipped, tracked, untracked)
print(f"copy the repository with .whl/ to the node and install there, offline:\n  {INSTALL}")
sys.exit(0 if fits else 1)
PY
