"""Model size and speed of DiT1dLnet, Diffusion Policy's UNet and DiffusionBC, side by side (the paper's Table 4).

It builds each network as its script does for the configuration's --env-id, at two sizes: the paper's (the
script's defaults, Table A1, DDPM steps included) and the CPU recipe's (the flags of the `exec python ...` line of
benchmarks/<family>_cpu_recipe*.sh, read from the file). Then it measures in one process, interleaving the models
(A, B, C, A, B, C, ...) after a warm-up so that drifts in machine load hit them all alike, and reports medians:
- parameters, and the FLOPs and the number of aten operators of one forward of the network;
- the time of one action chunk, the whole sampling loop with each method's default number of denoising passes, at
  batch 1 and at the evaluation batch, each denoising step eager or compiled as the scripts' --compile does
  (`torch.compile(DDPM.denoise_step, dynamic=False)`: the network and the ancestral step, one graph for every k;
  inductor's "reduce-overhead" mode on CUDA), the loop and its noise draws eager; the
  achieved GFLOP/s beside the machine's measured matmul peak;
- the batch-1 chunk with an equal number of passes (the config's DDPM steps, no Diffusion-X extras), eager, so the
  ratio is fair;
- the time of one training step (forward, backward, AdamW) at each method's batch size and at a common one, eager.

    python benchmarks/model_size_latency.py                                  # full measurement, prints the tables
    python benchmarks/model_size_latency.py --markdown docs/benchmarks.md    # ... and rewrites the doc's tables
    python benchmarks/model_size_latency.py --sizes paper --no-compile       # Table 4's sizes, eager only
    python benchmarks/model_size_latency.py --repeats 1 --warmup 0 --configs pusht --compile-backend aot_eager \\
        --out /tmp/x.json                                                    # the code path in a minute
"""
import dataclasses
import importlib.util
import json
import os
import platform
import shlex
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import torch
import tyro
from torch._inductor.utils import fresh_cache
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from paper_grid import CPU_RECIPES, recipe_flags  # noqa: E402  (the CPU recipes' files and their flags)

# name -> {configuration: script}; the scripts hold the network classes and their default Args
METHODS = {"DiT1dLnet": {"lift-ph": "dit1dlnet_robomimic", "pusht": "dit1dlnet_pusht"},
           "UNet (Chi)": {"lift-ph": "diffusion_policy_unet_robomimic", "pusht": "diffusion_policy_unet"},
           "DiffusionBC (MLP sieve)": {"lift-ph": "diffusion_bc_robomimic", "pusht": "diffusion_bc"}}
# each method's name in benchmarks/paper_grid.py, which names its CPU recipe
GRID_METHOD = {"DiT1dLnet": "dit1dlnet", "UNet (Chi)": "unet", "DiffusionBC (MLP sieve)": "dbc"}
# Low-dim configurations (each is a script's --env-id): benchmark family, observation size, action size (absolute
# actions; on robomimic DiffusionBC learns the 7-dim delta actions by default, Table A1's "Vel"), and the DDPM steps
# of the equal-passes comparison (Table A1: 5 on Push-T, 50 otherwise). Each method's own default comes from its
# script: DiffusionBC always takes 50, plus 8 Diffusion-X passes.
CONFIGS = {"lift-ph": {"family": "robomimic", "obs_dim": 19, "action_dim": 10, "delta_action_dim": 7,
                       "diffusion_steps": 50},
           "pusht": {"family": "pusht", "obs_dim": 20, "action_dim": 2, "diffusion_steps": 5}}
SIZES = {"cpu_recipe": "CPU-recipe sizes", "paper": "paper sizes (the scripts' defaults, Table A1)"}
# The paper evaluates 50 episodes (Section 5); at its sizes we time them as one batch, as the Push-T scripts step
# them (the robomimic scripts default to 10 envs at a time). At the CPU recipe's sizes: the recipe's --num-envs.
PAPER_EVAL_BATCH = 50
# The paper's Table 4 (Lift-ph, RTX A6000): parameters (M) and inference time (s).
PAPER_TABLE4 = {"UNet (Chi)": (68.913, 0.405), "DiffusionBC (MLP sieve)": (0.834, 0.062), "DiT1dLnet": (13.482, 0.203)}
# The matmul of the peak: n^3 multiply-adds, large enough that one core (or one GPU) runs at its fp32 limit and the
# call overhead is negligible (1024: about 20 ms on one 2020s x86 core; 8192: about 20 ms on a current GPU).
PEAK_N = {"cpu": 1024, "cuda": 8192}
PEAK_REPEATS = 10


@dataclass
class Args:
    configs: List[str] = field(default_factory=lambda: ["lift-ph", "pusht"])
    """configurations to measure (lift-ph, pusht)"""
    sizes: Optional[List[str]] = None
    """network sizes to measure: cpu_recipe (benchmarks/*_cpu_recipe*.sh) and paper (the scripts' defaults); default:
    both (with --smoke: paper)"""
    repeats: int = 10
    """timed repetitions of each measurement (the median is reported)"""
    warmup: int = 2
    """untimed repetitions before timing (the compiled networks are compiled before these)"""
    eval_batch: int = 0
    """batch of the batched-inference measurement; 0: the evaluation's, the CPU recipe's --num-envs (else the
    script's default) at the CPU-recipe sizes and the paper's 50 episodes at its sizes"""
    train_batch: int = 256
    """common batch size of the training-step measurement"""
    threads: int = 0
    """torch.set_num_threads (0: torch's default)"""
    cuda: bool = False
    """measure on the GPU if there is one"""
    compile: bool = True
    """also time the sampling loop with the compiled denoising step (`--no-compile`: eager only)"""
    compile_backend: Optional[str] = None
    """torch.compile's backend: inductor (the default, as the scripts' --compile: generated kernels, minutes to compile
    on a CPU) or aot_eager (traced, no code generation: seconds, for tests)"""
    tf32: bool = True
    """on a GPU, let float32 matmuls and convolutions use TF32, as the scripts' --tf32 default (`--no-tf32`: full
    float32); the matmul peak is measured under the same policy"""
    out: str = "benchmarks/out/model_size_latency.json"
    """JSON results"""
    markdown: str = ""
    """Markdown file whose generated part to (re)write, e.g. docs/benchmarks.md (a section `## How to read these
    numbers` and what follows it are kept); empty (the default): print the tables only"""
    smoke: bool = False
    """tiny networks (the tests' widths, 5 DDPM steps), batches of at most --train-batch, the paper size only and eager
    only, unless --sizes and --compile-backend are given: every measurement in seconds, to check the code path on a
    CPU (benchmarks/gpu_check.py --cpu-smoke); the numbers mean nothing"""


# --smoke: each network's widths as tests/conftest.py's tiny flags (a method takes the fields its Args has)
SMOKE = {"d_model": 32, "n_heads": 4, "n_dit_blocks": 1, "n_res_blocks": 1, "n_groups": 4, "down_dims": (16, 32, 64),
         "step_embed_dim": 32, "obs_embed_dim": 32, "embed_dim": 16, "hidden_dim": 32, "diffusion_steps": 5,
         "extra_sample_steps": 2}
# The end of the part of --markdown's file that this tool writes: that heading and what follows are written by hand.
HAND_WRITTEN = "## How to read these numbers"


def load_script(name):
    spec = importlib.util.spec_from_file_location(name, REPO / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------------------------------- FLOPs and operators
def mha_flops(query, key, value, embed_dim, num_heads, *args, out_shape=None, **kwargs) -> int:
    """nn.MultiheadAttention's no-grad fast path is one fused aten op, which FlopCounterMode has no formula for: the
    q, k, v and output projections (E x E each) and the two attention products over all heads (heads x head dim =
    E). Shapes (B, L, E), batch first, as the scripts build it."""
    batch, q_len, width = query
    k_len = key[1]
    return 2 * batch * width * width * (2 * q_len + 2 * k_len) + 4 * batch * q_len * k_len * width


def cpu_sdpa_flops(query, key, value, *args, out_shape=None, **kwargs) -> int:
    """F.scaled_dot_product_attention's fused CPU kernel, which FlopCounterMode counts on CUDA only."""
    return sdpa_flop_count(query, key, value)


FLOP_FORMULAS = {torch.ops.aten._native_multi_head_attention: mha_flops,
                 torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_sdpa_flops}


class OpCounter(TorchDispatchMode):
    """Counts the aten operators dispatched below autograd, views included; a fused op counts once."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


@torch.no_grad()
def forward_flops(model, inputs) -> int:
    """FLOPs of one forward (2 per multiply-add of the matmuls, convolutions and attention; element-wise ops are not
    counted), as torch.utils.flop_counter counts them, plus FLOP_FORMULAS."""
    model.eval()
    with FlopCounterMode(display=False, custom_mapping=FLOP_FORMULAS) as counter:
        model(*inputs)
    return counter.get_total_flops()


@torch.no_grad()
def forward_ops(model, inputs) -> int:
    model.eval()
    with OpCounter() as counter:
        model(*inputs)
    return counter.count


def compile_network(model, backend: str, device):
    """torch.compile as the scripts' --compile: one graph per input shape (dynamic=False); on CUDA, inductor replays
    it as a CUDA graph ("reduce-overhead"). The compiled network shares its parameters with the eager module."""
    mode = "reduce-overhead" if backend == "inductor" and device.type == "cuda" else None
    return torch.compile(model, backend=backend, mode=mode, dynamic=False)


def compile_setup(backend: str, device) -> float:
    """Seconds of compiling and running a one-op function: what a process pays once, before its first graph (the
    compiler's imports, workers and headers), kept out of the tables' compile seconds."""
    start = time.perf_counter()
    with fresh_cache():
        compile_network(lambda x: 2 * x + 1, backend, device)(torch.ones(8, device=device))
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - start


def matmul_peak(device, n: int, repeats: int = PEAK_REPEATS) -> float:
    """GFLOP/s of a square fp32 matmul, the median of `repeats` after 2 untimed ones, at the current thread count."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    times = []
    for rep in range(2 + repeats):
        start = time.perf_counter()
        a @ b
        if device.type == "cuda":
            torch.cuda.synchronize()
        if rep >= 2:
            times.append(time.perf_counter() - start)
    return 2 * n ** 3 / statistics.median(times) / 1e9


# ------------------------------------------------------------------------------------------------------ the models
class Method:
    """One network at its script's defaults (size "paper") or its CPU recipe's flags (size "cpu_recipe"), for one
    configuration."""

    def __init__(self, name, script, env_id, config, device, size="paper", smoke=False, train_batch=256,
                 eval_batch=0, compile_backend=None):
        self.name, self.script, self.device = name, script, device
        self.flags = recipe_flags(REPO / CPU_RECIPES[config["family"], GRID_METHOD[name]]) if size == "cpu_recipe" \
            else []
        defaults = tyro.cli(script.Args, args=[*self.flags, "--env-id", env_id])
        paper = script.Args(env_id=env_id)  # what the recipe changes in the network, for the tables
        self.changes = {k: getattr(defaults, k) for k in getattr(script, "ARCH_KEYS", ())
                        if getattr(defaults, k) != getattr(paper, k)}
        if smoke:
            defaults = dataclasses.replace(defaults, **{k: v for k, v in SMOKE.items() if hasattr(defaults, k)})
        self.horizon, self.obs_steps = defaults.horizon, defaults.obs_steps
        delta = getattr(defaults, "action_space", "absolute") == "delta"
        self.obs_dim, self.action_dim = config["obs_dim"], config["delta_action_dim" if delta else "action_dim"]
        is_dbc = hasattr(defaults, "extra_sample_steps")
        self.default_steps = defaults.diffusion_steps
        self.extra_steps = defaults.extra_sample_steps if is_dbc else 0
        self.equal_steps = min(config["diffusion_steps"], self.default_steps) if smoke else config["diffusion_steps"]
        self.batch_size = min(defaults.batch_size, train_batch) if smoke else defaults.batch_size
        self.eval_batch = eval_batch or (min(defaults.num_envs, defaults.eval_episodes) if size == "cpu_recipe"
                                         else PAPER_EVAL_BATCH)
        self.model = script.build_model(defaults, self.obs_dim, self.action_dim).to(device)
        self.params = sum(p.numel() for p in self.model.parameters())
        self.ddpm = {k: script.DDPM(k, device) for k in {self.default_steps, self.equal_steps}}
        # --compile's sampler: one compiled denoising step (the network and the ancestral step) serves every k
        self.compiled = {k: compile_network(ddpm.denoise_step, compile_backend, device)
                         for k, ddpm in self.ddpm.items()} if compile_backend else None
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=1e-4)
        self.generator = torch.Generator(device=device).manual_seed(0)

    def sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def inputs(self, batch):
        """One forward's inputs: noisy actions (B, H, Da), diffusion steps (B,), observations (B, To, Do)."""
        return (torch.randn(batch, self.horizon, self.action_dim, device=self.device),
                torch.full((batch,), self.default_steps - 1, device=self.device, dtype=torch.long),
                torch.randn(batch, self.obs_steps, self.obs_dim, device=self.device))

    def infer(self, batch, steps, extra, compiled=False):
        """Seconds of one chunk: the script's own sampling loop, each step eager or compiled (DDPM.denoise_step)."""
        self.model.eval()
        obs = torch.randn(batch, self.obs_steps, self.obs_dim, device=self.device)
        options = {"extra_steps": extra} if self.extra_steps else {}
        if compiled:
            options["denoise_step"] = self.compiled[steps]
        start = time.perf_counter()
        self.ddpm[steps].sample(self.model, obs, self.horizon, self.action_dim, self.generator, **options)
        self.sync()
        return time.perf_counter() - start

    def first_compiled_chunk(self, batch):
        """Seconds of the first chunk with the compiled denoising step at this batch (tracing and code generation for
        every input the loop passes); on CUDA then one more, untimed, in which the CUDA graph is recorded."""
        seconds = self.infer(batch, self.default_steps, self.extra_steps, compiled=True)
        if self.device.type == "cuda":
            self.infer(batch, self.default_steps, self.extra_steps, compiled=True)
        return seconds

    def train_step(self, batch):
        self.model.train()
        x0 = torch.randn(batch, self.horizon, self.action_dim, device=self.device)
        obs = torch.randn(batch, self.obs_steps, self.obs_dim, device=self.device)
        start = time.perf_counter()
        noise = torch.randn(x0.shape, generator=self.generator, device=self.device)
        k = torch.randint(0, self.default_steps, (batch,), generator=self.generator, device=self.device)
        loss = self.ddpm[self.default_steps].loss(self.model, x0, obs, noise, k)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.sync()
        return time.perf_counter() - start


def measure(calls, repeats, warmup):
    """Interleaved medians of {key: () -> seconds}: every repetition runs each call once, in turn."""
    times = {key: [] for key in calls}
    for rep in range(warmup + repeats):
        for key, call in calls.items():
            elapsed = call()
            if rep >= warmup:
                times[key].append(elapsed)
    return {key: statistics.median(values) for key, values in times.items()}


def measure_group(methods, args, compile_backend):
    """Every row of one (size, configuration) table. A measurement a method would repeat under another name (equal
    passes that are its default ones, a common batch that is its own) is taken once."""
    rows = {m.name: {"params_m": m.params / 1e6, "passes_default": m.default_steps + m.extra_steps,
                     "passes_equal": m.equal_steps, "own_batch": m.batch_size, "eval_batch": m.eval_batch,
                     "changes": m.changes, "flags": m.flags} for m in methods}
    for m in methods:
        for label, batch in (("b1", 1), ("batch", m.eval_batch)):
            rows[m.name][f"flops_forward_{label}"] = forward_flops(m.model, m.inputs(batch))
            rows[m.name][f"aten_ops_forward_{label}"] = forward_ops(m.model, m.inputs(batch))
    modes = (False, True) if compile_backend else (False,)
    with torch.no_grad():
        if compile_backend:
            with fresh_cache():  # each table compiles from an empty cache, whatever the tables before it compiled
                for m in methods:
                    for label, batch in (("b1", 1), ("batch", m.eval_batch)):
                        rows[m.name][f"first_compiled_chunk_s_{label}"] = m.first_compiled_chunk(batch)
        for label, batch_of in (("b1", lambda m: 1), ("batch", lambda m: m.eval_batch)):
            medians = measure({(m.name, c): (lambda m=m, c=c: m.infer(batch_of(m), m.default_steps, m.extra_steps, c))
                               for m in methods for c in modes}, args.repeats, args.warmup)
            for (name, compiled), seconds in medians.items():
                rows[name][f"infer_{label}_default{'_compiled' if compiled else ''}_ms"] = 1e3 * seconds
        unequal = [m for m in methods if (m.equal_steps, 0) != (m.default_steps, m.extra_steps)]
        equal = measure({m.name: (lambda m=m: m.infer(1, m.equal_steps, 0)) for m in unequal}, args.repeats,
                        args.warmup)
    train_own = measure({m.name: (lambda m=m: m.train_step(m.batch_size)) for m in methods}, args.repeats, args.warmup)
    train_common = measure({m.name: (lambda m=m: m.train_step(args.train_batch)) for m in methods
                            if m.batch_size != args.train_batch}, args.repeats, args.warmup)
    for m in methods:
        r = rows[m.name]
        r["infer_b1_equal_ms"] = 1e3 * equal[m.name] if m.name in equal else r["infer_b1_default_ms"]
        r["train_own_batch_ms"] = 1e3 * train_own[m.name]
        r["train_common_batch_ms"] = 1e3 * train_common.get(m.name, train_own[m.name])
        for label in ("b1", "batch"):  # FLOPs of a chunk / its time
            if compile_backend:  # the first chunk's wall time beyond a timed one's
                r[f"compile_s_{label}"] = (r[f"first_compiled_chunk_s_{label}"] -
                                           r[f"infer_{label}_default_compiled_ms"] / 1e3)
            for suffix in ("", "_compiled") if compile_backend else ("",):
                r[f"gflops_{label}{suffix or '_eager'}"] = (r[f"flops_forward_{label}"] * r["passes_default"] /
                                                           r[f"infer_{label}_default{suffix}_ms"] / 1e6)
    return rows


# -------------------------------------------------------------------------------------------------------- markdown
def flag_value(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def cell(value, fmt):
    return "-" if value is None else format(value, fmt)


def ratio(a, b):
    return "-" if a is None or b is None else f"{a / b:.2f}"


def markdown_table(results) -> str:
    """The generated part of docs/benchmarks.md: the setup, what each column means, two tables per size and
    configuration, and the paper's figures."""
    machine, compiled = results["machine"], results["compile"]
    peak = machine["matmul_peak_gflops"]
    compile_text = (f"each denoising step (the network and the ancestral step) through "
                    f"`torch.compile(DDPM.denoise_step, dynamic=False)` as `--compile` samples, the loop and its "
                    f"noise draws eager; "
                    f"backend {compiled['backend']}"
                    f"{', mode ' + compiled['mode'] if compiled['mode'] else ''}"
                    if compiled else "not measured")
    precision = {None: "fp32", True: "fp32 with TF32 allowed, as the networks ran", False: "fp32, TF32 off"}
    lines = ["# Model size and speed (the paper's Table 4)", "",
             f"Measured by `{results['command']}` on {machine['device']} ({machine['processor']}, torch "
             f"{machine['torch']}, {machine['threads']} threads), {results['repeats']} interleaved repetitions after "
             f"{results['warmup']} warm-up, medians. Compiled: {compile_text}. This machine's "
             f"{precision[machine['tf32']]} matmul peak: {peak:.1f} GFLOP/s (a {machine['matmul_peak_n']}^3 "
             f"matmul, same threads: the best of {len(machine['matmul_peaks_gflops'])} medians of {PEAK_REPEATS}, one "
             "at the start and one before each table)."
             + (" **--smoke: the tests' tiny networks, the numbers mean nothing.**" if results["smoke"] else ""), "",
             "- **Sizes.** Paper: each script's defaults (Table A1). CPU recipe: the flags of "
             "`benchmarks/<family>_cpu_recipe*.sh`, read from those files; the network flags they change are listed "
             "under each heading.",
             "- **params**: parameters of the network. **MFLOP/forward**: one call of the network at batch 1, counted "
             "by `torch.utils.flop_counter.FlopCounterMode` (2 per multiply-add of the matmuls, convolutions and "
             "attention; element-wise ops are not counted). A chunk costs passes x that. **aten ops/forward**: the "
             "aten operators one eager forward at batch 1 dispatches (counted by a `TorchDispatchMode`; views "
             "included, a fused op such as `nn.MultiheadAttention`'s fast path counts once). Each costs a fixed "
             "overhead however small its tensors, which compiling removes or fuses.",
             "- **Sampling** (first table): one action chunk, the whole sampling loop with the method's default "
             "passes, around the eager network and the compiled one. **speed-up** = eager / compiled. **ratio** is "
             "against the UNet at the same batch, eager with eager and compiled with compiled. **GFLOP/s** = passes "
             "x FLOPs per forward / time per chunk, with its share of the matmul peak in brackets: how far the "
             "network is from the arithmetic limit. **compile s**: how much longer the first compiled chunk at that "
             "batch took than a timed one (tracing and code generation, each table from an empty compile cache), "
             "part of the warm-up" + (f"; a process pays {compiled['setup_s']:.1f} s once before its first graph "
                                      "(compiler start-up)" if compiled else "") +
             ". Batch: 1, and the evaluation's (envs stepped together).",
             "- **Equal passes and training** (second table): the batch-1 chunk with the same number of passes for "
             "every method (the config's DDPM steps, no Diffusion-X extras), eager; one training step (forward, "
             "backward, AdamW), eager, at each method's own batch and at a common one. A measurement a method would "
             "repeat under the other heading (equal passes that are its default ones, a common batch that is its "
             "own) is taken once.", ""]
    for size, per_config in results["sizes"].items():
        for config, rows in per_config.items():
            paper_rows = size == "paper" and config == "lift-ph"
            unet = rows["UNet (Chi)"]
            changes = "; ".join(f"{name} " + ", ".join(f"{k} {flag_value(v)}" for k, v in r["changes"].items())
                                for name, r in rows.items() if r["changes"]) or "none"
            lines += [f"## {config}, {SIZES[size]}", ""]
            if size == "cpu_recipe":
                lines += [f"Network flags of the recipes: {changes}.", ""]
            lines += ["| method | batch | passes | eager ms | compiled ms | speed-up | ratio (eager) | "
                      "ratio (compiled) | eager GFLOP/s | compiled GFLOP/s | compile s | paper ms (RTX A6000) |",
                      "|---|---|---|---|---|---|---|---|---|---|---|---|"]
            for name, r in rows.items():
                for label, batch in (("b1", 1), ("batch", r["eval_batch"])):
                    eager, comp = r[f"infer_{label}_default_ms"], r.get(f"infer_{label}_default_compiled_ms")
                    paper = f"{PAPER_TABLE4[name][1] * 1e3:.0f}" if paper_rows and batch == 1 else "-"
                    lines.append(
                        f"| {name} | {batch} | {r['passes_default']} | {eager:.1f} | {cell(comp, '.1f')} | "
                        f"{ratio(eager, comp)} | {ratio(eager, unet[f'infer_{label}_default_ms'])} | "
                        f"{ratio(comp, unet.get(f'infer_{label}_default_compiled_ms'))} | "
                        f"{r[f'gflops_{label}_eager']:.2f} ({r[f'gflops_{label}_eager'] / peak:.1%}) | "
                        + (f"{r[f'gflops_{label}_compiled']:.2f} ({r[f'gflops_{label}_compiled'] / peak:.1%})"
                           if comp is not None else "-")
                        + f" | {cell(r.get(f'compile_s_{label}'), '.1f')} | {paper} |")
            lines += ["", "| method | params (M) | paper params (M) | MFLOP/forward | aten ops/forward | "
                      "passes (equal) | batch-1 ms (equal) | ratio | train step ms (own batch) | "
                      f"train step ms (batch {results['train_batch']}) | ratio |",
                      "|---|---|---|---|---|---|---|---|---|---|---|"]
            for name, r in rows.items():
                paper = f"{PAPER_TABLE4[name][0]:.3f}" if paper_rows else "-"
                lines.append(
                    f"| {name} | {r['params_m']:.3f} | {paper} | {r['flops_forward_b1'] / 1e6:.1f} | "
                    f"{r['aten_ops_forward_b1']} | {r['passes_equal']} | {r['infer_b1_equal_ms']:.1f} | "
                    f"{ratio(r['infer_b1_equal_ms'], unet['infer_b1_equal_ms'])} | "
                    f"{r['train_own_batch_ms']:.1f} (b{r['own_batch']}) | {r['train_common_batch_ms']:.1f} | "
                    f"{ratio(r['train_common_batch_ms'], unet['train_common_batch_ms'])} |")
            lines.append("")
    lines += ["Paper, Table 4 (Lift-ph, one RTX A6000 GPU): UNet 68.913M, 0.405 s; DiffusionBC 0.834M, 0.062 s; "
              "DiT1dLnet 13.482M, 0.203 s per inference (DiT1dLnet/UNet = 0.50).", ""]
    return "\n".join(lines)


def rewrite_markdown(path, generated: str):
    """Replace the generated part of the file (all before the HAND_WRITTEN heading, or all of it) with `generated`."""
    old = Path(path).read_text() if Path(path).is_file() else ""
    start = old.find(f"\n{HAND_WRITTEN}\n")
    Path(path).write_text(generated.rstrip("\n") + "\n" + (old[start:] if start >= 0 else ""))


if __name__ == "__main__":
    args = tyro.cli(Args)
    compiles = args.compile and (args.compile_backend or not args.smoke)
    backend = (args.compile_backend or "inductor") if compiles else None
    args.sizes = args.sizes or (["paper"] if args.smoke else list(SIZES))
    for flag, values, choices in (("--configs", args.configs, CONFIGS), ("--sizes", args.sizes, SIZES),
                                  ("--compile-backend", [backend] if backend else [],
                                   torch._dynamo.list_backends(exclude_tags=()))):
        unknown = [v for v in values if v not in choices]
        if unknown:
            print(f"error: unknown {flag} {' '.join(unknown)}; choose from {', '.join(choices)}", file=sys.stderr)
            raise SystemExit(2)
    scripts = {module: load_script(module) for per_config in METHODS.values() for module in set(per_config.values())}
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = args.tf32  # the scripts' one policy
    torch.manual_seed(0)
    peak_n = PEAK_N[device.type]
    results = {"command": "python benchmarks/model_size_latency.py" + "".join(f" {shlex.quote(a)}" for a in
                                                                              sys.argv[1:]),
               "machine": {"device": torch.cuda.get_device_name() if device.type == "cuda" else "CPU",
                           "processor": platform.processor() or platform.machine(), "torch": torch.__version__,
                           "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                           "matmul_peaks_gflops": [matmul_peak(device, peak_n)], "matmul_peak_n": peak_n,
                           "tf32": args.tf32 if device.type == "cuda" else None},
               "smoke": args.smoke, "repeats": args.repeats, "warmup": args.warmup, "eval_batch": args.eval_batch,
               "train_batch": args.train_batch,
               "compile": {"backend": backend, "mode": "reduce-overhead" if backend == "inductor" and
                           device.type == "cuda" else None, "dynamic": False,
                           "setup_s": compile_setup(backend, device)} if backend else None,
               "sizes": {}}
    for size in args.sizes:
        results["sizes"][size] = {}
        for config in args.configs:
            torch._dynamo.reset()  # each table compiles its own graphs, far from the recompile limit
            results["machine"]["matmul_peaks_gflops"].append(matmul_peak(device, peak_n))
            methods = [Method(name, scripts[per_config[config]], config, CONFIGS[config], device, size, args.smoke,
                              args.train_batch, args.eval_batch, backend)
                       for name, per_config in METHODS.items()]
            rows = results["sizes"][size][config] = measure_group(methods, args, backend)
            for name, r in rows.items():
                compiled = (f" / {r['infer_b1_default_compiled_ms']:8.1f} ms compiled"
                            f" ({r['compile_s_b1']:.1f} s to compile)" if backend else "")
                print(f"{size:10s} {config:8s} {name:24s} {r['params_m']:7.3f}M {r['flops_forward_b1'] / 1e6:8.1f} "
                      f"MFLOP {r['aten_ops_forward_b1']:4d} ops  b1 {r['infer_b1_default_ms']:8.1f} ms{compiled} "
                      f"({r['passes_default']} passes)  b{r['eval_batch']} {r['infer_batch_default_ms']:8.1f} ms  "
                      f"train {r['train_own_batch_ms']:8.1f} ms (b{r['own_batch']})", flush=True)
    results["machine"]["matmul_peak_gflops"] = max(results["machine"]["matmul_peaks_gflops"])
    if "paper" in results["sizes"]:  # Table 4's rows where they always were (benchmarks/gpu_check.py reads them)
        results["configs"] = results["sizes"]["paper"]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)
    if args.markdown:
        rewrite_markdown(args.markdown, markdown_table(results))
    else:  # tracked docs change only when asked for
        print(markdown_table(results))
    print(f"wrote {args.out}" + (f" and {args.markdown}" if args.markdown else ""))
