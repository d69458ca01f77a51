"""Model size and speed of DiT1dLnet, Diffusion Policy's UNet and DiffusionBC, side by side (the paper's Table 4).

It builds each network with its script's defaults for the configuration's --env-id (the flags a user leaves out,
DDPM steps included), exactly as the script builds it, and measures in one
process, interleaving the models (A, B, C, A, B, C, ...) after a warm-up so that drifts in machine load hit all
three alike:
- parameters;
- inference time of one action chunk at batch 1: the whole sampling loop, with each method's default number of
  denoising passes and with an equal number (the config's DDPM steps, no Diffusion-X extras), so the ratio is fair;
- the same loop at the evaluation batch (50 envs);
- the time of one training step (forward, backward, AdamW) at each method's batch size and at a common one.

    python benchmarks/model_size_latency.py                        # full measurement, prints the tables
    python benchmarks/model_size_latency.py --markdown docs/benchmarks.md   # ... and rewrites the tracked doc
    python benchmarks/model_size_latency.py --repeats 1 --warmup 0 --configs pusht --out /tmp/x.json --markdown ""
"""
import dataclasses
import importlib.util
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

import torch
import tyro

REPO = Path(__file__).resolve().parents[1]

# name -> {configuration: script}; the scripts hold the network classes and their default Args
METHODS = {"DiT1dLnet": {"lift-ph": "dit1dlnet_robomimic", "pusht": "dit1dlnet_pusht"},
           "UNet (Chi)": {"lift-ph": "diffusion_policy_unet_robomimic", "pusht": "diffusion_policy_unet"},
           "DiffusionBC (MLP sieve)": {"lift-ph": "diffusion_bc_robomimic", "pusht": "diffusion_bc"}}
# Low-dim configurations (each is a script's --env-id): observation size, action size (absolute actions; on
# robomimic DiffusionBC learns the 7-dim delta actions by default, Table A1's "Vel"), and the DDPM steps of the
# equal-passes comparison (Table A1: 5 on Push-T, 50 otherwise). Each method's own default comes from its script:
# DiffusionBC always takes 50, plus 8 Diffusion-X passes.
CONFIGS = {"lift-ph": {"obs_dim": 19, "action_dim": 10, "delta_action_dim": 7, "diffusion_steps": 50},
           "pusht": {"obs_dim": 20, "action_dim": 2, "diffusion_steps": 5}}
# The paper's Table 4 (Lift-ph, RTX A6000): parameters (M) and inference time (s).
PAPER_TABLE4 = {"UNet (Chi)": (68.913, 0.405), "DiffusionBC (MLP sieve)": (0.834, 0.062), "DiT1dLnet": (13.482, 0.203)}


@dataclass
class Args:
    configs: List[str] = field(default_factory=lambda: ["lift-ph", "pusht"])
    """configurations to measure (lift-ph, pusht)"""
    repeats: int = 10
    """timed repetitions of each measurement (the median is reported)"""
    warmup: int = 2
    """untimed repetitions before timing"""
    eval_batch: int = 50
    """batch of the batched-inference measurement (the evaluation's number of envs)"""
    train_batch: int = 256
    """common batch size of the training-step measurement"""
    threads: int = 0
    """torch.set_num_threads (0: torch's default)"""
    cuda: bool = False
    """measure on the GPU if there is one"""
    out: str = "benchmarks/out/model_size_latency.json"
    """JSON results"""
    markdown: str = ""
    """Markdown file to (re)write with the tables, e.g. docs/benchmarks.md; empty (the default): print them only"""
    smoke: bool = False
    """tiny networks (the tests' widths, 5 DDPM steps) and batches of at most --train-batch: every measurement in
    seconds, to check the code path on a CPU (benchmarks/gpu_check.py --cpu-smoke); the numbers mean nothing"""


# --smoke: each network's widths as tests/conftest.py's tiny flags (a method takes the fields its Args has)
SMOKE = {"d_model": 32, "n_heads": 4, "n_dit_blocks": 1, "n_res_blocks": 1, "n_groups": 4, "down_dims": (16, 32, 64),
         "step_embed_dim": 32, "obs_embed_dim": 32, "embed_dim": 16, "hidden_dim": 32, "diffusion_steps": 5,
         "extra_sample_steps": 2}


def load_script(name):
    spec = importlib.util.spec_from_file_location(name, REPO / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class Method:
    """One network at its script's defaults, for one configuration."""

    def __init__(self, name, script, env_id, config, device, smoke=False, train_batch=256):
        self.name, self.script, self.device = name, script, device
        defaults = script.Args(env_id=env_id)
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
        self.model = script.build_model(defaults, self.obs_dim, self.action_dim).to(device)
        self.params = sum(p.numel() for p in self.model.parameters())
        self.ddpm = {k: script.DDPM(k, device) for k in {self.default_steps, self.equal_steps}}
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=1e-4)
        self.generator = torch.Generator(device=device).manual_seed(0)

    def sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def infer(self, batch, steps, extra):
        self.model.eval()
        obs = torch.randn(batch, self.obs_steps, self.obs_dim, device=self.device)
        start = time.perf_counter()
        self.ddpm[steps].sample(self.model, obs, self.horizon, self.action_dim, self.generator,
                                **({"extra_steps": extra} if self.extra_steps else {}))
        self.sync()
        return time.perf_counter() - start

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


def measure(methods, fn, repeats, warmup):
    """Interleaved medians: every repetition runs each method once, in turn."""
    times = {m.name: [] for m in methods}
    for rep in range(warmup + repeats):
        for m in methods:
            elapsed = fn(m)
            if rep >= warmup:
                times[m.name].append(elapsed)
    return {name: statistics.median(values) for name, values in times.items()}


def markdown_table(results) -> str:
    lines = ["# Model size and speed (the paper's Table 4)", "",
             "Measured by `python benchmarks/model_size_latency.py` on "
             f"{results['machine']['device']} ({results['machine']['processor']}, torch {results['machine']['torch']}, "
             f"{results['machine']['threads']} threads), {results['repeats']} interleaved repetitions after "
             f"{results['warmup']} warm-up, medians. Inference is one full sampling loop for one action chunk. "
             "Ratios are against the UNet.", ""]
    for config, rows in results["configs"].items():
        lines += [f"## {config}", "",
                  "| method | params (M) | paper params (M) | passes (default) | batch-1 ms (default) | ratio | "
                  "passes (equal) | batch-1 ms (equal) | ratio | batch-" + str(results["eval_batch"]) +
                  " ms (default) | train step ms (own batch) | train step ms (batch " + str(results["train_batch"]) +
                  ") | ratio |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        unet = rows["UNet (Chi)"]
        for name, r in rows.items():
            paper = f"{PAPER_TABLE4[name][0]:.3f}" if config == "lift-ph" else "-"
            lines.append(
                f"| {name} | {r['params_m']:.3f} | {paper} | {r['passes_default']} | {r['infer_b1_default_ms']:.1f} | "
                f"{r['infer_b1_default_ms'] / unet['infer_b1_default_ms']:.2f} | {r['passes_equal']} | "
                f"{r['infer_b1_equal_ms']:.1f} | {r['infer_b1_equal_ms'] / unet['infer_b1_equal_ms']:.2f} | "
                f"{r['infer_batch_default_ms']:.1f} | {r['train_own_batch_ms']:.1f} (b{r['own_batch']}) | "
                f"{r['train_common_batch_ms']:.1f} | "
                f"{r['train_common_batch_ms'] / unet['train_common_batch_ms']:.2f} |")
        lines.append("")
    lines += ["Paper, Table 4 (Lift-ph, one RTX A6000 GPU): UNet 68.913M, 0.405 s; DiffusionBC 0.834M, 0.062 s; "
              "DiT1dLnet 13.482M, 0.203 s per inference (DiT1dLnet/UNet = 0.50).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    args = tyro.cli(Args)
    unknown = [c for c in args.configs if c not in CONFIGS]
    if unknown:
        print(f"error: unknown --configs {' '.join(unknown)}; choose from {', '.join(CONFIGS)}", file=sys.stderr)
        raise SystemExit(2)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    scripts = {module: load_script(module) for per_config in METHODS.values() for module in set(per_config.values())}
    results = {"machine": {"device": torch.cuda.get_device_name() if device.type == "cuda" else "CPU",
                           "processor": platform.processor() or platform.machine(), "torch": torch.__version__,
                           "threads": torch.get_num_threads(), "cpu_count": os.cpu_count()},
               "repeats": args.repeats, "warmup": args.warmup, "eval_batch": args.eval_batch,
               "train_batch": args.train_batch, "configs": {}}
    for config in args.configs:
        methods = [Method(name, scripts[per_config[config]], config, CONFIGS[config], device, args.smoke,
                          args.train_batch)
                   for name, per_config in METHODS.items()]
        with torch.no_grad():
            b1_default = measure(methods, lambda m: m.infer(1, m.default_steps, m.extra_steps), args.repeats,
                                 args.warmup)
            b1_equal = measure(methods, lambda m: m.infer(1, m.equal_steps, 0), args.repeats, args.warmup)
            batched = measure(methods, lambda m: m.infer(args.eval_batch, m.default_steps, m.extra_steps),
                              args.repeats, args.warmup)
        train_own = measure(methods, lambda m: m.train_step(m.batch_size), args.repeats, args.warmup)
        train_common = measure(methods, lambda m: m.train_step(args.train_batch), args.repeats, args.warmup)
        results["configs"][config] = {
            m.name: {"params_m": m.params / 1e6, "passes_default": m.default_steps + m.extra_steps,
                     "passes_equal": m.equal_steps, "infer_b1_default_ms": 1e3 * b1_default[m.name],
                     "infer_b1_equal_ms": 1e3 * b1_equal[m.name], "infer_batch_default_ms": 1e3 * batched[m.name],
                     "own_batch": m.batch_size, "train_own_batch_ms": 1e3 * train_own[m.name],
                     "train_common_batch_ms": 1e3 * train_common[m.name]} for m in methods}
        for m in methods:
            r = results["configs"][config][m.name]
            print(f"{config:8s} {m.name:24s} {r['params_m']:7.3f}M  b1 {r['infer_b1_default_ms']:8.1f} ms "
                  f"({r['passes_default']} passes)  b1 {r['infer_b1_equal_ms']:8.1f} ms ({r['passes_equal']})  "
                  f"b{args.eval_batch} {r['infer_batch_default_ms']:8.1f} ms  train {r['train_own_batch_ms']:8.1f} ms "
                  f"(b{m.batch_size}) {r['train_common_batch_ms']:8.1f} ms (b{args.train_batch})")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(markdown_table(results))
    else:  # tracked docs change only when asked for
        print(markdown_table(results))
    print(f"wrote {args.out}" + (f" and {args.markdown}" if args.markdown else ""))
