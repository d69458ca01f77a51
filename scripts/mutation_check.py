"""Mutation check of the test suite: plant one realistic one-line bug at a time and see whether the tests catch it.

Each mutant replaces one line of code in every script that holds it (a bug made consistently in all twins, so that
the twin test cannot be what catches it), in a scratch copy of the repository, then runs the whole suite without
tests/test_twins.py, stopping at the first failure: the tests named for the mutant first (those that should notice),
then every other test file. A mutant survives only if no test of the suite fails. The twin test's own check, that a
one-token change in any one copy fails it, is
test_twins.test_a_one_token_change_in_any_compared_definition_of_any_script_fails_the_test.

    python scripts/mutation_check.py                 # every mutant over the whole suite; prints a Markdown table
    python scripts/mutation_check.py --only 3 7      # some of them
    python scripts/mutation_check.py --named-only    # only the tests named for each mutant (quicker)
"""
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

import tyro

REPO = Path(__file__).resolve().parents[1]
PUSHT = ["dit1dlnet_pusht.py", "diffusion_policy_unet.py", "diffusion_bc.py"]
DIT_UNET = ["dit1dlnet_pusht.py", "diffusion_policy_unet.py"]  # lines DiffusionBC's one-action window changes
ROBOMIMIC = ["dit1dlnet_robomimic.py", "diffusion_policy_unet_robomimic.py", "diffusion_bc_robomimic.py"]
KITCHEN = ["dit1dlnet_kitchen.py", "diffusion_policy_unet_kitchen.py", "diffusion_bc_kitchen.py"]
KITCHEN_GENERATOR = ["scripts/generate_kitchen_demos.py"]
BC_RNN = ["bc_rnn.py"]
BC_RNN_TESTS = ["tests/test_bc_rnn.py"]
PROTOCOLS = ["benchmarks/pusht_protocols.py"]  # Push-T's gym and single initial states, outside the scripts
FAST = ["tests/test_reference_values.py", "tests/test_pusht_units.py", "tests/test_baselines_units.py"]
LEARN = ["tests/test_learning.py"]
EMA = ["tests/test_runs.py::test_ema_and_learning_rate_schedule_step_by_step"]
METRICS = ["tests/test_metrics.py"]
SIGTERM = "tests/test_paper_grid.py::test_sigterm_then_exec_again_resumes_bit_identical_to_the_uninterrupted_run"

# (what breaks, scripts that must hold the line (every other script holding it gets the same bug), old line, new
# line, tests to run)
MUTANTS = [
    ("evaluate executes the 8 actions from the oldest observation", DIT_UNET,
     "for action in chunk[:, args.obs_steps - 1:args.obs_steps - 1 + args.action_steps].transpose(1, 0, 2):",
     "for action in chunk[:, :args.action_steps].transpose(1, 0, 2):", FAST),
    ("observation history shifted the wrong way", PUSHT,
     "history = np.concatenate([history[:, 1:], state_to_obs(state, args.obs_type)[:, None]], axis=1)",
     "history = np.concatenate([state_to_obs(state, args.obs_type)[:, None], history[:, :-1]], axis=1)", FAST),
    ("training windows padded by obs_steps, not obs_steps - 1, before an episode", DIT_UNET,
     "return make_windows(episode_ends, episodes, args.horizon, args.obs_steps - 1, args.action_steps - 1)",
     "return make_windows(episode_ends, episodes, args.horizon, args.obs_steps, args.action_steps - 1)", FAST),
    ("training windows not padded after an episode", DIT_UNET,
     "return make_windows(episode_ends, episodes, args.horizon, args.obs_steps - 1, args.action_steps - 1)",
     "return make_windows(episode_ends, episodes, args.horizon, args.obs_steps - 1, 0)", FAST),
    ("window padding repeats the wrong edge frame", PUSHT,
     "frames = np.clip(first[:, None] + np.arange(horizon)[None, :], 0, length - 1)  # (W, horizon)",
     "frames = np.clip(first[:, None] + np.arange(horizon)[None, :], 0, length)  # (W, horizon)", FAST),
    ("batch observations taken one frame late", DIT_UNET,
     "return obs_all[frames[:, :args.obs_steps]], action_all[frames]",
     "return obs_all[frames[:, 1:args.obs_steps + 1]], action_all[frames]", FAST),
    ("EMA decay one update ahead of Diffusion Policy's", PUSHT,
     "decay = min(args.ema_max_decay, 1 - max(step - 1, 1) ** -args.ema_power)  # 0 at steps 1, 2: a plain copy",
     "decay = min(args.ema_max_decay, 1 - max(step, 1) ** -args.ema_power)  # 0 at steps 1, 2: a plain copy", EMA),
    ("learning-rate warm-up off by one step", PUSHT,
     "return step / max(1, args.lr_warmup_steps)", "return (step + 1) / max(1, args.lr_warmup_steps)", EMA),
    ("MAX over every evaluation, not the last 10", PUSHT,
     "last, window = history[-1], history[-10:]", "last, window = history[-1], history", FAST),
    ("DiT block shifts the MLP input too", ["dit1dlnet_pusht.py"],
     "h = self.norm2(x) * (1 + scale2)", "h = self.norm2(x) * (1 + scale2) + shift1", FAST),
    ("DiT block swaps the attention scale and shift", ["dit1dlnet_pusht.py"],
     "scale1, shift1, gate1, scale2, gate2 = mod[:5]", "shift1, scale1, gate1, scale2, gate2 = mod[:5]", FAST),
    ("triple residual reduced to the last stage", ["dit1dlnet_pusht.py"],
     'used = {"triple": widths, "single": widths[-1:], "none": []}[residual]',
     'used = {"triple": widths[-1:], "single": widths[-1:], "none": []}[residual]', FAST),
    ("the condition drops the diffusion step", ["dit1dlnet_pusht.py"],
     "c = self.obs_mlp(obs.flatten(1)) + self.step_mlp(k)  # (B, d)", "c = self.obs_mlp(obs.flatten(1))  # (B, d)",
     FAST + LEARN),
    ("UNet skip connections dropped", ["diffusion_policy_unet.py"],
     "x = torch.cat([x, skips.pop()], dim=1)  # (B, 2w, T)", "x = torch.cat([x, x], dim=1)  # (B, 2w, T)",
     FAST + LEARN),
    ("cosine schedule offset wrong", PUSHT,
     "return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2", "return math.cos((t + 0.008) * math.pi / 2) ** 2",
     FAST),
    ("sampler skips the clip of the x0 estimate", PUSHT,
     "x0 = ((x_k - self.sqrt_one_minus_alpha_bars[k] * eps) / self.sqrt_alpha_bars[k]).clamp(-1, 1)",
     "x0 = ((x_k - self.sqrt_one_minus_alpha_bars[k] * eps) / self.sqrt_alpha_bars[k])", FAST),
    ("posterior coefficients swapped", PUSHT,
     "mean = self.coef_x0[k] * x0 + self.coef_xk[k] * x_k", "mean = self.coef_xk[k] * x0 + self.coef_x0[k] * x_k",
     FAST),
    ("noise added at the last step too", PUSHT,
     "self.std = self.variance.sqrt() * (torch.arange(num_steps, device=device) > 0)  # no noise at the last step",
     "self.std = self.variance.sqrt()", FAST),
    ("loss regresses x0 instead of the noise", PUSHT,
     "return F.mse_loss(model(self.add_noise(x0, noise, k), k, obs).float(), noise)",
     "return F.mse_loss(model(self.add_noise(x0, noise, k), k, obs).float(), x0)", LEARN),
    ("normalizer maps to [0, 2] instead of [-1, 1]", PUSHT,
     "offset = torch.where(constant, -low, -1.0 - scale * low)", "offset = torch.where(constant, -low, -scale * low)",
     FAST),
    ("Diffusion Policy's test-state angle drawn uniformly", ["dit1dlnet_pusht.py", "diffusion_policy_unet.py",
                                                           "diffusion_bc.py"],
     "return np.array(agent + block + [rs.randn() * 2 * np.pi - np.pi], dtype=np.float64)",
     "return np.array(agent + block + [rs.uniform(-np.pi, np.pi)], dtype=np.float64)", FAST),
    ("single-state protocol seeded by --eval-seed, not the training seed", PROTOCOLS,
     "state = script.dp_initial_state(cleandiffuser_env_seed(args.seed))",
     "state = script.dp_initial_state(cleandiffuser_env_seed(args.eval_seed))", FAST),
    ("episodes not reset to their drawn initial states", PUSHT,
     'state[i] = envs.envs[i].reset(options={"reset_to_state": states[first + i]})[0]', "pass", FAST),
    ("DiffusionBC executes the oldest prediction", ["diffusion_bc.py"],
     "return obs_all[frames[:, :args.obs_steps]], action_all[frames[:, args.obs_steps - 1:]]",
     "return obs_all[frames[:, :args.obs_steps]], action_all[frames[:, :args.horizon]]", FAST),
    ("robomimic policy action converted with the wrong rotation columns", ROBOMIMIC,
     "return np.concatenate([matrix[..., :, 0], matrix[..., :, 1]], axis=-1)",
     "return np.concatenate([matrix[..., 0, :], matrix[..., 1, :]], axis=-1)", ["tests/test_robomimic.py"]),
    ("robomimic: a solved task does not end the episode", ROBOMIMIC,
     "ended = stepped & (terminated[:n] | error)", "ended = stepped & error", METRICS),
    ("DiffusionBC on robomimic defaults to absolute actions", ["diffusion_bc_robomimic.py"],
     'action_space: Literal["delta", "absolute"] = "delta"', 'action_space: Literal["delta", "absolute"] = "absolute"',
     ["tests/test_robomimic_baselines.py"]),
    ("Push-T episode score is the last step's, not the best step's", PUSHT,
     "best[live] = np.maximum(best[live], reward[live])", "best[live] = reward[live]", METRICS),
    ("Push-T success also counts the time limit", PUSHT,
     "success[live] |= terminated[live]  # gym-pusht terminates exactly when coverage > 0.95",
     "success[live] |= terminated[live] | truncated[live]  # gym-pusht terminates exactly when coverage > 0.95",
     METRICS),
    ("Push-T history starts with zeros, not the repeated first observation", PUSHT,
     "history = np.repeat(obs[:, None], args.obs_steps, axis=1)  # (N, To, Do)",
     "history = np.concatenate([np.zeros_like(obs[:, None]).repeat(args.obs_steps - 1, 1), obs[:, None]], 1)",
     METRICS),
    ("robomimic history starts with zeros", ROBOMIMIC,
     "history = np.repeat(state[:n, None], args.obs_steps, axis=1)  # (n, To, Do)",
     "history = np.concatenate([np.zeros_like(state[:n, None]).repeat(args.obs_steps - 1, 1), state[:n, None]], 1)",
     METRICS),
    ("robomimic success rate averages the scores of the last round only", ROBOMIMIC,
     '"score": float(np.mean(scores)), "success_rate": float(np.mean(successes)),',
     '"score": float(np.mean(scores)), "success_rate": float(np.mean(successes[-num_envs:])),', METRICS),
    ("Kitchen p_i count a repeated task twice", KITCHEN,
     "counts = np.array([len(set(t)) for t in tasks])", "counts = np.array([len(t) for t in tasks])",
     ["tests/test_kitchen.py::test_tasks_over_7_from_known_task_lists"]),
    ("Kitchen rollout keeps a task the env reports twice", KITCHEN,
     'tasks[i] = list(dict.fromkeys(info["episode_task_completions"][i]))  # each once, in order',
     'tasks[i] = list(info["episode_task_completions"][i])', METRICS),
    ("Kitchen score averages p1..p3, not p1..p4", KITCHEN,
     'return {**p, "score": (p["p1"] + p["p2"] + p["p3"] + p["p4"]) / 4,',
     'return {**p, "score": (p["p1"] + p["p2"] + p["p3"]) / 3,', METRICS),
    ("Kitchen episodes end after 6 tasks, not 7", KITCHEN,
     "ended = stepped & (error | np.array([len(t) == len(ALL_TASKS) for t in tasks]))",
     "ended = stepped & (error | np.array([len(t) >= len(ALL_TASKS) - 1 for t in tasks]))", METRICS),
    ("Kitchen tasks / 7 counts the episodes with 4 tasks", KITCHEN,
     '"tasks_over_7": float(np.mean(counts / len(ALL_TASKS)))}', '"tasks_over_7": float(np.mean(counts >= 4))}',
     METRICS),
    ("Kitchen positions observation keeps the joint velocities, not the object positions", KITCHEN,
     "return np.concatenate([obs[..., :ROBOT_DIM], obs[..., 2 * ROBOT_DIM:2 * ROBOT_DIM + 21]], axis=-1)",
     "return np.concatenate([obs[..., :ROBOT_DIM], obs[..., ROBOT_DIM:ROBOT_DIM + 21]], axis=-1)",
     ["tests/test_kitchen.py::test_positions_observation_is_the_simulators_joint_and_object_positions",
      "tests/test_kitchen.py::test_positions_only_run_learns_and_evaluates_from_30_dims"]),
    ("Kitchen generator keeps episodes up to 280 steps whatever --max-steps says", KITCHEN_GENERATOR,
     "ep, done_at = rollout(env, tasks, seed, rng, speed, noise, args.max_steps)",
     "ep, done_at = rollout(env, tasks, seed, rng, speed, noise)",
     ["tests/test_kitchen.py::test_max_steps_keeps_only_episodes_that_fit_and_sets_the_env_spec"]),
    ("Kitchen generator's env_spec keeps 280 steps whatever --max-steps says", KITCHEN_GENERATOR,
     "env = make_env(args.max_steps)", "env = make_env()",
     ["tests/test_kitchen.py::test_max_steps_keeps_only_episodes_that_fit_and_sets_the_env_spec"]),
    ("Kitchen history starts with zeros", KITCHEN,
     "history = np.repeat(state[:n, None], args.obs_steps, axis=1)  # (n, To, 59): the env's observations",
     "history = np.concatenate([np.zeros_like(state[:n, None]).repeat(args.obs_steps - 1, 1), state[:n, None]], 1)",
     METRICS),
    ("an ended episode's simulator is stepped on", ROBOMIMIC + KITCHEN,
     "        if self.ended:", "        if False:", METRICS + ["tests/test_kitchen.py"]),
    ("a simulator error does not end its episode", ROBOMIMIC + KITCHEN,
     'self.last = (self.last[0], 0.0, True, False, {"error": describe(exc)})',
     'self.last = (self.last[0], 0.0, False, False, {"error": describe(exc)})', METRICS),
    ("a resumed run skips the evaluation its checkpoint was written for", PUSHT + ROBOMIMIC + KITCHEN,
     "evaluate_now = ckpt is not None and (step % args.eval_every == 0 or step == args.total_steps) and \\",
     "evaluate_now = False and \\", ["tests/test_runs.py"]),
    ("a signal does not write the checkpoint", PUSHT + ROBOMIMIC + KITCHEN,
     "save_now = bool(stop) or args.save_model and (", "save_now = args.save_model and (", [SIGTERM]),
    ("a stopped run exits 0, which no grid requeues", PUSHT + ROBOMIMIC + KITCHEN,
     "raise SystemExit(EXIT_PREEMPTED)", "raise SystemExit(0)", [SIGTERM]),
    ("--checkpoint-every is ignored", PUSHT + ROBOMIMIC + KITCHEN,
     "evaluate_now or args.checkpoint_every > 0 and step % args.checkpoint_every == 0)", "evaluate_now)",
     ["tests/test_runs.py::test_kill_9_with_checkpoint_every_resumes_bit_identical_to_the_uninterrupted_run"]),
    ("the loss is never checked for NaN", PUSHT + ROBOMIMIC + KITCHEN,
     "if not math.isfinite(loss_value):", "if False:",
     ["tests/test_runs.py::test_nan_loss_stops_without_touching_the_checkpoint"]),
    ("--compile leaves sampling eager", PUSHT + ROBOMIMIC + KITCHEN,
     "denoise_step = compiled(diffusion.denoise_step, args, device) if args.compile else None", "denoise_step = None",
     ["tests/test_runs.py::test_evaluate_checkpoint_with_compiled_sampling_scores_as_eager"]),
    ("robomimic plans only the live episodes (the batch shrinks)", ROBOMIMIC,
     "padded = np.concatenate([history, np.repeat(history[-1:], num_envs - n, axis=0)])  # (N, To, Do)",
     "padded = history[live]  # (N, To, Do)", METRICS),
    ("BC-RNN never resets its LSTM state in evaluation", BC_RNN,
     "if t == 0 or args.rnn_reset_every > 0 and t % args.rnn_reset_every == 0:", "if t == 0:", BC_RNN_TESTS),
    ("BC-RNN samples with its trained standard deviations in evaluation (no low_noise_eval)", BC_RNN,
     "scales = torch.full_like(means, 1e-4)", "scales = (F.softplus(self.scale(out)) + self.min_std).view(shape)",
     BC_RNN_TESTS),
    ("BC-RNN's means are not squashed by tanh", BC_RNN,
     "means = torch.tanh(self.mean(out)).view(shape)  # (B, T, K, Da)",
     "means = self.mean(out).view(shape)  # (B, T, K, Da)", BC_RNN_TESTS),
    ("BC-RNN's mixture weights are not normalized", BC_RNN,
     "return torch.logsumexp(F.log_softmax(logits, dim=-1) + log_normal, dim=-1)  # (B, T)",
     "return torch.logsumexp(logits + log_normal, dim=-1)  # (B, T)", BC_RNN_TESTS),
]


@dataclass
class Args:
    only: List[int] = field(default_factory=list)
    """mutant numbers to run (default: all)"""
    timeout: int = 1800
    """seconds per mutant"""
    named_only: bool = False
    """run only the tests named for each mutant, not the rest of the suite after them"""


def rest_of_suite(root: Path) -> list:
    """Every test file but the twin test. (Given in one pytest call with the named tests, a file would be collected
    where it comes last, so the named tests run in a call of their own first.)"""
    return sorted(str(p.relative_to(root)) for p in (root / "tests").glob("test_*.py") if p.name != "test_twins.py")


def run_tests(root: Path, tests: list, timeout: int) -> tuple:
    """(exit code, pytest's last line, the first failing test or '', seconds)."""
    start = time.time()
    try:
        # one process (no pytest.ini addopts, so no xdist workers): the tests run in the order given
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-o", "addopts=-p no:cacheprovider", *tests],
                              cwd=root, capture_output=True, text=True, timeout=timeout)
        code = proc.returncode
        tail = (proc.stdout.strip().splitlines() or [""])[-1]
        failed = re.search(r"^(?:FAILED|ERROR) (\S+)", proc.stdout, re.M)
        first = failed.group(1) if failed else ""
    except subprocess.TimeoutExpired:
        code, tail, first = -1, "timeout", ""
    return code, tail, first, time.time() - start


def main():
    args = tyro.cli(Args)
    chosen = [i for i in range(1, len(MUTANTS) + 1) if not args.only or i in args.only]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "repo"
        files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
        files += subprocess.run(["git", "ls-files", "--others", "--exclude-standard"], cwd=REPO, capture_output=True,
                                text=True, check=True).stdout.split()
        for name in files:
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, root / name)
        rows = []
        for i in chosen:
            what, scripts, old, new, tests = MUTANTS[i - 1]
            # every script that holds the line: the named ones must, and their twins get the same bug
            targets = [t for t in PUSHT + ROBOMIMIC + KITCHEN + BC_RNN + PROTOCOLS + KITCHEN_GENERATOR
                       if (root / t).read_text().count(old) == 1]
            if not set(scripts) <= set(targets):
                sys.exit(f"mutant {i}: the line is not in {', '.join(sorted(set(scripts) - set(targets)))} "
                         f"exactly once: {old}")
            originals = {t: (root / t).read_text() for t in targets}
            for target, text in originals.items():
                (root / target).write_text(text.replace(old, new))
            code, tail, first, seconds = run_tests(root, tests, args.timeout)
            if code in (0, 5) and not args.named_only:  # the named tests pass: the rest of the suite
                code, tail, first, more = run_tests(root, rest_of_suite(root), args.timeout)
                seconds += more
            for target, text in originals.items():
                (root / target).write_text(text)
            verdict = "caught" if code not in (0, 5) else "SURVIVED"
            caught_by = first.replace("tests/", "") if first else "-"
            rows.append((i, what, len(targets), " ".join(Path(t).name for t in tests), verdict, caught_by, seconds))
            print(f"{i:2d} {verdict:8s} {seconds:6.1f} s  {what}  [{caught_by}; {tail}]", flush=True)
    suite = "the named tests" if args.named_only else "the whole suite but test_twins.py, the named tests first"
    print(f"\nOver {suite}:\n\n| # | bug (one line, in every copy) | copies | named tests | result | first failing "
          "test | seconds |\n|---|---|---|---|---|---|---|")
    for i, what, targets, tests, verdict, caught_by, seconds in rows:
        print(f"| {i} | {what} | {targets} | {tests} | {verdict} | {caught_by} | {seconds:.0f} |")


if __name__ == "__main__":
    main()
