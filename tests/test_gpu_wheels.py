"""benchmarks/gpu_wheels.sh --dry-run, offline: it lists the wheels of benchmarks/gpu_wheels.txt with their sizes, adds
them up with the repository's files against one job's 64 MiB, and skips a group that does not fit; the manifest
carries every package that the Push-T scripts, Table 4 and gpu_check.py import and the GPU node lacks."""
import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LIMIT = 64 * 2**20
GROUPS = ["pusht", "robomimic", "kitchen"]
# What the GPU node already has that these files import at module level (docs/gpu.md).
NODE = {"numpy", "torch", "scipy", "h5py", "tqdm", "imageio", "PIL", "cv2", "matplotlib", "yaml"}
PUSHT_FILES = ["dit1dlnet_pusht.py", "diffusion_policy_unet.py", "diffusion_bc.py",
               "benchmarks/model_size_latency.py", "benchmarks/gpu_check.py", "benchmarks/paper_grid.py"]
# What those imports need in turn, beyond the node's packages (the packages' Requires-Dist).
PUSHT_DEPENDENCIES = {"docstring_parser", "typeguard", "numcodecs", "donfig", "google_crc32c", "farama_notifications",
                      "pymunk", "cffi", "pycparser", "pygame", "shapely"}


def manifest() -> list:
    rows = []
    for line in (REPO / "benchmarks" / "gpu_wheels.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            kind, groups, name, size, digest, source = line.split(maxsplit=5)
            rows.append({"kind": kind, "groups": groups.split(","), "file": name, "bytes": int(size),
                         "sha256": digest, "source": source})
    return rows


def carried(rows: list, groups) -> list:
    return [r for r in rows if r["kind"] != "source" and set(r["groups"]) & set(groups)]


def dry_run(*args) -> tuple:
    """Run the dry run with any network use failing at once, and parse what it prints."""
    dead = "http://127.0.0.1:9"
    env = {**os.environ, "http_proxy": dead, "https_proxy": dead, "HTTP_PROXY": dead, "HTTPS_PROXY": dead,
           "GPU_WHEELS_CACHE": "/nonexistent/gpu_wheels", "PYTHON": sys.executable}
    proc = subprocess.run(["bash", "benchmarks/gpu_wheels.sh", "--dry-run", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)
    listed = {m[2]: int(m[1]) for m in re.finditer(r"^ +(\d+)  (\S+\.whl)  \[", proc.stdout, re.M)}
    numbers = {key: int(m.group(1)) if (m := re.search(pattern, proc.stdout, re.M)) else None for key, pattern in {
        "files": r"^wheels: (\d+) files", "wheels": r"^wheels: \d+ files, (\d+) bytes",
        "tracked": r"^tracked files: (\d+) bytes", "untracked": r"untracked, not ignored: (\d+) bytes",
        "total": r"^total that travels: (\d+) bytes"}.items()}
    skipped = re.findall(r"^SKIPPED (\w+): its \d+ wheels \((\d+) bytes\)", proc.stdout, re.M)
    return proc, listed, numbers, {group: int(extra) for group, extra in skipped}


def tracked_bytes() -> int:
    names = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout.decode()
    return sum(os.path.getsize(REPO / n) for n in names.split("\0") if n and (REPO / n).is_file())


@pytest.mark.parametrize("groups", [None, "pusht kitchen"])
def test_dry_run_lists_the_manifest_and_fits(groups):
    rows = manifest()
    proc, listed, numbers, skipped = dry_run(*(["--groups", groups] if groups else []))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    asked = groups.split() if groups else GROUPS
    assert "pusht" not in skipped
    expected = carried(rows, [g for g in asked if g not in skipped])
    assert listed == {r["file"]: r["bytes"] for r in expected}
    assert numbers["files"] == len(expected) and numbers["wheels"] == sum(r["bytes"] for r in expected)
    assert numbers["tracked"] == tracked_bytes()
    assert numbers["total"] == numbers["tracked"] + numbers["untracked"] + numbers["wheels"]
    assert numbers["tracked"] + numbers["wheels"] < LIMIT and "fits" in proc.stdout
    for group, extra in skipped.items():  # skipped only because it would not fit
        assert extra == sum(r["bytes"] for r in carried(rows, [group]) if r["file"] not in listed)
        assert numbers["total"] + extra > LIMIT
    assert "pip install -q --no-index --no-deps" in proc.stdout and "--target /tmp/site .whl/*.whl" in proc.stdout


def test_every_carried_wheel_is_in_a_selection_that_fits():
    rows = manifest()
    seen = set(dry_run()[1]) | set(dry_run("--groups", "pusht kitchen")[1])
    assert seen == {r["file"] for r in carried(rows, GROUPS)}


def test_manifest_rows_are_complete():
    rows = manifest()
    assert {g for r in rows if r["kind"] != "source" for g in r["groups"]} == set(GROUPS)
    sources = {r["file"] for r in rows if r["kind"] == "source"}
    for r in rows:
        assert re.fullmatch(r"[0-9a-f]{64}", r["sha256"]) and r["bytes"] > 0, r
        assert r["file"].endswith(".whl") and ("cp312" in r["file"] or "-none-" in r["file"]), r
        assert "manylinux" in r["file"] or r["file"].endswith("-any.whl"), r
        if r["kind"] == "repack":
            assert r["source"] == f"repack:{r['file']}" and r["file"] in sources, r
        else:
            assert r["source"].startswith("https://files.pythonhosted.org/") and r["source"].endswith(r["file"]), r
    projects = [r["file"].split("-")[0].lower() for r in rows if r["kind"] != "source"]
    assert len(projects) == len(set(projects)), "two versions of one package stop the whole install"
    assert not {"torch", "numpy", "scipy", "h5py"} & set(projects), "the node's own packages are not carried"


def test_manifest_carries_what_the_pusht_scripts_import():
    imported = set()
    for path in PUSHT_FILES:
        for node in ast.parse((REPO / path).read_text()).body:  # module level: what every run needs
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add(node.module.split(".")[0])
    local = {p.stem for p in (REPO / "benchmarks").glob("*.py")}
    needed = imported - set(sys.stdlib_module_names) - NODE - local
    assert {"tyro", "zarr", "gymnasium", "gym_pusht"} <= needed
    pusht = {r["file"].split("-")[0].lower() for r in carried(manifest(), ["pusht"])}
    assert needed | PUSHT_DEPENDENCIES <= pusht, sorted((needed | PUSHT_DEPENDENCIES) - pusht)


def test_unknown_group_is_one_line_error():
    proc = dry_run("--groups", "pusht atari")[0]
    assert proc.returncode != 0 and proc.stderr.strip().splitlines() == [
        "--groups takes some of pusht robomimic kitchen, not 'pusht atari'"]
