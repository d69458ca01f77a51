"""The first thing to run on a GPU: every script's CUDA path in under 10 minutes on one GPU, and the numbers that size
the paper's grid (benchmarks/paper_grid.py). It drives the nine scripts as subprocesses, with their flags only.

    python benchmarks/gpu_check.py --out docs/gpu_check              # on a CUDA machine: docs/gpu_check/report.md
    python benchmarks/gpu_check.py --cpu-smoke --out /tmp/smoke      # the same code paths, tiny, on a CPU (a test)

In order:
1. The device: name, memory, bf16 support, NCCL, and a timed bf16 matmul (torch.cuda.synchronize around it).
2. Data for tiny runs, in <out>/data: the Push-T replay buffer where data/ or ../shared/data holds it (else a small
   synthetic one in its layout: code paths only), 2 generated Lift demos and 2 generated Kitchen demos.
3. Each of the nine scripts, at its default (the paper's) network and batch, trains --steps steps on CUDA with
   --save-model and evaluates twice (--eval-episodes episodes of at most --episode-steps steps). A run passes when it
   exits 0, its eval.json reaches the last step and its checkpoint's generator lives on the device. Its steps/s is
   taken between the two evaluations (steps --steps/2 .. --steps), so start-up and the first steps do not count.
4. dit1dlnet_pusht.py resumed from its half-way checkpoint (the weights must come out as the uninterrupted run's),
   then benchmarks/evaluate_checkpoint.py on the final checkpoint; then trained with --amp bf16, and with --compile
   (inductor).
5. Table 4: benchmarks/model_size_latency.py --cuda on lift-ph, the batch-1 chunk latency of the paper-size
   DiT1dLnet and UNet with 50 denoising passes (the paper: 0.203 s against 0.405 s on an RTX A6000).
6. The projected GPU-hours of one paper-recipe run of each task and method, and of the whole grid:
       hours = (10^6 / steps_per_s + 10 * eval_s_full) / 3600,
       eval_s_full = eval_s_check * (episode_limit / --episode-steps) * ceil(50 / envs)
   with eval_s_check the measured seconds of one evaluation here (all its episodes stepped together), episode_limit
   and envs the task's defaults (paper_grid.EPISODE_STEPS, EVAL_ENVS), and 10 evaluations of 50 episodes a run. An
   untrained policy runs every episode to its limit, so the evaluation part is an upper bound; ablations are costed
   as DiT1dLnet.
It writes <out>/report.md and <out>/report.json, with every run folder and log under <out>; it exits 1 when a check
failed. --cpu-smoke runs it all on the CPU with the tests' tiny networks, 4 steps and 1-episode evaluations of 8
steps (robomimic and Kitchen evaluated once, at the end), and --compile-backend aot_eager (inductor compiles for
minutes on a CPU); its numbers mean nothing.
"""
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_grid  # noqa: E402  (this folder's grid: its rows, runs and costs)

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    out: str = "gpu_check"
    """folder for the report, the data, the run folders and the logs"""
    cpu_smoke: bool = False
    """run the same code paths tiny on the CPU (the tests' networks, 4 steps, 1 episode of 8 steps)"""
    steps: int = 200
    """training steps of each run (evaluated at half and at the end)"""
    eval_episodes: int = 2
    """episodes of each evaluation, all stepped together"""
    episode_steps: int = 80
    """step limit of an evaluation episode here (the projection scales to each task's own limit)"""
    pusht_path: Optional[str] = None
    """the Push-T replay buffer (default: data/ or ../shared/data, else a synthetic one)"""
    timeout: int = 300
    """seconds allowed to each command"""


# --cpu-smoke: the tests' tiny networks (tests/conftest.py NET_TINY; 3 DDPM steps on robomimic and Kitchen as there)
DIT_TINY = ["--d-model", "32", "--n-heads", "4", "--n-dit-blocks", "1", "--n-res-blocks", "1", "--n-groups", "4"]
UNET_TINY = ["--down-dims", "16", "32", "64", "--step-embed-dim", "32", "--obs-embed-dim", "32", "--n-groups", "4"]
DBC_TINY = ["--embed-dim", "16", "--hidden-dim", "32", "--diffusion-steps", "5", "--extra-sample-steps", "2"]
TINY = {"dit1dlnet": DIT_TINY, "unet": UNET_TINY, "dbc": DBC_TINY}
# The nine runs: (family, method) -> the benchmark each trains on here.
ENV_ID = {"pusht": "pusht", "robomimic": "lift-ph", "kitchen": "kitchen-complete"}


def log_tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def run_command(name: str, cmd: list, out: Path, timeout: int) -> dict:
    """Run one command in <out> (its run folder lands in <out>/runs/), output to <out>/logs/<name>.log."""
    log_path = out / "logs" / f"{name}.log"
    start = time.time()
    with open(log_path, "w") as log:
        log.write(" ".join(map(str, cmd)) + "\n")
        log.flush()
        try:
            rc = subprocess.run(list(map(str, cmd)), cwd=out, stdout=log, stderr=subprocess.STDOUT, timeout=timeout,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    return {"name": name, "command": " ".join(map(str, cmd)), "rc": rc, "wall_s": round(time.time() - start, 1),
            "log": str(log_path)}


def run_folder(out: Path, env_id: str, exp_name: str) -> Optional[Path]:
    folders = sorted(p for p in (out / "runs").glob(f"{env_id}__{exp_name}__0__*") if len(p.name.split("__")) == 4)
    return folders[-1] if folders else None


def read_run(result: dict, folder: Optional[Path], steps: int, device: str) -> dict:
    """What a finished run's eval.json, checkpoint and log tell: steps/s between its last two evaluations, the
    seconds of an evaluation, the chunk latency at batch 1, its parameters and the device of its checkpoint."""
    import torch

    result["run_dir"] = str(folder) if folder else None
    match = re.search(r"(\w+): ([\d.]+)M parameters", Path(result["log"]).read_text(errors="replace"))
    result["params_m"] = float(match.group(2)) if match else None
    problems = [] if result["rc"] == 0 else [f"exit {result['rc']}"]
    evaluations = []
    if folder and (folder / "eval.json").is_file():
        evaluations = sorted(json.loads((folder / "eval.json").read_text())["evaluations"], key=lambda e: e["step"])
    if not evaluations or evaluations[-1]["step"] != steps:
        problems.append(f"eval.json does not reach step {steps}")
    else:
        a, b = evaluations[-2] if len(evaluations) > 1 else {"step": 0, "train_seconds": 0.0}, evaluations[-1]
        seconds = b["train_seconds"] - a["train_seconds"]
        result["steps_per_s"] = round((b["step"] - a["step"]) / seconds, 2) if seconds > 0 else None
        result["eval_s"] = round(sum(e["eval_seconds"] for e in evaluations) / len(evaluations), 2)
        result["inference_ms_batch1"] = evaluations[-1].get("inference_ms_batch1")
    checkpoint = folder / "checkpoint.pt" if folder else None
    if checkpoint is None or not checkpoint.is_file():
        problems.append("no checkpoint.pt")
    else:
        saved = torch.load(checkpoint, map_location="cpu", weights_only=False, mmap=True)
        result["device"] = saved["rng"]["generator_device"]
        if result["device"] != device:
            problems.append(f"trained on {result['device']}, not {device}")
    result["ok"] = not problems
    result["problems"] = problems
    if problems:
        result["log_tail"] = log_tail(Path(result["log"]))
    return result


def same_weights(a: Path, b: Path) -> tuple:
    """(identical, largest absolute difference) of two checkpoints' model and EMA weights."""
    import torch

    x, y = (torch.load(p, map_location="cpu", weights_only=False) for p in (a, b))
    diff = max((x[part][k].double() - y[part][k].double()).abs().max().item()
               for part in ("model", "ema") for k in x[part] if x[part][k].is_floating_point())
    return diff == 0.0, diff


def device_report(cpu_smoke: bool) -> dict:
    """The device, and a timed matmul (bf16 on the GPU) with torch.cuda.synchronize around it."""
    import torch
    import torch.distributed

    info = {"torch": torch.__version__, "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "cuda_available": torch.cuda.is_available(), "gpus": torch.cuda.device_count()}
    if cpu_smoke:
        device, dtype, n = torch.device("cpu"), torch.float32, 256
        info["device"] = f"CPU ({platform.processor() or platform.machine()})"
    else:
        device, dtype, n = torch.device("cuda"), torch.bfloat16, 4096
        props = torch.cuda.get_device_properties(0)
        info.update(device=torch.cuda.get_device_name(0), capability=f"{props.major}.{props.minor}",
                    memory_gib=round(props.total_memory / 2 ** 30, 1), cuda=torch.version.cuda,
                    cudnn=torch.backends.cudnn.version(), bf16_supported=torch.cuda.is_bf16_supported(),
                    nccl_available=torch.distributed.is_nccl_available())
    a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
    for _ in range(3):  # warm-up (cuBLAS handles, clocks)
        a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    start, repeats = time.perf_counter(), 20
    for _ in range(repeats):
        a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = (time.perf_counter() - start) / repeats
    info["matmul"] = f"{n}x{n} {str(dtype).split('.')[1]} matmul: {2 * n ** 3 / seconds / 1e12:.3g} TFLOP/s"
    return info


def write_pusht_zarr(path: Path, episodes: int = 4, length: int = 40):
    """A synthetic replay buffer in pusht_cchi_v7_replay.zarr's layout (zarr v2: data/{state,action,keypoint,
    n_contacts}, meta/episode_ends): random walks, for running the code paths when the real one is not here."""
    import numpy as np
    import zarr

    rng = np.random.default_rng(0)
    n = episodes * length
    state = np.clip(256 + np.cumsum(rng.normal(0, 5, (n, 5)), 0), 0, 512).astype(np.float32)
    arrays = {"data/state": state, "data/action": state[:, :2] + rng.normal(0, 5, (n, 2)).astype(np.float32),
              "data/keypoint": (state[:, None, 2:4] + rng.normal(0, 20, (n, 9, 2))).astype(np.float32),
              "data/n_contacts": np.zeros((n, 1), np.float32)}
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for key, value in arrays.items():
        root.create_array(key, shape=value.shape, chunks=(64, *value.shape[1:]), dtype="f4")[:] = value
    ends = root.create_array("meta/episode_ends", shape=(episodes,), chunks=(episodes,), dtype="i8")
    ends[:] = np.arange(1, episodes + 1) * length


def find_pusht(given: Optional[str]) -> Optional[Path]:
    if given:
        return Path(given)
    for root in (Path.cwd() / "data", Path.cwd().parent / "shared" / "data", REPO / "data",
                 REPO.parent / "shared" / "data"):
        if (root / "pusht" / "pusht_cchi_v7_replay.zarr").exists():
            return root / "pusht" / "pusht_cchi_v7_replay.zarr"
    return None


def projection(runs: dict, args: Args) -> dict:
    """GPU-hours of one paper-recipe run per (task, method), and of the grid (the formula in this file's docstring)."""
    per_run = {}
    for row, (family, _) in paper_grid.ROWS.items():
        for method in paper_grid.METHODS:
            r = runs.get((family, method), {})
            if not r.get("steps_per_s") or r.get("eval_s") is None:
                continue
            rounds = math.ceil(paper_grid.EVAL_EPISODES / paper_grid.EVAL_ENVS[family])
            eval_full = r["eval_s"] * paper_grid.EPISODE_STEPS[row] / args.episode_steps * rounds
            train_h = paper_grid.TOTAL_STEPS / r["steps_per_s"] / 3600
            eval_h = paper_grid.EVALUATIONS * eval_full / 3600
            per_run[f"{row}/{method}"] = {"train_h": round(train_h, 2), "eval_h": round(eval_h, 2),
                                          "hours": round(train_h + eval_h, 2)}
    grid = paper_grid.build_grid("paper")
    costed = [per_run.get(f"{run.row}/{run.method}") for run in grid]
    totals = {}
    for label, chosen in (("Table 1 (and 2)", lambda run: run.variant == "full"),
                          ("Table 3 ablations", lambda run: run.variant != "full"), ("whole grid", lambda run: True)):
        picked = [c for run, c in zip(grid, costed) if chosen(run)]
        totals[label] = {"runs": len(picked), "costed": sum(c is not None for c in picked),
                         "gpu_hours": round(sum(c["hours"] for c in picked if c), 1),
                         "train_gpu_hours": round(sum(c["train_h"] for c in picked if c), 1)}
    return {"per_run": per_run, "totals": totals}


def markdown(report: dict) -> str:
    d = report["device"]
    lines = [f"# GPU check{' (CPU SMOKE: code paths only, the numbers mean nothing)' if report['cpu_smoke'] else ''}",
             "", f"`python benchmarks/gpu_check.py{' --cpu-smoke' * report['cpu_smoke']} --out {report['out']}`"
             f" on {d['device']}" + (f" ({d['memory_gib']} GiB, compute {d['capability']}, CUDA {d['cuda']}, bf16 "
                                     f"{d['bf16_supported']}, NCCL {d['nccl_available']})" if 'cuda' in d else "")
             + f", torch {d['torch']}, {d['gpus']} GPU(s), {d['cpu_count']} CPUs; {d['matmul']}. "
             f"{report['steps']} training steps a run, evaluated at {report['steps'] // 2} and {report['steps']} on "
             f"{report['eval_episodes']} episodes of at most {report['episode_steps']} steps. Push-T data: "
             f"{report['pusht_data']}. Total {report['wall_s']:.0f} s.", "",
             f"**{'All checks passed' if report['ok'] else 'FAILED: ' + ', '.join(report['failed'])}.**", "",
             "| check | result | params (M) | steps/s | s per evaluation | ms per chunk, batch 1 | wall s |",
             "|---|---|---|---|---|---|---|"]
    for c in report["checks"]:
        lines.append(f"| {c['name']} | {'ok' if c['ok'] else 'FAILED: ' + '; '.join(c['problems'])}"
                     f"{(' ' + c['note']) if c.get('note') else ''} | {c.get('params_m') or '-'} | "
                     f"{c.get('steps_per_s') or '-'} | {c.get('eval_s', '-')} | "
                     f"{round(c['inference_ms_batch1'], 1) if c.get('inference_ms_batch1') else '-'} | "
                     f"{c['wall_s']} |")
    t4 = report.get("table4")
    if t4:
        lines += ["", f"## Table 4: batch-1 chunk latency on lift-ph, {t4['device']} "
                  "(benchmarks/model_size_latency.py)", "",
                  "| method | params (M) | passes | ms per chunk | paper (RTX A6000) |", "|---|---|---|---|---|"]
        for name, row in t4["rows"].items():
            paper = t4["paper"].get(name)
            anchor = f"{paper[0]:.3f}M, {paper[1] * 1e3:.0f} ms" if paper else "-"
            lines.append(f"| {name} | {row['params_m']:.3f} | {row['passes_default']} | "
                         f"{row['infer_b1_default_ms']:.1f} | {anchor} |")
        lines += ["", f"DiT1dLnet / UNet: {t4['ratio']:.2f} here, {t4['paper_ratio']:.2f} in the paper."]
    p = report.get("projection")
    if p:
        lines += ["", "## Projected cost of the paper's recipe", "",
                  "hours = (10^6 / steps_per_s + 10 * eval_s_full) / 3600, eval_s_full = eval_s_check * "
                  "(episode_limit / episode_steps_here) * ceil(50 / envs); steps/s of each family's script above "
                  "(robomimic from lift-ph), fp32 without --compile; evaluation an upper bound (every episode to its "
                  "limit); ablations costed as DiT1dLnet.", "",
                  "| task | " + " | ".join(f"{paper_grid.METHODS[m]} h/run (train + eval)" for m in paper_grid.METHODS)
                  + " |", "|---|---|---|---|"]
        for row in paper_grid.ROWS:
            cells = [p["per_run"].get(f"{row}/{m}") for m in paper_grid.METHODS]
            lines.append(f"| {row} | " + " | ".join(f"{c['hours']:.1f} ({c['train_h']:.1f} + {c['eval_h']:.1f})"
                                                   if c else "-" for c in cells) + " |")
        lines.append("")
        for label, t in p["totals"].items():
            missing = "" if t["costed"] == t["runs"] else f"; only {t['costed']} costed (a check failed)"
            lines.append(f"- {label}: {t['runs']} runs, **{t['gpu_hours']:.0f} GPU-hours** "
                         f"({t['train_gpu_hours']:.0f} of them training){missing}")
        if report.get("speedups"):
            lines += [f"- dit1dlnet_pusht.py steps/s against fp32: " + ", ".join(
                f"{k} x{v:.2f}" for k, v in report["speedups"].items()) + " (the grid's runs take them after `--`)"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    args = tyro.cli(Args)
    import torch

    if not args.cpu_smoke and not torch.cuda.is_available():
        print("error: no CUDA device is visible; run this on a GPU machine, or pass --cpu-smoke to check the code "
              "paths on the CPU", file=sys.stderr)
        raise SystemExit(2)
    begin = time.time()
    out = Path(args.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "data").mkdir(exist_ok=True)
    smoke = args.cpu_smoke
    steps, episodes, episode_steps = (4, 1, 8) if smoke else (args.steps, args.eval_episodes, args.episode_steps)
    args.steps, args.eval_episodes, args.episode_steps = steps, episodes, episode_steps
    device = "cpu" if smoke else "cuda"
    report = {"out": args.out, "cpu_smoke": smoke, "steps": steps, "eval_episodes": episodes,
              "episode_steps": episode_steps, "device": device_report(smoke), "checks": []}
    print(f"device: {report['device']['device']}; {report['device']['matmul']}", flush=True)

    # 2. Data: the generators run in the background while the Push-T runs train.
    lift = out / "data" / "lift-ph" / "low_dim_v15.hdf5"
    kitchen = out / "data" / "kitchen-complete"
    generators = {
        "generate lift-ph (2 demos)": [sys.executable, REPO / "scripts" / "generate_robomimic_demos.py", "--task",
                                       "lift", "--num-demos", "2", "--out", lift],
        "generate kitchen-complete (2 demos)": [sys.executable, REPO / "scripts" / "generate_kitchen_demos.py",
                                                "--dataset", "complete", "--num-demos", "2", "--tasks",
                                                "light switch", "--out", kitchen]}
    background = {}
    for name, cmd in generators.items():
        if lift.exists() and "lift" in name or (kitchen / "data" / "main_data.hdf5").exists() and "kitchen" in name:
            continue
        log = open(out / "logs" / f"{name.split()[1]}.log", "w")
        background[name] = (subprocess.Popen(list(map(str, cmd)), cwd=REPO, stdout=log, stderr=subprocess.STDOUT),
                            log, time.time())
    pusht = find_pusht(args.pusht_path)
    if pusht is None:
        pusht = out / "data" / "pusht_synthetic.zarr"
        write_pusht_zarr(pusht)
        report["pusht_data"] = f"synthetic ({pusht}; no pusht_cchi_v7_replay.zarr in data/ or ../shared/data)"
    else:
        report["pusht_data"] = str(pusht)
    dataset = {"pusht": ["--dataset-path", pusht], "robomimic": ["--env-id", "lift-ph", "--dataset-path", lift],
               "kitchen": ["--env-id", "kitchen-complete", "--dataset-path", kitchen]}

    common = ["--seed", "0", "--total-steps", steps, "--eval-every", steps // 2, "--eval-episodes", episodes,
              "--num-envs", episodes, "--max-episode-steps", episode_steps, "--save-model",
              # a loss read (a CUDA sync) at each evaluation step, so the timed segment ends with its GPU work done
              "--log-every", math.gcd(10, steps // 2)]
    if smoke:
        common += ["--no-cuda", "--num-threads", "1", "--batch-size", "8"]

    def flags(family, method):
        tiny = TINY[method] + (["--diffusion-steps", "3"] if family != "pusht" and method != "dbc" else [])
        # the CPU smoke evaluates robomimic and Kitchen once (their env processes start in seconds on a CPU)
        once = ["--eval-every", steps] if smoke and family != "pusht" else []
        return paper_grid.merge_flags([str(x) for x in [*dataset[family], *common, *(tiny if smoke else [])]],
                                      [str(x) for x in once])

    def check(name, family, method, extra=(), exp_name=None):
        script = paper_grid.SCRIPTS[family, method]
        exp_name = exp_name or script
        print(f"{name} ...", flush=True)
        result = run_command(name, [sys.executable, REPO / f"{script}.py", *flags(family, method), "--exp-name",
                                    exp_name, *extra], out, args.timeout)
        result = read_run(result, run_folder(out, ENV_ID[family], exp_name), steps, device)
        report["checks"].append(result)
        print(f"  {'ok' if result['ok'] else 'FAILED: ' + '; '.join(result['problems'])} ({result['wall_s']} s, "
              f"{result.get('steps_per_s')} steps/s)", flush=True)
        return result

    # 3-4. Push-T first (no generated data needed), with resume, evaluate_checkpoint.py, bf16 and compile.
    base = {}
    for method in paper_grid.METHODS:
        base["pusht", method] = check(paper_grid.SCRIPTS["pusht", method], "pusht", method,
                                      ["--keep-checkpoints"] if method == "dit1dlnet" else [])
    first = base["pusht", "dit1dlnet"]
    if first["ok"]:
        folder = Path(first["run_dir"])
        shutil.copyfile(folder / "checkpoint.pt", out / "uninterrupted.pt")
        shutil.copyfile(folder / f"checkpoint_{steps // 2}.pt", out / "interrupted.pt")
        print("resume ...", flush=True)
        result = run_command("dit1dlnet_pusht --resume", [sys.executable, REPO / "dit1dlnet_pusht.py",
                                                          *flags("pusht", "dit1dlnet"), "--exp-name",
                                                          "dit1dlnet_pusht", "--resume",
                                                          out / "interrupted.pt"], out, args.timeout)
        result = read_run(result, folder, steps, device)
        if result["ok"]:
            identical, diff = same_weights(out / "uninterrupted.pt", folder / "checkpoint.pt")
            result["note"] = "(weights identical to the uninterrupted run)" if identical else \
                f"(weights differ from the uninterrupted run by up to {diff:.2e}: nondeterministic kernels)"
            if smoke and not identical:  # on the CPU resume is bit-exact (tests/test_*.py); on a GPU it need not be
                result["ok"], result["problems"] = False, ["resumed weights differ"]
        report["checks"].append(result)
        print(f"  {'ok' if result['ok'] else 'FAILED'} {result.get('note', '')}", flush=True)
        print("evaluate_checkpoint ...", flush=True)
        result = run_command("evaluate_checkpoint.py dit1dlnet_pusht", [
            sys.executable, REPO / "benchmarks" / "evaluate_checkpoint.py", folder / "checkpoint.pt",
            "--eval-episodes", episodes, "--num-envs", episodes, "--max-episode-steps", episode_steps,
            *(["--no-cuda", "--num-threads", "1"] if smoke else [])], out, args.timeout)
        evaluated = sorted((out / "runs").glob("pusht__dit1dlnet_pusht__*__eval"))
        problems = [] if result["rc"] == 0 else [f"exit {result['rc']}"]
        if not evaluated or json.loads((evaluated[-1] / "eval.json").read_text())["evaluations"][0]["step"] != steps:
            problems.append(f"no evaluate_checkpoint eval.json of step {steps}")
        result.update(ok=not problems, problems=problems, run_dir=str(evaluated[-1]) if evaluated else None)
        if problems:
            result["log_tail"] = log_tail(Path(result["log"]))
        report["checks"].append(result)
        print(f"  {'ok' if result['ok'] else 'FAILED'}", flush=True)
    bf16 = check("dit1dlnet_pusht --amp bf16", "pusht", "dit1dlnet", ["--amp", "bf16"], "dit1dlnet_pusht_bf16")
    compiled = check("dit1dlnet_pusht --compile", "pusht", "dit1dlnet",
                     ["--compile", "--compile-backend", "aot_eager" if smoke else "inductor"],
                     "dit1dlnet_pusht_compile")
    report["speedups"] = {name: r["steps_per_s"] / first["steps_per_s"] for name, r in
                          (("--amp bf16", bf16), ("--compile", compiled))
                          if r.get("steps_per_s") and first.get("steps_per_s")}

    # 3. robomimic and Kitchen, once their data is written.
    for name, (proc, log, start) in background.items():
        try:
            rc = proc.wait(timeout=max(1, args.timeout - (time.time() - start)))
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = "timeout"
        log.close()
        ok = rc == 0
        report["checks"].append({"name": name, "ok": ok, "problems": [] if ok else [f"exit {rc}"], "rc": rc,
                                 "wall_s": round(time.time() - start, 1), "log": log.name,
                                 "note": "(beside the Push-T checks: wall s is until they were done)",
                                 **({} if ok else {"log_tail": log_tail(Path(log.name))})})
    for family in ("robomimic", "kitchen"):
        for method in paper_grid.METHODS:
            base[family, method] = check(paper_grid.SCRIPTS[family, method], family, method)

    # 5. Table 4, measured by benchmarks/model_size_latency.py.
    print("Table 4 latency ...", flush=True)
    latency_json = out / "model_size_latency.json"
    latency = ["--smoke", "--repeats", "1", "--warmup", "0", "--eval-batch", "2", "--train-batch", "4", "--threads",
               "1"] if smoke else ["--cuda", "--repeats", "10", "--warmup", "3"]
    result = run_command("model_size_latency (Table 4)", [sys.executable, REPO / "benchmarks" / "model_size_latency.py",
                                                          "--configs", "lift-ph", *latency, "--out", latency_json],
                         out, args.timeout)
    result["ok"] = result["rc"] == 0 and latency_json.is_file()
    result["problems"] = [] if result["ok"] else [f"exit {result['rc']}"]
    if result["ok"]:
        measured = json.loads(latency_json.read_text())
        rows = measured["configs"]["lift-ph"]
        dit, unet = rows["DiT1dLnet"]["infer_b1_default_ms"], rows["UNet (Chi)"]["infer_b1_default_ms"]
        report["table4"] = {"device": measured["machine"]["device"], "rows": rows,
                            "paper": {"DiT1dLnet": (13.482, 0.203), "UNet (Chi)": (68.913, 0.405),
                                      "DiffusionBC (MLP sieve)": (0.834, 0.062)},
                            "ratio": dit / unet,
                            "paper_ratio": 0.203 / 0.405}
        if measured["machine"]["device"] == "CPU" and not smoke:
            result["ok"], result["problems"] = False, ["measured on the CPU, not the GPU"]
    else:
        result["log_tail"] = log_tail(Path(result["log"]))
    report["checks"].append(result)

    # 6. The projection, and the report.
    report["speed"] = {f"{family}/{method}": {k: r.get(k) for k in ("params_m", "steps_per_s", "eval_s")}
                       for (family, method), r in base.items()}
    report["projection"] = projection(base, args)
    report["failed"] = [c["name"] for c in report["checks"] if not c["ok"]]
    report["ok"] = not report["failed"]
    report["wall_s"] = round(time.time() - begin, 1)
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    (out / "report.md").write_text(markdown(report))
    print(markdown(report))
    print(f"wrote {out / 'report.md'} and {out / 'report.json'} ({report['wall_s']:.0f} s)")
    raise SystemExit(0 if report["ok"] else 1)
