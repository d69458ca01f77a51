"""benchmarks/gpu_check.py, the first thing to run on a GPU, on the CPU: --cpu-smoke runs every stage's code path
tiny and passes; the report is rewritten after every stage, so a deadline, a failed stage or a SIGTERM still leaves
one that says what ran and what did not; the resume stage's comparison catches a planted mismatch in real
checkpoints; the projection scales training by steps and evaluation by env steps."""
import copy
import json
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import REPO, assert_clean_error, load_script

GPU_CHECK = REPO / "benchmarks" / "gpu_check.py"
gpu_check = load_script("gpu_check", GPU_CHECK)


def check(out, *flags):
    """Run gpu_check.py --cpu-smoke into `out`; its exit, its report.json and the report's stages by name."""
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run([sys.executable, str(GPU_CHECK), "--cpu-smoke", "--out", str(out), *flags], cwd=out.parent,
                          capture_output=True, text=True, timeout=1500)
    report = json.loads((out / "report.json").read_text())
    return proc, report, {s["name"]: s for s in report["stages"]}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check") / "report"
    return (out, *check(out))


def test_the_cpu_smoke_passes_every_stage(smoke):
    out, proc, report, stages = smoke
    failed = {name: s.get("log_tail") for name, s in stages.items() if s["status"] != "passed"}
    assert proc.returncode == 0 and not failed, (failed, proc.stdout[-3000:], proc.stderr[-3000:])
    assert list(stages) == list(gpu_check.STAGES) and report["state"] == "done"
    assert all(s.get("device", "cpu") == "cpu" for s in stages.values())
    runs = [s for s in stages.values() if s.get("run_info")]  # the nine, resume and the three speed variants
    assert len(runs) == 13 and all(" --tf32 " in s["command"] and s["run_info"]["tf32"] is True for s in runs)
    assert stages["compile-amp-bf16"]["run_info"]["amp"] == "bf16" and stages["compile-amp-bf16"]["run_info"]["compile"]
    comparison = stages["resume"]["comparison"]
    assert comparison["problems"] == [] and comparison["max_abs_diff"] == {"model": 0.0, "ema": 0.0}
    assert comparison["atol"] == 0.0
    assert report["precision"]["table4"] == {"torch.backends.cuda.matmul.allow_tf32": True,
                                             "torch.backends.cudnn.allow_tf32": True,
                                             "torch.get_float32_matmul_precision()": "high"}
    assert set(report["table4"]["rows"]) == {"DiT1dLnet", "UNet (Chi)", "DiffusionBC (MLP sieve)"}
    assert all(stages[f"env-startup-{family}"]["startup_s"] >= 0 for family in ("pusht", "robomimic", "kitchen"))
    assert set(report["speedups"]) == {"--amp bf16", "--compile", "--compile --amp bf16"}
    totals = report["projection"]["totals"]["whole grid"]
    assert totals["runs"] == totals["costed"] == 195 and totals["gpu_hours"] > 0
    text = (out / "report.md").read_text()
    assert "**22 passed, 0 failed, 0 not run.**" in text and "s_per_env_step" in text
    assert not list(out.glob("*.tmp"))


def test_the_resume_comparison_catches_a_planted_mismatch(smoke, tmp_path):
    out = smoke[0]
    final = out / "uninterrupted.pt"  # the final checkpoint of the smoke's dit1dlnet_pusht run (step 4)
    compare = gpu_check.compare_checkpoints
    assert compare(final, final, atol=0.0)["problems"] == []
    saved = torch.load(final, weights_only=False)

    def planted(change, atol=0.0):
        ckpt = copy.deepcopy(saved)
        change(ckpt)
        torch.save(ckpt, tmp_path / "planted.pt")
        return compare(final, tmp_path / "planted.pt", atol)["problems"]

    assert planted(lambda c: c.update(step=3)) == ["step 3, not 4"]
    assert planted(lambda c: c["rng"].update(generator=torch.Generator().manual_seed(1).get_state())) == [
        "the generator's state differs"]
    assert planted(lambda c: c["lr_scheduler"].update(last_epoch=3)) == ["the LR scheduler's state differs"]
    assert planted(lambda c: c["optimizer"]["state"][0]["step"].add_(1)) == ["the optimizer's step counts differ"]
    first = next(name for name, w in saved["ema"].items() if w.is_floating_point())

    def nudge(ckpt):  # one EMA weight moved by 1e-3
        ckpt["ema"][first].view(-1)[0] += 1e-3

    assert planted(nudge) == ["the ema weights differ by up to 0.001 (tolerance 0)"]
    assert planted(nudge, atol=1e-2) == []
    # the run's half-way checkpoint differs from its final one in every exact part
    problems = compare(final, out / "interrupted.pt", 0.0)["problems"]
    assert problems[:4] == ["step 2, not 4", "the generator's state differs", "the LR scheduler's state differs",
                            "the optimizer's step counts differ"]


def test_a_deadline_leaves_a_report_of_what_ran_and_what_did_not(tmp_path):
    out = tmp_path / "report"
    proc, report, stages = check(out, "--deadline-s", "15")
    assert report["state"] == "done" and stages["device"]["status"] == "passed", proc.stderr[-3000:]
    not_run = [name for name, s in stages.items() if s["status"] == "not run"]
    ran = [name for name in stages if name not in not_run]
    assert ran == list(gpu_check.STAGES)[:len(ran)] and "table4" in not_run  # in order, until the deadline
    assert all("deadline" in stages[name]["reason"] or "needs" in stages[name]["reason"] for name in not_run)
    # a command under way at the deadline is stopped there, and recorded
    assert all(stages[name]["started_s"] + stages[name]["wall_s"] < 15 + 3 for name in ran), stages
    cut = [s for s in stages.values() if s["status"] == "failed"]
    assert all(s["problems"][0] == "stopped at the deadline (--deadline-s 15.0)" for s in cut), cut
    assert report["wall_s"] < 15 + 5 and proc.returncode == (1 if cut else 0)
    assert "not run: the deadline (--deadline-s 15.0) passed before it started" in (out / "report.md").read_text()


def test_a_failed_stage_is_recorded_with_its_log_and_the_check_goes_on(tmp_path):
    broken = tmp_path / "broken.zarr"
    broken.mkdir()  # no zarr group: dit1dlnet_pusht.py fails on it
    out = tmp_path / "report"
    proc, report, stages = check(out, "--only", "dit1dlnet_pusht", "resume", "table4", "--pusht-path", str(broken))
    assert proc.returncode == 1 and report["failed"] == ["dit1dlnet_pusht"], proc.stderr[-3000:]
    failed = stages["dit1dlnet_pusht"]
    assert failed["rc"] == 2 and failed["problems"][0] == "exit 2"
    error = next(line for line in failed["log_tail"].splitlines() if line.startswith("error:"))
    assert str(broken) in error
    assert stages["resume"] == {"name": "resume", "status": "not run", "reason": "needs dit1dlnet_pusht"}
    assert stages["diffusion_bc"]["reason"] == "not selected (--only)"
    assert stages["table4"]["status"] == "passed"  # the stage after the failure still ran
    text = (out / "report.md").read_text()
    assert "FAILED dit1dlnet_pusht" in text and error in text


def test_a_sigterm_still_leaves_a_report(tmp_path):
    out = tmp_path / "report"
    proc = subprocess.Popen([sys.executable, str(GPU_CHECK), "--cpu-smoke", "--out", str(out), "--only", "table4"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started, midway = time.time(), None
    while midway is None and proc.poll() is None and time.time() - started < 120:  # written after each stage
        if (out / "report.json").exists():
            midway = json.loads((out / "report.json").read_text())  # whole: it is replaced, never written in place
        time.sleep(0.1)
    assert midway["state"] == "running" and midway["stages"][0]["status"] == "passed", midway
    assert midway["stages"][-1] == {"name": "table4", "status": "pending"}
    while not (out / "logs" / "table4.log").exists() and proc.poll() is None and time.time() - started < 120:
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)  # while table4 runs (it takes seconds)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    stages = {s["name"]: s for s in report["stages"]}
    assert report["state"] == "interrupted" and report["interrupted"] == "SIGTERM"
    assert stages["device"]["status"] == "passed"
    assert stages["table4"]["status"] == "failed" and stages["table4"]["problems"] == ["interrupted (SIGTERM)"]
    assert "INTERRUPTED (SIGTERM)" in (out / "report.md").read_text()


def test_help_names_every_stage_and_an_unknown_one_is_a_one_line_error(tmp_path):
    help_text = subprocess.run([sys.executable, str(GPU_CHECK), "--help"], capture_output=True, text=True,
                               timeout=120).stdout
    assert set(gpu_check.STAGES) <= set(re.findall(r"[\w-]+", help_text))
    assert set(gpu_check.STAGES) <= set(re.findall(r"[\w-]+", gpu_check.__doc__))
    proc = subprocess.run([sys.executable, str(GPU_CHECK), "--cpu-smoke", "--out", str(tmp_path / "x"), "--only",
                           "resume", "nonsense"], capture_output=True, text=True, timeout=120)
    assert_clean_error(proc, "--only nonsense", "table4")
    assert not (tmp_path / "x").exists()


def test_the_projection_scales_training_by_steps_and_evaluation_by_env_steps(tmp_path):
    c = gpu_check.Check(gpu_check.Args(), tmp_path, "cuda", steps=200, episode_steps=80,
                        width={"pusht": 50, "robomimic": 10, "kitchen": 10}, begin=0.0, report={})
    run = {"status": "passed", "steps_per_s": 20.0, "eval_s": 50.0, "inference_ms_batch1": 200.0,
           "eval_ran_to_limit": True}
    c.results = {"dit1dlnet_robomimic": run, "env-startup-robomimic": {"status": "passed", "startup_s": 8.0},
                 "dit1dlnet_pusht": {**run, "eval_s": 30.0, "inference_ms_batch1": 100.0}}
    per_run = gpu_check.projection(c)["per_run"]
    # robomimic: 5 rounds of 10 envs, each to can-mh's limit of 500; start-up and 5 batch-1 chunks once an evaluation
    s_per_env_step = (50.0 - 8.0 - 5 * 0.2) / 80
    can_mh = per_run["can-mh/dit1dlnet"]
    assert can_mh["s_per_env_step"] == pytest.approx(s_per_env_step) and can_mh["env_steps_per_evaluation"] == 2500
    assert can_mh["eval_h"] == pytest.approx(10 * (8.0 + 1.0 + 2500 * s_per_env_step) / 3600)
    assert can_mh["train_h"] == pytest.approx(10 ** 6 / 20.0 / 3600) and can_mh["notes"] == []
    assert can_mh["hours"] == pytest.approx(can_mh["train_h"] + can_mh["eval_h"])
    # Push-T: 50 episodes in one round of 50 envs; its start-up unmeasured, so inside the per-step time (and said)
    pusht = per_run["pusht/dit1dlnet"]
    assert pusht["env_steps_per_evaluation"] == 300 and pusht["s_per_env_step"] == pytest.approx((30.0 - 0.5) / 80)
    assert pusht["eval_h"] == pytest.approx(10 * (0.5 + 300 * (30.0 - 0.5) / 80) / 3600)
    assert pusht["notes"] == ["env start-up not measured: inside the seconds per env step (an over-estimate)"]
    assert "pusht/unet" not in per_run and "relay-kitchen/dit1dlnet" not in per_run  # no run, no cost


def test_what_a_run_wrote_is_read_without_trusting_it(tmp_path):
    assert gpu_check.read_eval_json(tmp_path / "no_run")["evaluations"] == []  # a failed run wrote nothing
    (tmp_path / "eval.json").write_text('{"evaluations": [{"step"')  # cut short
    assert gpu_check.read_eval_json(tmp_path)["evaluations"] == []
    # an evaluation took its full step limit unless every episode ended early (success, 7 tasks, an error)
    pusht = {"seeds": [0, 1], "successes": [True, False]}
    assert gpu_check.ran_to_limit(pusht, "pusht")
    assert not gpu_check.ran_to_limit({**pusht, "successes": [True, True]}, "pusht")
    assert not gpu_check.ran_to_limit({**pusht, "errors": {"1": "MuJoCo error"}}, "robomimic")
    assert not gpu_check.ran_to_limit({"seeds": [0], "successes": [True], "tasks": [["kettle"] * 7]}, "kitchen")
    assert gpu_check.ran_to_limit({"seeds": [0], "successes": [True], "tasks": [["kettle"] * 4]}, "kitchen")
