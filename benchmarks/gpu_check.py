"""The first thing to run on a GPU: every script's CUDA path in minutes on one GPU, and the numbers that size
the paper's grid (benchmarks/paper_grid.py). It drives the nine scripts as subprocesses, with their flags only.

    python benchmarks/gpu_check.py --out docs/gpu_check              # on a CUDA machine: docs/gpu_check/report.md
    python benchmarks/gpu_check.py --out /tmp/g --deadline-s 540     # stop starting stages after 9 minutes
    python benchmarks/gpu_check.py --out /tmp/g --only resume table4 # a subset, and the stages it needs
    python benchmarks/gpu_check.py --cpu-smoke --out /tmp/smoke      # the same code paths, tiny, on a CPU (a test)

The stages, in order (in brackets: the stages whose output a stage needs; it is "not run" when one did not pass):
- device: name, memory, bf16 support, NCCL, and a timed bf16 matmul (torch.cuda.synchronize around it). Always run.
- pusht-data: the Push-T replay buffer where data/ or ../shared/data holds it (else a small synthetic one in its
  layout: code paths only). lift-data, kitchen-data: 2 generated Lift demos and 2 generated Kitchen demos in
  <out>/data; their generators start with the check and run beside the Push-T stages.
- dit1dlnet_pusht, diffusion_policy_unet, diffusion_bc [pusht-data], dit1dlnet_robomimic,
  diffusion_policy_unet_robomimic, diffusion_bc_robomimic [lift-data], dit1dlnet_kitchen,
  diffusion_policy_unet_kitchen, diffusion_bc_kitchen [kitchen-data]: each script at its default (the paper's)
  network and batch trains --steps steps on CUDA with --save-model and evaluates at half and at the end, each time
  --eval-episodes episodes stepped together for at most --episode-steps steps. It passes when it exits 0, its
  eval.json reaches the last step and its checkpoint's generator lives on the device. Its steps/s is taken between
  the two evaluations, so start-up and the first steps do not count.
- resume [dit1dlnet_pusht]: dit1dlnet_pusht.py resumed from its half-way checkpoint. Between its final checkpoint
  and the uninterrupted run's, what no kernel can change must be equal: the step, the generator's state bytes, the
  LR scheduler's state and the optimizer's step count of every parameter; the model and EMA weights must agree
  within --resume-atol (the largest difference is recorded; on the CPU they are bit-identical).
- evaluate-checkpoint [dit1dlnet_pusht]: benchmarks/evaluate_checkpoint.py on the final checkpoint.
- env-startup-pusht, env-startup-robomimic, env-startup-kitchen [that family's dit1dlnet run]: the evaluation's
  fixed cost, measured on its own: benchmarks/reevaluate_run.py evaluates the run's kept checkpoints in one process
  with --max-episode-steps 1; the last one's seconds (to 0.1 s), less its one chunk and its 5 batch-1 samples, are
  the start-up (and close) of the envs.
- amp-bf16, compile, compile-amp-bf16 [pusht-data]: dit1dlnet_pusht.py with --amp bf16, --compile (inductor), and both.
- table4: benchmarks/model_size_latency.py --cuda on lift-ph, the batch-1 chunk latency of the paper-size DiT1dLnet
  and UNet with 50 denoising passes (the paper: 0.203 s against 0.405 s on an RTX A6000).

Precision: every run gets --tf32 (TF32 matmuls and convolutions, the scripts' default; --no-tf32 here passes
--no-tf32), and Table 4's process is started with the same policy set (torch.backends.cuda.matmul.allow_tf32 and
torch.backends.cudnn.allow_tf32); the report records those two and torch.get_float32_matmul_precision() as they stood
at its end, and each run's tf32 as its eval.json records it.

The projected GPU-hours of one paper-recipe run of each task and method, and of the whole grid, from the runs here:
    train_h        = total_steps / steps_per_s / 3600
    s_per_env_step = (eval_s - startup_s - 5 * batch1_s) / episode_steps_here
    eval_h         = evaluations * (startup_s + 5 * batch1_s + ceil(episodes / envs) * episode_limit * s_per_env_step)
                     / 3600
    hours          = train_h + eval_h
total_steps is the run's --total-steps (paper_grid: 10^6); eval_s the seconds of the run's last evaluation here (its
envs stepped together, each env step one step of them all), batch1_s its batch-1 chunk latency (the scripts time 5
chunks after the rollout and record the median), startup_s the family's env-startup stage; episodes (50), envs
(paper_grid.EVAL_ENVS: 50 Push-T, 10 robomimic and Kitchen, also the envs stepped together here by default),
episode_limit (paper_grid.EPISODE_STEPS) and evaluations (10) the paper's protocol. Every episode is counted to its
limit: that is what an untrained policy does, so the evaluation part is an upper bound for trained ones, which end
episodes on success. Left out: the env workers' server that a process's first evaluation starts (seconds a run).
robomimic rows are costed at lift-ph's rates, ablations as DiT1dLnet.

The report, <out>/report.md and <out>/report.json, is rewritten (atomically) after every stage, so a check stopped
by a time limit, an error or Ctrl-C still leaves one. A failed stage is recorded with its exit code and the end of its
log, and the check goes on; it exits 1 when a stage failed (130 when interrupted). --deadline-s records the stages
not started before the deadline as not run, and caps each command's timeout by the time left. --cpu-smoke runs it
all on the CPU with the tests' tiny networks, 4 steps and 1-episode evaluations of 8 steps (robomimic and Kitchen
evaluated once, at the end), and --compile-backend aot_eager (inductor compiles for minutes on a CPU); its numbers
mean nothing.
"""
import json
import math
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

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
    eval_episodes: Optional[int] = None
    """episodes of each evaluation, all stepped together (default: the paper's envs of each family, 50 on Push-T and
    10 on robomimic and Kitchen, so that the seconds per env step are those of the paper's evaluation)"""
    episode_steps: int = 80
    """step limit of an evaluation episode here (the projection scales to each task's own limit)"""
    pusht_path: Optional[str] = None
    """the Push-T replay buffer (default: data/ or ../shared/data, else a synthetic one)"""
    timeout: int = 300
    """seconds allowed to each command"""
    deadline_s: Optional[float] = None
    """seconds from the start after which no stage starts (those left are recorded as not run); each command's timeout
    is capped by the time left"""
    only: List[str] = field(default_factory=list)
    """run only these stages and the stages they need: device, pusht-data, dit1dlnet_pusht, diffusion_policy_unet,
    diffusion_bc, resume, evaluate-checkpoint, env-startup-pusht, amp-bf16, compile, compile-amp-bf16, lift-data,
    dit1dlnet_robomimic, diffusion_policy_unet_robomimic, diffusion_bc_robomimic, env-startup-robomimic, kitchen-data,
    dit1dlnet_kitchen, diffusion_policy_unet_kitchen, diffusion_bc_kitchen, env-startup-kitchen, table4"""
    tf32: bool = True
    """the precision policy of every run and of Table 4: TF32 matmuls and convolutions (the scripts' default), or
    --no-tf32 for full fp32"""
    resume_atol: Optional[float] = None
    """largest difference of a model or EMA weight allowed between the resumed and the uninterrupted run (default: 0
    on the CPU, where resuming is bit-exact; 1e-4 on a GPU, for nondeterministic kernels: a resume that loses a state
    moves weights by up to the summed learning rate of the resumed steps, about 3e-3 at --steps 200)"""


# Every stage, in the order it runs, with the stages whose output it needs (the docstring says what each does).
STAGES = {
    "device": [], "pusht-data": [],
    "dit1dlnet_pusht": ["pusht-data"], "diffusion_policy_unet": ["pusht-data"], "diffusion_bc": ["pusht-data"],
    "resume": ["dit1dlnet_pusht"], "evaluate-checkpoint": ["dit1dlnet_pusht"], "env-startup-pusht": ["dit1dlnet_pusht"],
    "amp-bf16": ["pusht-data"], "compile": ["pusht-data"], "compile-amp-bf16": ["pusht-data"],
    "lift-data": [], "dit1dlnet_robomimic": ["lift-data"], "diffusion_policy_unet_robomimic": ["lift-data"],
    "diffusion_bc_robomimic": ["lift-data"], "env-startup-robomimic": ["dit1dlnet_robomimic"],
    "kitchen-data": [], "dit1dlnet_kitchen": ["kitchen-data"], "diffusion_policy_unet_kitchen": ["kitchen-data"],
    "diffusion_bc_kitchen": ["kitchen-data"], "env-startup-kitchen": ["dit1dlnet_kitchen"],
    "table4": []}
TRAINING = {script: family_method for family_method, script in paper_grid.SCRIPTS.items()}  # the nine runs
# dit1dlnet_pusht.py's speed flags, each against its default run
PUSHT_VARIANTS = {"amp-bf16": ["--amp", "bf16"], "compile": ["--compile"],
                  "compile-amp-bf16": ["--compile", "--amp", "bf16"]}
ENV_ID = {"pusht": "pusht", "robomimic": "lift-ph", "kitchen": "kitchen-complete"}  # the benchmark each trains on
# --cpu-smoke: the tests' tiny networks (tests/conftest.py NET_TINY; 3 DDPM steps on robomimic and Kitchen as there)
DIT_TINY = ["--d-model", "32", "--n-heads", "4", "--n-dit-blocks", "1", "--n-res-blocks", "1", "--n-groups", "4"]
UNET_TINY = ["--down-dims", "16", "32", "64", "--step-embed-dim", "32", "--obs-embed-dim", "32", "--n-groups", "4"]
DBC_TINY = ["--embed-dim", "16", "--hidden-dim", "32", "--diffusion-steps", "5", "--extra-sample-steps", "2"]
TINY = {"dit1dlnet": DIT_TINY, "unet": UNET_TINY, "dbc": DBC_TINY}
BATCH1_SAMPLES = 5  # the scripts' evaluate times 5 batch-1 chunks after the rollout (eval.json: the median of 4)
# Table 4's process: the precision policy is set before benchmarks/model_size_latency.py runs, and the values in
# force when it ends are printed for the report. Arguments: --tf32 or --no-tf32, then the tool and its flags.
POLICY_WRAPPER = """import json, runpy, sys, torch
tf32 = sys.argv[1] == "--tf32"
torch.backends.cuda.matmul.allow_tf32 = tf32
torch.backends.cudnn.allow_tf32 = tf32
sys.argv = sys.argv[2:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
finally:
    print("precision policy:", json.dumps({
        "torch.backends.cuda.matmul.allow_tf32": torch.backends.cuda.matmul.allow_tf32,
        "torch.backends.cudnn.allow_tf32": torch.backends.cudnn.allow_tf32,
        "torch.get_float32_matmul_precision()": torch.get_float32_matmul_precision()}), flush=True)
"""


@dataclass
class Check:
    """What the stages share: the settings, the inputs they found and every stage's result so far."""
    args: Args
    out: Path
    device: str
    steps: int
    episode_steps: int
    width: dict  # family -> episodes of an evaluation here, all stepped together
    begin: float
    report: dict
    results: dict = field(default_factory=dict)  # stage -> its result
    dataset: dict = field(default_factory=dict)  # family -> its data flags
    background: dict = field(default_factory=dict)  # data stage -> (generator process, log file, start time)

    @property
    def policy_flag(self) -> str:
        return "--tf32" if self.args.tf32 else "--no-tf32"

    def time_left(self) -> float:
        if self.args.deadline_s is None:
            return math.inf
        return self.args.deadline_s - (time.time() - self.begin)


def read_log(path) -> str:
    try:
        return Path(path).read_text(errors="replace")
    except OSError:
        return ""


def log_tail(path, lines: int = 20) -> str:
    return "\n".join(read_log(path).splitlines()[-lines:])


def has_flag(path: Path, name: str) -> bool:
    """Whether a script's Args has this field (tyro's --name / --no-name)."""
    return re.search(rf"^    {name}: ", path.read_text(), re.M) is not None


def run_command(c: Check, name: str, cmd: list) -> dict:
    """Run one command in <out> (its run folder lands in <out>/runs/), output to <out>/logs/<name>.log, for at most
    --timeout seconds or the time left before the deadline."""
    log_path = c.out / "logs" / f"{name}.log"
    timeout = min(c.args.timeout, c.time_left())
    start = time.time()
    with open(log_path, "w") as log:
        log.write(" ".join(map(str, cmd)) + "\n")
        log.flush()
        try:
            rc = subprocess.run(list(map(str, cmd)), cwd=c.out, stdout=log, stderr=subprocess.STDOUT, timeout=timeout,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
            problems = [] if rc == 0 else [f"exit {rc}"]
        except subprocess.TimeoutExpired:
            rc = "timeout"
            problems = [f"stopped at the deadline (--deadline-s {c.args.deadline_s})" if timeout < c.args.timeout
                        else f"timed out after {c.args.timeout} s (--timeout)"]
    return {"command": " ".join(map(str, cmd)), "rc": rc, "problems": problems, "wall_s": round(time.time() - start, 1),
            "log": str(log_path)}


def read_eval_json(folder) -> dict:
    """A run folder's eval.json, its evaluations by step; empty when the run wrote no readable one."""
    try:
        saved = json.loads((Path(folder) / "eval.json").read_text())
        saved["evaluations"] = sorted(saved["evaluations"], key=lambda e: e["step"])
        return saved
    except (OSError, TypeError, ValueError, KeyError):
        return {"evaluations": []}


def newest(out: Path, pattern: str, since: float) -> Optional[Path]:
    """The newest run folder written since the stage started (an --out used before holds older ones)."""
    folders = sorted(p for p in (out / "runs").glob(pattern) if p.stat().st_mtime >= since - 1)
    return folders[-1] if folders else None


def ran_to_limit(evaluation: dict, family: str) -> bool:
    """Whether an episode of this evaluation ran to the step limit, so that the evaluation took exactly that many env
    steps (its episodes are stepped together until the last one ends). An episode ends early on success (Push-T,
    robomimic), with all 7 tasks done (Kitchen) or with a simulator error."""
    errors = {str(seed) for seed in evaluation.get("errors", {})}
    for i, seed in enumerate(evaluation["seeds"]):
        done = len(evaluation["tasks"][i]) == 7 if family == "kitchen" else evaluation["successes"][i]
        if not done and str(seed) not in errors:
            return True
    return False


def read_run(c: Check, result: dict, folder: Optional[Path], family: str) -> dict:
    """What a finished run's eval.json, checkpoint and log tell: steps/s between its last two evaluations, the
    seconds, batch-1 latency and extent of its last evaluation, its parameters and the device of its checkpoint."""
    import torch

    result["run_dir"] = str(folder) if folder else None
    match = re.search(r"(\w+): ([\d.]+)M parameters", read_log(result["log"]))
    result["params_m"] = float(match.group(2)) if match else None
    saved = read_eval_json(folder)
    evaluations = saved["evaluations"]
    result["run_info"] = saved.get("run")  # device, tf32, amp, compile as the run set them
    if result["run_info"] and result["run_info"].get("tf32") != c.args.tf32:
        result["problems"].append(f"the run's tf32 is {result['run_info'].get('tf32')}, not {c.args.tf32}")
    if not evaluations or evaluations[-1]["step"] != c.steps:
        result["problems"].append(f"eval.json does not reach step {c.steps}")
    else:
        a, b = evaluations[-2] if len(evaluations) > 1 else {"step": 0, "train_seconds": 0.0}, evaluations[-1]
        seconds = b["train_seconds"] - a["train_seconds"]
        result["steps_per_s"] = round((b["step"] - a["step"]) / seconds, 2) if seconds > 0 else None
        result["eval_s"] = b["eval_seconds"]
        result["inference_ms_batch1"] = b.get("inference_ms_batch1")
        result["inference_ms_batch"] = b.get("inference_ms_batch")
        result["eval_ran_to_limit"] = ran_to_limit(b, family)
    checkpoint = folder / "checkpoint.pt" if folder else None
    if checkpoint is None or not checkpoint.is_file():
        result["problems"].append("no checkpoint.pt")
    else:
        saved = torch.load(checkpoint, map_location="cpu", weights_only=False, mmap=True)
        result["device"] = saved["rng"]["generator_device"]
        if result["device"] != c.device:
            result["problems"].append(f"trained on {result['device']}, not {c.device}")
    return result


def same(a, b) -> bool:
    """Exact equality of two saved states (tensors, dicts, lists and plain values)."""
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape and \
            a.dtype == b.dtype and torch.equal(a.cpu(), b.cpu())
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(same, a, b))
    return a == b


def compare_checkpoints(uninterrupted, resumed, atol: float) -> dict:
    """A resumed run's final checkpoint against the uninterrupted run's. What no kernel can change must be equal: the
    step, the generator's state bytes, the LR scheduler's state and the optimizer's step count of every parameter.
    The model and EMA weights must agree within `atol` (nondeterministic GPU kernels; 0 on the CPU)."""
    import torch

    x, y = (torch.load(p, map_location="cpu", weights_only=False) for p in (uninterrupted, resumed))
    problems = []
    if x["step"] != y["step"]:
        problems.append(f"step {y['step']}, not {x['step']}")
    if not same(x["rng"]["generator"], y["rng"]["generator"]):
        problems.append("the generator's state differs")
    if not same(x["lr_scheduler"], y["lr_scheduler"]):
        problems.append("the LR scheduler's state differs")
    counts = [{i: float(s["step"]) for i, s in ckpt["optimizer"]["state"].items()} for ckpt in (x, y)]
    if counts[0] != counts[1]:
        problems.append("the optimizer's step counts differ")
    max_abs_diff = {}
    for part in ("model", "ema"):
        if x[part].keys() != y[part].keys() or any(x[part][k].shape != y[part][k].shape for k in x[part]):
            problems.append(f"the {part} weights have other names or shapes")
            continue
        max_abs_diff[part] = max(((x[part][k].double() - y[part][k].double()).abs().max().item()
                                  for k in x[part] if x[part][k].numel()), default=0.0)
        if max_abs_diff[part] > atol:
            problems.append(f"the {part} weights differ by up to {max_abs_diff[part]:.3g} (tolerance {atol:g})")
    return {"step": [x["step"], y["step"]], "max_abs_diff": max_abs_diff, "atol": atol, "problems": problems}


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
        return Path(given).resolve()
    for root in (Path.cwd() / "data", Path.cwd().parent / "shared" / "data", REPO / "data",
                 REPO.parent / "shared" / "data"):
        if (root / "pusht" / "pusht_cchi_v7_replay.zarr").exists():
            return root / "pusht" / "pusht_cchi_v7_replay.zarr"
    return None


def run_flags(c: Check, family: str, method: str) -> list:
    """A run's flags here: its data, the check's steps and evaluations, the precision policy (and tiny on the CPU)."""
    steps, width, smoke = c.steps, c.width[family], c.args.cpu_smoke
    common = ["--seed", "0", "--total-steps", steps, "--eval-every", steps // 2, "--eval-episodes", width,
              "--num-envs", width, "--max-episode-steps", c.episode_steps, "--save-model",
              # a loss read (a CUDA sync) at each evaluation step, so the timed segment ends with its GPU work done
              "--log-every", math.gcd(10, steps // 2), c.policy_flag]
    if smoke:
        common += ["--no-cuda", "--num-threads", "1", "--batch-size", "8"]
    tiny = TINY[method] + (["--diffusion-steps", "3"] if family != "pusht" and method != "dbc" else [])
    # the CPU smoke evaluates robomimic and Kitchen once (their env processes start in seconds on a CPU)
    once = ["--eval-every", steps] if smoke and family != "pusht" else []
    return paper_grid.merge_flags([str(x) for x in [*c.dataset[family], *common, *(tiny if smoke else [])]],
                                  [str(x) for x in once])


def eval_flags(c: Check, family: str, episode_steps: int) -> list:
    width = c.width[family]
    return [str(x) for x in ["--eval-episodes", width, "--num-envs", width, "--max-episode-steps", episode_steps,
                             *(["--no-cuda", "--num-threads", "1"] if c.args.cpu_smoke else []),
                             c.policy_flag]]


def train(c: Check, name: str, family: str, method: str, extra=(), exp_name: Optional[str] = None) -> dict:
    script = paper_grid.SCRIPTS[family, method]
    exp_name = exp_name or script
    keep = ["--keep-checkpoints"] if method == "dit1dlnet" and not extra else []  # for resume and env-startup
    start = time.time()
    result = run_command(c, name, [sys.executable, REPO / f"{script}.py", *run_flags(c, family, method), "--exp-name",
                                   exp_name, *keep, *extra])
    return read_run(c, result, newest(c.out, f"{ENV_ID[family]}__{exp_name}__0__*[0-9]", start), family)


def stage_resume(c: Check) -> dict:
    folder = Path(c.results["dit1dlnet_pusht"]["run_dir"])
    shutil.copyfile(folder / "checkpoint.pt", c.out / "uninterrupted.pt")
    shutil.copyfile(folder / f"checkpoint_{c.steps // 2}.pt", c.out / "interrupted.pt")
    result = run_command(c, "resume", [sys.executable, REPO / "dit1dlnet_pusht.py",
                                       *run_flags(c, "pusht", "dit1dlnet"), "--exp-name", "dit1dlnet_pusht",
                                       "--keep-checkpoints", "--resume", c.out / "interrupted.pt"])
    result = read_run(c, result, folder, "pusht")  # a resumed run goes on in its own folder
    if result["rc"] == 0 and (folder / "checkpoint.pt").is_file():
        atol = c.args.resume_atol if c.args.resume_atol is not None else 0.0 if c.args.cpu_smoke else 1e-4
        result["comparison"] = compare_checkpoints(c.out / "uninterrupted.pt", folder / "checkpoint.pt", atol)
        result["problems"] += result["comparison"]["problems"]
    return result


def stage_evaluate_checkpoint(c: Check) -> dict:
    checkpoint = Path(c.results["dit1dlnet_pusht"]["run_dir"]) / "checkpoint.pt"
    start = time.time()
    result = run_command(c, "evaluate-checkpoint", [sys.executable, REPO / "benchmarks" / "evaluate_checkpoint.py",
                                                    checkpoint, *eval_flags(c, "pusht", c.episode_steps)])
    folder = newest(c.out, "pusht__dit1dlnet_pusht__0__*__eval", start)
    evaluations = read_eval_json(folder)["evaluations"]
    if not evaluations or evaluations[0]["step"] != c.steps:
        result["problems"].append(f"no evaluate_checkpoint.py eval.json of step {c.steps}")
    result["run_dir"] = str(folder) if folder else None
    return result


def stage_env_startup(c: Check, name: str, family: str) -> dict:
    """The fixed cost of an evaluation: its envs' start-up (and close), from evaluations of 1 step."""
    script = paper_grid.SCRIPTS[family, "dit1dlnet"]
    run = c.results[script]["run_dir"]
    start = time.time()
    result = run_command(c, name, [sys.executable, REPO / "benchmarks" / "reevaluate_run.py", run, "--tag", "startup",
                                   "--flags=" + " ".join(eval_flags(c, family, 1))])
    folder = newest(c.out, f"{ENV_ID[family]}__{script}-startup__0__*", start)
    evaluations = read_eval_json(folder)["evaluations"]
    result["run_dir"] = str(folder) if folder else None
    if not evaluations:
        result["problems"].append("no reevaluate_run.py eval.json")
        return result
    # The first evaluation in a process also starts the env workers' server (and first kernels); a run's later
    # evaluations are like the last one here.
    fixed = [e["eval_seconds"] - e["inference_ms_batch"] / 1000 - BATCH1_SAMPLES * e["inference_ms_batch1"] / 1000
             for e in evaluations]
    result["startup_s"] = round(max(0.0, fixed[-1]), 3)
    result["startup_first_s"] = round(max(0.0, fixed[0]), 3)
    result["note"] = f"start-up {result['startup_s']} s an evaluation (the first in a process: " \
                     f"{result['startup_first_s']} s)"
    return result


def stage_data(c: Check, name: str) -> dict:
    """Wait for a data generator started with the check."""
    proc, log, start = c.background.pop(name)
    allowed = c.args.timeout - (time.time() - start)
    try:
        rc = proc.wait(timeout=max(0.0, min(allowed, c.time_left())))
        problems = [] if rc == 0 else [f"exit {rc}"]
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        rc = "timeout"
        problems = [f"stopped at the deadline (--deadline-s {c.args.deadline_s})" if c.time_left() < allowed
                    else f"timed out after {c.args.timeout} s (--timeout)"]
    log.close()
    return {"rc": rc, "problems": problems, "wall_s": round(time.time() - start, 1), "log": log.name,
            "note": "(beside the Push-T stages: wall s is from the start)"}


def stage_table4(c: Check) -> dict:
    latency_json = c.out / "model_size_latency.json"
    tool = REPO / "benchmarks" / "model_size_latency.py"
    flags = ["--smoke", "--repeats", "1", "--warmup", "0", "--eval-batch", "2", "--train-batch", "4", "--threads",
             "1"] if c.args.cpu_smoke else ["--cuda", "--repeats", "10", "--warmup", "3"]
    # Table 4 is the paper-size networks, eager; the flags the tool has for these and for the policy, where it has them
    flags += (["--sizes", "paper"] if has_flag(tool, "sizes") else []) + \
        (["--no-compile"] if has_flag(tool, "compile") else []) + ([c.policy_flag] if has_flag(tool, "tf32") else [])
    result = run_command(c, "table4", [sys.executable, "-c", POLICY_WRAPPER, c.policy_flag, tool, "--configs",
                                       "lift-ph", *flags, "--out", latency_json])
    match = re.search(r"^precision policy: (.*)$", read_log(result["log"]), re.M)
    if match:
        c.report["precision"]["table4"] = json.loads(match.group(1))
    if result["rc"] != 0 or not latency_json.is_file():
        result["problems"].append("no model_size_latency.json")
        return result
    measured = json.loads(latency_json.read_text())
    rows = measured["configs"]["lift-ph"]
    dit, unet = rows["DiT1dLnet"]["infer_b1_default_ms"], rows["UNet (Chi)"]["infer_b1_default_ms"]
    c.report["table4"] = {"device": measured["machine"]["device"], "rows": rows,
                          "paper": {"DiT1dLnet": (13.482, 0.203), "UNet (Chi)": (68.913, 0.405),
                                    "DiffusionBC (MLP sieve)": (0.834, 0.062)},  # (M parameters, s)
                          "ratio": dit / unet, "paper_ratio": 0.203 / 0.405}
    if measured["machine"]["device"] == "CPU" and not c.args.cpu_smoke:
        result["problems"].append("measured on the CPU, not the GPU")
    return result


def run_stage(c: Check, name: str) -> dict:
    if name == "device":
        c.report["device"] = device_report(c.args.cpu_smoke)
        return {"problems": [], "note": c.report["device"]["matmul"]}
    if name == "pusht-data":
        pusht = find_pusht(c.args.pusht_path)
        if pusht is not None and not pusht.exists():
            return {"problems": [f"--pusht-path {pusht} does not exist"]}
        if pusht is None:
            pusht = c.out / "data" / "pusht_synthetic.zarr"
            write_pusht_zarr(pusht)
            c.report["pusht_data"] = f"synthetic ({pusht}; no pusht_cchi_v7_replay.zarr in data/ or ../shared/data)"
        else:
            c.report["pusht_data"] = str(pusht)
        c.dataset["pusht"] = ["--dataset-path", pusht]
        return {"problems": [], "note": c.report["pusht_data"]}
    if name in c.background:
        return stage_data(c, name)
    if name in ("lift-data", "kitchen-data"):
        return {"problems": [], "note": "(already there)"}
    if name in TRAINING:
        return train(c, name, *TRAINING[name])
    if name == "resume":
        return stage_resume(c)
    if name == "evaluate-checkpoint":
        return stage_evaluate_checkpoint(c)
    if name.startswith("env-startup-"):
        return stage_env_startup(c, name, name[len("env-startup-"):])
    if name in PUSHT_VARIANTS:
        extra = PUSHT_VARIANTS[name]
        if "--compile" in extra:
            extra = extra + ["--compile-backend", "aot_eager" if c.args.cpu_smoke else "inductor"]
        return train(c, name, "pusht", "dit1dlnet", extra, f"dit1dlnet_pusht_{name.replace('-', '_')}")
    return stage_table4(c)


def projection(c: Check) -> dict:
    """GPU-hours of one paper-recipe run per (task, method), and of the grid (the formula in this file's docstring),
    from the stages that passed."""
    per_run = {}
    for row, (family, _) in paper_grid.ROWS.items():
        startup = c.results.get(f"env-startup-{family}", {})
        for method in paper_grid.METHODS:
            r = c.results.get(paper_grid.SCRIPTS[family, method], {})
            if r.get("status") != "passed" or not r.get("steps_per_s"):
                continue
            notes = []
            if startup.get("status") == "passed":
                startup_s = startup["startup_s"]
            else:
                startup_s = 0.0
                notes.append("env start-up not measured: inside the seconds per env step (an over-estimate)")
            batch1_s = r["inference_ms_batch1"] / 1000
            rollout_s = r["eval_s"] - startup_s - BATCH1_SAMPLES * batch1_s
            if rollout_s < 0:
                notes.append("the evaluation took less than its start-up and batch-1 chunks (noise): 0 s per env step")
            s_per_env_step = max(0.0, rollout_s) / c.episode_steps
            if not r["eval_ran_to_limit"]:
                notes.append("every episode here ended early, in fewer env steps than counted: the seconds per env "
                             "step are a lower bound")
            envs = paper_grid.EVAL_ENVS[family]
            if c.width[family] != envs:
                notes.append(f"seconds per env step measured with {c.width[family]} envs, the paper steps {envs}")
            env_steps = math.ceil(paper_grid.EVAL_EPISODES / envs) * paper_grid.EPISODE_STEPS[row]
            eval_s = paper_grid.EVALUATIONS * (startup_s + BATCH1_SAMPLES * batch1_s + env_steps * s_per_env_step)
            per_run[f"{row}/{method}"] = {"steps_per_s": r["steps_per_s"], "s_per_env_step": s_per_env_step,
                                          "startup_s": startup_s, "batch1_s": batch1_s,
                                          "env_steps_per_evaluation": env_steps, "eval_h": eval_s / 3600,
                                          "notes": notes}
    grid, costs, totals = paper_grid.build_grid("paper"), [], {}
    for run in grid:
        cost = per_run.get(f"{run.row}/{run.method}")
        costs.append(cost and {"train_h": run.total_steps / cost["steps_per_s"] / 3600, "eval_h": cost["eval_h"]})
        if cost and run.variant == "full" and run.seed == 0:
            cost.update(total_steps=run.total_steps, train_h=costs[-1]["train_h"],
                        hours=costs[-1]["train_h"] + cost["eval_h"])
    for label, chosen in (("Table 1 (and 2)", lambda run: run.variant == "full"),
                          ("Table 3 ablations", lambda run: run.variant != "full"), ("whole grid", lambda run: True)):
        picked = [cost for run, cost in zip(grid, costs) if chosen(run)]
        totals[label] = {"runs": len(picked), "costed": sum(cost is not None for cost in picked),
                         "gpu_hours": round(sum(x["train_h"] + x["eval_h"] for x in picked if x), 1),
                         "train_gpu_hours": round(sum(x["train_h"] for x in picked if x), 1)}
    return {"per_run": per_run, "totals": totals}


FORMULA = ("train_h = total_steps / steps_per_s / 3600; s_per_env_step = (eval_s - startup_s - 5 * batch1_s) / "
           "episode_steps_here; eval_h = 10 * (startup_s + 5 * batch1_s + ceil(50 / envs) * episode_limit * "
           "s_per_env_step) / 3600")


def markdown(report: dict) -> str:
    d = report.get("device") or {}
    counts = report["counts"]
    state = {"running": "RUNNING (this report is rewritten after every stage)", "done": "done",
             "interrupted": f"INTERRUPTED ({report.get('interrupted')})"}[report["state"]]
    lines = [f"# GPU check{' (CPU SMOKE: code paths only, the numbers mean nothing)' if report['cpu_smoke'] else ''}",
             "", f"`{report['command']}` on {d.get('device', 'an unrecorded device')}"
             + (f" ({d['memory_gib']} GiB, compute {d['capability']}, CUDA {d['cuda']}, bf16 {d['bf16_supported']}, "
                f"NCCL {d['nccl_available']})" if 'cuda' in d else "")
             + (f", torch {d['torch']}, {d['gpus']} GPU(s), {d['cpu_count']} CPUs; {d['matmul']}" if d else "")
             + f". {report['steps']} training steps a run, evaluated at {report['steps'] // 2} and {report['steps']}, "
             f"each time on episodes of at most {report['episode_steps']} steps, all stepped together "
             f"({', '.join(f'{k} {v}' for k, v in report['eval_width'].items())}). Push-T data: "
             f"{report.get('pusht_data', '-')}. {report['wall_s']:.0f} s so far, {state}.", "",
             f"**{counts['passed']} passed, {counts['failed']} failed, {counts['not run']} not run"
             + (f", {counts['pending']} pending" if counts.get("pending") else "")
             + (f": FAILED {', '.join(report['failed'])}" if report["failed"] else "") + ".**", "",
             f"Precision: {report['precision']['policy']}.", "",
             "| stage | result | params (M) | steps/s | s per evaluation | ms per chunk, batch 1 | wall s |",
             "|---|---|---|---|---|---|---|"]
    for s in report["stages"]:
        if s["status"] in ("not run", "pending"):
            result = f"{s['status']}: {s['reason']}" if s.get("reason") else s["status"]
        else:
            result = "passed" if s["status"] == "passed" else f"FAILED: {'; '.join(s['problems'])}"
        batch1 = s.get("inference_ms_batch1")
        lines.append(f"| {s['name']} | {result}{(' ' + s['note']) if s.get('note') else ''} | "
                     f"{s.get('params_m') or '-'} | {s.get('steps_per_s') or '-'} | {s.get('eval_s', '-')} | "
                     f"{round(batch1, 1) if batch1 else '-'} | {s.get('wall_s', '-')} |")
    for s in report["stages"]:
        if s["status"] == "failed":
            lines += ["", f"### {s['name']}: FAILED (exit {s.get('rc', '-')}; {s.get('log', 'no log')})", "",
                      "```", s.get("log_tail") or "(no output)", "```"]
    resume = next((s.get("comparison") for s in report["stages"] if s["name"] == "resume"), None)
    if resume:
        lines += ["", "## Resume", "", f"The resumed run's final checkpoint against the uninterrupted run's (step "
                  f"{resume['step'][1]} against {resume['step'][0]}): step, generator state, LR scheduler state and "
                  "the optimizer's step counts must be equal; the weights within the tolerance. Largest weight "
                  "difference: " + ", ".join(f"{k} {v:.3g}" for k, v in resume["max_abs_diff"].items())
                  + f"; tolerance {resume['atol']:g}. "
                  + ("All equal." if not resume["problems"] else "MISMATCH: " + "; ".join(resume["problems"]) + ".")]
    p = report["precision"]
    recorded = {}  # what each run's eval.json says it set
    for s in report["stages"]:
        if s.get("run_info"):
            recorded.setdefault(f"tf32 {s['run_info'].get('tf32')}", []).append(s["name"])
    lines += ["", "## Precision policy", "", f"The policy: {p['policy']}, passed to every run. As the runs' eval.json "
              "record it: " + ("; ".join(f"{k} ({', '.join(v)})" for k, v in recorded.items()) or "no run yet") + "."]
    if p.get("table4"):
        lines += ["Table 4's process: " + ", ".join(f"`{k}` = {v}" for k, v in p["table4"].items()) + "."]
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
    proj = report.get("projection")
    if proj and proj.get("per_run"):
        lines += ["", "## Projected cost of the paper's recipe", "", FORMULA + ".", "",
                  "steps/s of each family's run above (robomimic from lift-ph), without --amp or --compile; eval_s, "
                  "batch1_s of its last evaluation; startup_s from env-startup-<family>; envs (50 Push-T, 10 "
                  "robomimic and Kitchen) and episode_limit (paper_grid.EPISODE_STEPS) the paper's. Every episode is "
                  "counted to its limit, as an untrained policy runs: the evaluation part is an upper bound for "
                  "trained policies. Ablations costed as DiT1dLnet.", "",
                  "| run here | steps/s | s per env step | start-up s | batch-1 chunk s | env steps an evaluation "
                  "(paper) |", "|---|---|---|---|---|---|"]
        for key, x in proj["per_run"].items():
            if key.split("/")[0] in ("pusht", "lift-ph", "relay-kitchen"):  # the three measured; other rows share
                lines.append(f"| {key} | {x['steps_per_s']} | {x['s_per_env_step']:.4g} | {x['startup_s']} | "
                             f"{x['batch1_s']:.3g} | {x['env_steps_per_evaluation']} |")
        header = " | ".join(f"{paper_grid.METHODS[m]} h/run (train + eval)" for m in paper_grid.METHODS)
        lines += ["", f"| task | {header} |", "|---|---|---|---|"]
        for row in paper_grid.ROWS:
            cells = [proj["per_run"].get(f"{row}/{m}") for m in paper_grid.METHODS]
            lines.append(f"| {row} | " + " | ".join(f"{x['hours']:.1f} ({x['train_h']:.1f} + {x['eval_h']:.1f})"
                                                   if x else "-" for x in cells) + " |")
        lines.append("")
        for label, t in proj["totals"].items():
            missing = "" if t["costed"] == t["runs"] else f"; only {t['costed']} costed (a stage did not pass)"
            lines.append(f"- {label}: {t['runs']} runs, **{t['gpu_hours']:.0f} GPU-hours** "
                         f"({t['train_gpu_hours']:.0f} of them training){missing}")
        notes = {}
        for key, x in proj["per_run"].items():
            for note in x["notes"]:
                notes.setdefault(note, []).append(key)
        lines += [f"- {note} ({', '.join(keys)})" for note, keys in notes.items()]
        if report.get("speedups"):
            lines += ["- dit1dlnet_pusht.py steps/s against its default run: " + ", ".join(
                f"{k} x{v:.2f}" for k, v in report["speedups"].items()) + " (the grid's runs take them after `--`)"]
    return "\n".join(lines) + "\n"


def write_report(c: Check, state: str):
    """report.json and report.md from the stages so far, each written to a temp file, then moved into place."""
    report = c.report
    report["state"] = state
    report["wall_s"] = round(time.time() - c.begin, 1)
    report["stages"] = [{"name": name, **c.results.get(name, {"status": "pending"})} for name in STAGES]
    report["counts"] = {status: sum(s["status"] == status for s in report["stages"])
                        for status in ("passed", "failed", "not run", "pending")}
    report["failed"] = [s["name"] for s in report["stages"] if s["status"] == "failed"]
    report["ok"] = not report["failed"]
    first = c.results.get("dit1dlnet_pusht", {}).get("steps_per_s")
    report["speedups"] = {" ".join(flags): c.results[name]["steps_per_s"] / first
                          for name, flags in PUSHT_VARIANTS.items()
                          if first and c.results.get(name, {}).get("steps_per_s")}
    try:
        report["projection"] = projection(c)
    except Exception:  # a report with the stages is worth more than a projection
        report["projection"] = {"error": traceback.format_exc(limit=3)}
    try:
        text = markdown(report)
    except Exception:
        text = f"# GPU check\n\nreport.md failed to render; report.json holds the results.\n\n```\n" \
               f"{traceback.format_exc(limit=3)}```\n"
    for path, content in ((c.out / "report.json", json.dumps(report, indent=2, default=str)),
                          (c.out / "report.md", text)):
        temp = path.with_name(path.name + ".tmp")
        temp.write_text(content)
        os.replace(temp, path)


def interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)  # SIGTERM (a time limit, kill): the finally below reports


if __name__ == "__main__":
    begin = time.time()  # --deadline-s counts from here
    args = tyro.cli(Args)
    unknown = [name for name in args.only if name not in STAGES]
    if unknown:
        print(f"error: --only {' '.join(unknown)}: no such stage; the stages are {', '.join(STAGES)}", file=sys.stderr)
        raise SystemExit(2)
    import torch

    if not args.cpu_smoke and not torch.cuda.is_available():
        print("error: no CUDA device is visible; run this on a GPU machine, or pass --cpu-smoke to check the code "
              "paths on the CPU", file=sys.stderr)
        raise SystemExit(2)
    out = Path(args.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "data").mkdir(exist_ok=True)
    smoke = args.cpu_smoke
    steps, episode_steps = (4, 8) if smoke else (args.steps, args.episode_steps)
    width = {family: 1 if smoke else args.eval_episodes or paper_grid.EVAL_ENVS[family] for family in ENV_ID}
    policy = "--tf32 (TF32 matmuls and convolutions)" if args.tf32 else "--no-tf32 (full fp32 matmuls and convolutions)"
    report = {"command": " ".join(["python", "benchmarks/gpu_check.py", *sys.argv[1:]]), "out": args.out,
              "cpu_smoke": smoke, "steps": steps, "episode_steps": episode_steps, "eval_width": width,
              "deadline_s": args.deadline_s, "only": args.only,
              "precision": {"policy": policy}}
    c = Check(args, out, "cpu" if smoke else "cuda", steps, episode_steps, width, begin, report)
    selected = set(STAGES)
    if args.only:  # the named stages, and the stages they need
        selected, todo = {"device"}, list(args.only)
        while todo:
            name = todo.pop()
            if name not in selected:
                selected.add(name)
                todo += STAGES[name]

    # The data generators start now and run beside the Push-T stages; lift-data and kitchen-data wait for them.
    lift = out / "data" / "lift-ph" / "low_dim_v15.hdf5"
    kitchen = out / "data" / "kitchen-complete"
    c.dataset.update(robomimic=["--env-id", "lift-ph", "--dataset-path", lift],
                     kitchen=["--env-id", "kitchen-complete", "--dataset-path", kitchen])
    generators = {"lift-data": (lift, [REPO / "scripts" / "generate_robomimic_demos.py", "--task", "lift",
                                       "--num-demos", "2", "--out", lift]),
                  "kitchen-data": (kitchen / "data" / "main_data.hdf5", [
                      REPO / "scripts" / "generate_kitchen_demos.py", "--dataset", "complete", "--num-demos", "2",
                      "--tasks", "light switch", "--out", kitchen])}
    for name, (made, cmd) in generators.items():
        if name in selected and not made.exists():
            log = open(out / "logs" / f"{name}.log", "w")
            c.background[name] = (subprocess.Popen([sys.executable, *map(str, cmd)], cwd=REPO, stdout=log,
                                                   stderr=subprocess.STDOUT), log, time.time())

    signal.signal(signal.SIGTERM, interrupt)
    state, rc, running = "interrupted", 130, None
    try:
        for name, needs in STAGES.items():
            missing = [need for need in needs if c.results.get(need, {}).get("status") != "passed"]
            if name not in selected:
                c.results[name] = {"status": "not run", "reason": "not selected (--only)"}
            elif missing:
                c.results[name] = {"status": "not run", "reason": f"needs {', '.join(missing)}"}
            elif c.time_left() <= 0:
                c.results[name] = {"status": "not run",
                                   "reason": f"the deadline (--deadline-s {args.deadline_s}) passed before it started"}
            else:
                print(f"{name} ...", flush=True)
                running, start = name, time.time()
                try:
                    result = run_stage(c, name)
                except Exception:  # a bug or a broken input in this stage: recorded, and the check goes on
                    result = {"problems": ["gpu_check error: " + traceback.format_exc().strip().splitlines()[-1]],
                              "log_tail": traceback.format_exc(limit=6)}
                running = None
                result.setdefault("wall_s", round(time.time() - start, 1))
                result["started_s"] = round(start - begin, 1)  # seconds into the check
                result["status"] = "failed" if result["problems"] else "passed"
                if result["problems"] and result.get("log") and "log_tail" not in result:
                    result["log_tail"] = log_tail(result["log"])
                c.results[name] = result
                speed = f", {result['steps_per_s']} steps/s" if result.get("steps_per_s") else ""
                print(f"  {result['status']}{': ' + '; '.join(result['problems']) if result['problems'] else ''} "
                      f"({result['wall_s']} s{speed})", flush=True)
            write_report(c, "running")
        state, rc = "done", 1 if any(r["status"] == "failed" for r in c.results.values()) else 0
    except KeyboardInterrupt as exc:
        report["interrupted"] = str(exc) or "SIGINT"
        if running:
            log = out / "logs" / f"{running}.log"
            c.results[running] = {"status": "failed", "wall_s": round(time.time() - start, 1),
                                  "started_s": round(start - begin, 1),
                                  "problems": [f"interrupted ({report['interrupted']})"],
                                  **({"log": str(log), "log_tail": log_tail(log)} if log.exists() else {})}
    finally:
        for name, (proc, log, _) in c.background.items():  # generators whose stage never came
            proc.kill()
            proc.wait()
            log.close()
        for name in STAGES:
            if "status" not in c.results.get(name, {}):
                c.results[name] = {"status": "not run", "reason": "the check was interrupted "
                                                                  f"({report.get('interrupted', 'an error')})"}
        write_report(c, state)
    print(markdown(report))
    print(f"wrote {out / 'report.md'} and {out / 'report.json'} ({report['wall_s']:.0f} s)")
    raise SystemExit(rc)
