"""Bit-identity check of a change to the scripts: tiny fixed-seed training runs of all nine (11 configurations), of
the working tree against a git revision, compared value for value.

    nice python scripts/bit_identity.py against 9e5e4de            # export the revision, run both trees, compare
    nice python scripts/bit_identity.py against HEAD --only dit1dlnet_pusht diffusion_bc_kitchen
    python scripts/bit_identity.py run TREE OUTDIR [--only CONFIG ...]    # one tree's runs
    python scripts/bit_identity.py compare OLD_OUTDIR NEW_OUTDIR          # two trees' runs
    python scripts/bit_identity.py list                                   # each configuration's command

Every run is 6 steps with evaluations at 3 and 6 of 2 episodes of at most 16 steps, tiny networks, seed 3, one thread,
`--save-model --log-every 1`, started with `python TREE/<script>.py` in OUTDIR/<config>/. Its data: the real Push-T
replay buffer (--pusht, default data/pusht/... or ../shared/data/pusht/...), and a 2-demo Lift file and a 4-demo
Kitchen mixed set that the repository's generators write into --data-dir on first use.
`compare` says IDENTICAL per configuration when every `losses/` TensorBoard scalar (exact float equality), every model
and EMA tensor (torch.equal), the checkpoint step, the generator state and each evaluation's step, scores,
successes, seeds and initial states or final observations, tasks and errors are exactly equal; otherwise what
differs, with the largest absolute difference. Reported as "extra", not counted: the global torch/numpy/python RNG
states, the summary numbers, and Push-T scores within 1e-12 (gym-pusht sums the T's two bars in a set's order, so
the same pose may score one ulp apart in two processes). It exits 1 when a configuration differs, is missing or failed.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PUSHT, LIFT, KITCHEN = "PUSHT", "LIFT", "KITCHEN"  # placeholders for the data paths, filled in by `data_paths`

COMMON = ["--seed", "3", "--total-steps", "6", "--eval-every", "3", "--eval-episodes", "2", "--num-envs", "2",
          "--batch-size", "8", "--log-every", "1", "--save-model", "--num-threads", "1", "--max-episode-steps", "16"]
# tests/conftest.py NET_TINY; tests/test_robomimic.py and tests/test_kitchen.py TINY_NET add --diffusion-steps 3
DIT = ["--d-model", "32", "--n-heads", "4", "--n-dit-blocks", "1", "--n-res-blocks", "1", "--n-groups", "4"]
UNET = ["--down-dims", "16", "32", "64", "--step-embed-dim", "32", "--obs-embed-dim", "32", "--n-groups", "4"]
BC = ["--embed-dim", "16", "--hidden-dim", "32", "--diffusion-steps", "5", "--extra-sample-steps", "2"]
BC_TRANSFORMER = [*BC, "--network", "transformer", "--trans-dim", "16", "--n-heads", "4", "--n-layers", "1"]
D3 = ["--diffusion-steps", "3"]
RM = ["--env-id", "lift-ph", "--dataset-path", LIFT]
KI = ["--env-id", "kitchen-mixed", "--dataset-path", KITCHEN, "--max-train-episodes", "3"]

CONFIGS = {  # name -> (script, flags after COMMON)
    "dit1dlnet_pusht": ("dit1dlnet_pusht", ["--dataset-path", PUSHT, *DIT]),
    "diffusion_policy_unet": ("diffusion_policy_unet", ["--dataset-path", PUSHT, *UNET]),
    "diffusion_bc": ("diffusion_bc", ["--dataset-path", PUSHT, *BC]),
    "diffusion_bc_transformer": ("diffusion_bc", ["--dataset-path", PUSHT, *BC_TRANSFORMER]),
    "dit1dlnet_robomimic": ("dit1dlnet_robomimic", [*RM, *DIT, *D3]),
    "diffusion_policy_unet_robomimic": ("diffusion_policy_unet_robomimic", [*RM, *UNET, *D3]),
    "diffusion_bc_robomimic_delta": ("diffusion_bc_robomimic", [*RM, *BC, "--action-space", "delta"]),
    "diffusion_bc_robomimic_absolute": ("diffusion_bc_robomimic", [*RM, *BC, "--action-space", "absolute"]),
    "dit1dlnet_kitchen": ("dit1dlnet_kitchen", [*KI, *DIT, *D3]),
    "diffusion_policy_unet_kitchen": ("diffusion_policy_unet_kitchen", [*KI, *UNET, *D3]),
    "diffusion_bc_kitchen": ("diffusion_bc_kitchen", [*KI, *BC]),
}
EVAL_CORE = ("step", "scores", "successes", "seeds", "initial_states", "final_obs", "tasks", "errors")
EVAL_EXTRA = ("score", "success_rate", "p1", "p2", "p3", "p4")
TAIL = 40


def data_paths(a) -> dict:
    """The three datasets: Push-T's as found or given; Lift and Kitchen generated into --data-dir when missing."""
    pusht = a.pusht or next((str(p) for p in (REPO / "data" / "pusht" / "pusht_cchi_v7_replay.zarr",
                                              REPO.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr")
                             if p.exists()), None)
    if pusht is None:
        sys.exit("error: no Push-T replay buffer in data/pusht/ or ../shared/data/pusht/; pass --pusht PATH")
    data = Path(a.data_dir)
    lift, kitchen = data / "lift.hdf5", data / "kitchen_mixed"
    if not lift.exists():
        subprocess.run([sys.executable, str(REPO / "scripts" / "generate_robomimic_demos.py"), "--task", "lift",
                        "--num-demos", "2", "--out", str(lift)], check=True)
    if not (kitchen / "data" / "main_data.hdf5").exists():
        subprocess.run([sys.executable, str(REPO / "scripts" / "generate_kitchen_demos.py"), "--dataset", "mixed",
                        "--num-demos", "4", "--out", str(kitchen)], check=True)
    return {PUSHT: pusht, LIFT: str(lift), KITCHEN: str(kitchen)}


def command(tree: Path, name: str, python: str, paths: dict) -> list:
    script, flags = CONFIGS[name]
    return [python, str(tree / f"{script}.py"), *COMMON, *(paths.get(f, f) for f in flags)]


def read_losses(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)}
            for tag in sorted(acc.Tags()["scalars"]) if tag.startswith("losses/")}


def collect(run_dir: Path) -> dict:
    import torch

    ckpt = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    with open(run_dir / "eval.json") as f:
        evaluations = json.load(f)["evaluations"]
    evals = [{k: e[k] for k in EVAL_CORE + EVAL_EXTRA if k in e} for e in evaluations]
    return {"losses": read_losses(run_dir), "model": ckpt["model"], "ema": ckpt["ema"], "step": ckpt["step"],
            "rng": {k: ckpt["rng"][k] for k in ("generator", "torch", "numpy", "python") if k in ckpt["rng"]},
            "evals": evals}


def run_one(tree: Path, outdir: Path, name: str, python: str, timeout: int, paths: dict) -> dict:
    import torch

    cwd = outdir / name
    if cwd.exists():
        shutil.rmtree(cwd)
    cwd.mkdir(parents=True)
    cmd = command(tree, name, python, paths)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "PYTHONHASHSEED": "0", "CUDA_VISIBLE_DEVICES": ""}
    result = {"config": name, "tree": str(tree), "cmd": cmd, "ok": False, "returncode": None, "reason": None}
    start = time.time()
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
        result.update(returncode=proc.returncode, stdout_tail=proc.stdout.splitlines()[-TAIL:],
                      stderr_tail=proc.stderr.splitlines()[-TAIL:])
        (cwd / "stdout.txt").write_text(proc.stdout)
        (cwd / "stderr.txt").write_text(proc.stderr)
    except subprocess.TimeoutExpired as exc:
        def text(b):
            return (b.decode(errors="replace") if isinstance(b, bytes) else (b or ""))
        result.update(reason=f"timed out after {timeout} s", stdout_tail=text(exc.stdout).splitlines()[-TAIL:],
                      stderr_tail=text(exc.stderr).splitlines()[-TAIL:])
    result["seconds"] = round(time.time() - start, 1)
    if result["returncode"] == 0:
        runs = sorted(p for p in (cwd / "runs").glob("*/") if p.is_dir()) if (cwd / "runs").exists() else []
        if len(runs) != 1:
            result["reason"] = f"expected one runs/*/ folder, found {[p.name for p in runs]}"
        else:
            try:
                result.update(collect(runs[0]), run_dir=str(runs[0]), ok=True)
            except Exception as exc:  # noqa: BLE001  (a missing checkpoint or eval.json is a failed run)
                result["reason"] = f"collecting {runs[0]} failed: {type(exc).__name__}: {exc}"
    elif result["reason"] is None:
        result["reason"] = f"exit status {result['returncode']}"
    torch.save(result, cwd / "result.pt")
    return result


def cmd_run(a, tree=None, outdir=None) -> int:
    tree, outdir = Path(tree or a.tree).resolve(), Path(outdir or a.outdir).resolve()
    names, paths = a.only or list(CONFIGS), data_paths(a)
    outdir.mkdir(parents=True, exist_ok=True)
    failed = 0
    for name in names:
        print(f"[{name}] running {tree.name}/{CONFIGS[name][0]}.py ...", flush=True)
        r = run_one(tree, outdir, name, a.python, a.timeout, paths)
        if r["ok"]:
            n_loss = sum(len(v) for v in r["losses"].values())
            last = r["evals"][-1]
            print(f"[{name}] ok in {r['seconds']} s: {n_loss} loss values, {len(r['evals'])} evaluations, step "
                  f"{r['step']}, last scores {last.get('scores')}", flush=True)
        else:
            failed += 1
            print(f"[{name}] FAILED in {r['seconds']} s: {r['reason']}", flush=True)
            for line in (r.get("stderr_tail") or [])[-15:]:
                print(f"    {line}", flush=True)
    print(f"{len(names) - failed} of {len(names)} configurations succeeded -> {outdir}")
    return 1 if failed else 0


# ------------------------------------------------------------------------------------------------------- compare
def max_abs_diff(x, y):
    """Max |x - y| of two nested lists/arrays of numbers, or None when they have no common numeric shape."""
    import numpy as np

    try:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if x.shape != y.shape:
        return f"shapes {x.shape} vs {y.shape}"
    if x.size == 0:
        return 0.0
    with np.errstate(invalid="ignore"):
        d = np.abs(x - y)
    return float(np.nanmax(d)) if not np.isnan(d).all() else float("nan")


def same_value(x, y) -> bool:
    """Exact equality of JSON-like values and RNG states (tuples, numpy arrays, tensors)."""
    import numpy as np
    import torch

    if isinstance(x, torch.Tensor) or isinstance(y, torch.Tensor):
        return isinstance(x, torch.Tensor) and isinstance(y, torch.Tensor) and x.dtype == y.dtype and \
            torch.equal(x, y)
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return np.asarray(x).shape == np.asarray(y).shape and np.array_equal(np.asarray(x), np.asarray(y))
    if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
        return len(x) == len(y) and all(same_value(a, b) for a, b in zip(x, y))
    if isinstance(x, dict) and isinstance(y, dict):
        return x.keys() == y.keys() and all(same_value(x[k], y[k]) for k in x)
    if isinstance(x, float) and isinstance(y, float) and x != x and y != y:
        return True  # NaN in both
    return type(x) is type(y) and x == y


def example(key: str, diff) -> str:
    return f"{key} ({diff:.3e})" if isinstance(diff, float) else f"{key} ({diff})"


def compare_states(part: str, a: dict, b: dict) -> list:
    import torch

    diffs = []
    if a.keys() != b.keys():
        diffs.append(f"{part}: keys differ (only old: {sorted(set(a) - set(b))[:5]}, "
                     f"only new: {sorted(set(b) - set(a))[:5]})")
    bad = []
    for k in a.keys() & b.keys():
        x, y = a[k], b[k]
        if x.shape != y.shape or x.dtype != y.dtype:
            bad.append((k, f"{tuple(x.shape)} {x.dtype} vs {tuple(y.shape)} {y.dtype}"))
        elif not torch.equal(x, y):
            bad.append((k, (x.double() - y.double()).abs().max().item()))
    if bad:
        numeric = [d for _, d in bad if isinstance(d, float)]
        worst = f", max abs diff {max(numeric):.3e}" if numeric else ""
        diffs.append(f"{part}: {len(bad)} of {len(a)} tensors differ{worst} "
                     f"(e.g. {', '.join(example(k, d) for k, d in sorted(bad)[:4])})")
    return diffs


def compare_losses(a: dict, b: dict) -> list:
    diffs = []
    if a.keys() != b.keys():
        diffs.append(f"losses: tags differ: {sorted(a)} vs {sorted(b)}")
    for tag in sorted(a.keys() & b.keys()):
        x, y = a[tag], b[tag]
        if x.keys() != y.keys():
            diffs.append(f"{tag}: logged steps differ: {sorted(x)} vs {sorted(y)}")
        bad = [s for s in sorted(x.keys() & y.keys()) if not same_value(x[s], y[s])]
        if bad:
            worst = max(abs(x[s] - y[s]) for s in bad)
            diffs.append(f"{tag}: {len(bad)} of {len(x)} steps differ (first at step {bad[0]}: {x[bad[0]]!r} vs "
                         f"{y[bad[0]]!r}), max abs diff {worst:.3e}")
    return diffs


def compare_evals(a: list, b: list, keys) -> tuple:
    """(differences, differences within gym-pusht's 1e-12 score rounding, which two processes may show)."""
    diffs, rounding = [], []
    if len(a) != len(b):
        diffs.append(f"eval.json: {len(a)} vs {len(b)} evaluations")
    for i, (x, y) in enumerate(zip(a, b)):
        where = f"eval[{i}] (step {x.get('step')})"
        for k in keys:
            if k not in x and k not in y:
                continue
            if (k in x) != (k in y):
                diffs.append(f"{where}.{k}: present only in {'old' if k in x else 'new'}")
            elif not same_value(x[k], y[k]):
                d = max_abs_diff(x[k], y[k])
                detail = (f", max abs diff {d:.3e}" if isinstance(d, float) else f", {d}" if d else
                          f": {json.dumps(x[k])[:120]} vs {json.dumps(y[k])[:120]}")
                if isinstance(d, float) and 0 < d <= 1e-12 and k in ("scores", "score"):
                    rounding.append(f"{where}.{k} differs{detail} (<= 1e-12: gym-pusht's coverage rounding, "
                                    f"tests/conftest.py assert_same_pusht_scores)")
                else:
                    diffs.append(f"{where}.{k} differs{detail}")
    return diffs, rounding


def compare_one(old: dict, new: dict) -> tuple:
    core, extra = [], []
    core += compare_losses(old["losses"], new["losses"])
    core += compare_states("model", old["model"], new["model"])
    core += compare_states("ema", old["ema"], new["ema"])
    if old["step"] != new["step"]:
        core.append(f"checkpoint step: {old['step']} vs {new['step']}")
    if not same_value(old["rng"].get("generator"), new["rng"].get("generator")):
        core.append("rng.generator differs")
    for k in ("torch", "numpy", "python"):
        if not same_value(old["rng"].get(k), new["rng"].get(k)):
            extra.append(f"rng.{k} differs")
    for keys, into in ((EVAL_CORE, core), (EVAL_EXTRA, extra)):
        diffs, rounding = compare_evals(old["evals"], new["evals"], keys)
        into += diffs
        extra += rounding
    return core, extra


def load_result(outdir: Path, name: str):
    import torch

    path = outdir / name / "result.pt"
    if not path.exists():
        return None, f"missing ({path} not found)"
    r = torch.load(path, map_location="cpu", weights_only=False)
    if not r["ok"]:
        tail = "\n        ".join((r.get("stderr_tail") or [])[-8:])
        return None, f"FAILED ({r['reason']})" + (f"\n        {tail}" if tail else "")
    return r, None


def cmd_compare(a, old_dir=None, new_dir=None) -> int:
    old_dir, new_dir = Path(old_dir or a.old), Path(new_dir or a.new)
    names = a.only or list(CONFIGS)
    bad = 0
    for name in names:
        old, old_err = load_result(old_dir, name)
        new, new_err = load_result(new_dir, name)
        if old_err or new_err:
            bad += 1
            print(f"{name}: NOT COMPARED")
            if old_err:
                print(f"    old {old_dir}: {old_err}")
            if new_err:
                print(f"    new {new_dir}: {new_err}")
            continue
        core, extra = compare_one(old, new)
        timing = f"(old {old.get('seconds')} s, new {new.get('seconds')} s)"
        if core:
            bad += 1
            print(f"{name}: DIFFERS {timing}")
            for line in core:
                print(f"    {line}")
        else:
            print(f"{name}: IDENTICAL {timing}")
        for line in extra:
            print(f"    extra (not counted): {line}")
    print(f"{len(names) - bad} of {len(names)} configurations identical")
    return 1 if bad else 0


def cmd_against(a) -> int:
    """Export the revision with `git archive`, run it and the working tree, and compare them."""
    work = Path(a.out_dir).resolve()
    old_tree = work / "old_tree"
    if old_tree.exists():
        shutil.rmtree(old_tree)
    old_tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", a.rev], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(old_tree)], input=archive, check=True)
    failed = cmd_run(a, old_tree, work / "old") | cmd_run(a, REPO, work / "new")
    return cmd_compare(a, work / "old", work / "new") | failed


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, help_text in (("against", "run REV and the working tree, and compare them"),
                            ("run", "run the configurations of TREE into OUTDIR")):
        r = sub.add_parser(name, help=help_text)
        if name == "against":
            r.add_argument("rev", help="the git revision to compare with (e.g. HEAD or a commit)")
            r.add_argument("--out-dir", default="/tmp/bit_identity", help="where both trees' runs go")
        else:
            r.add_argument("tree")
            r.add_argument("outdir")
        r.add_argument("--only", nargs="+", choices=list(CONFIGS), metavar="CONFIG")
        r.add_argument("--timeout", type=int, default=1800, help="seconds per run (default 1800)")
        r.add_argument("--python", default=sys.executable, help="interpreter for the scripts (default: this one)")
        r.add_argument("--pusht", help="the Push-T replay buffer (default: data/pusht/... or ../shared/data/pusht/...)")
        r.add_argument("--data-dir", default="/tmp/bit_identity_data", help="where the generated Lift and Kitchen "
                                                                            "data are kept")
    c = sub.add_parser("compare", help="compare two OUTDIRs")
    c.add_argument("old")
    c.add_argument("new")
    c.add_argument("--only", nargs="+", choices=list(CONFIGS), metavar="CONFIG")
    sub.add_parser("list", help="print each configuration's command line")
    a = p.parse_args()
    if a.cmd == "against":
        return cmd_against(a)
    if a.cmd == "run":
        return cmd_run(a)
    if a.cmd == "compare":
        return cmd_compare(a)
    for name in CONFIGS:
        print(f"{name}: {' '.join(command(Path('TREE'), name, 'python', {}))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
