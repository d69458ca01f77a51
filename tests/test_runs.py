"""End-to-end runs of the three Push-T scripts with tiny flags: smoke, determinism, save/resume, evaluating the
checkpoint again (benchmarks/evaluate_checkpoint.py) and the EMA and learning-rate schedule on one set of subprocess
runs per script, and every bad input a script must refuse cleanly, in the test process (conftest.run_inline)."""
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import zarr

from conftest import (NET_TINY, REPO, SCRIPTS, TINY, assert_clean_error, assert_same_pusht_scores, assert_same_weights,
                      load_script, only_run_dir, run_inline, run_script)

each_script = pytest.mark.parametrize("script", SCRIPTS)
NETWORK_NAME = {"dit1dlnet_pusht": "DiT1dLnet", "diffusion_policy_unet": "ConditionalUnet1D",
                "diffusion_bc": "DiffusionBCNet"}


def tensorboard_scalars(run_dir: Path, tag: str):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


# One set of runs per script, shared by the tests below, each checking other facts of them: a 4-step run that
# evaluates and checkpoints at every step (lr 0.01 with 2 warm-up steps, so the schedule and the EMA have something
# to show), the same run again with videos, a resume of the first from its step-2 checkpoint, and
# benchmarks/evaluate_checkpoint.py on its final checkpoint from a folder with no dataset in reach.
LR, WARMUP = 0.01, 2
EVALUATE = REPO / "benchmarks" / "evaluate_checkpoint.py"


def evaluate_checkpoint(args: list, cwd):
    """`python benchmarks/evaluate_checkpoint.py args` from `cwd`, in this process (conftest.run_inline)."""
    return run_inline(EVALUATE.stem, args, cwd=cwd, tiny=False, script_dir=EVALUATE.parent)


@pytest.fixture(scope="module")
def pusht_runs(pusht_zarr, tmp_path_factory):
    made = {}

    def runs(script: str) -> dict:
        if script in made:
            return made[script]
        home = tmp_path_factory.mktemp(script)
        first, second, elsewhere = home / "a", home / "b", home / "no_data"
        for folder in (first, second, elsewhere):
            folder.mkdir()
        flags = ["--dataset-path", pusht_zarr, "--seed", "3", "--eval-every", "1", "--learning-rate", LR,
                 "--lr-warmup-steps", WARMUP, "--save-model", "--keep-checkpoints"]
        proc = run_script(script, flags, cwd=first)
        assert proc.returncode == 0, proc.stderr
        run_dir = only_run_dir(first)
        checkpoints = {n: torch.load(run_dir / f"checkpoint_{n}.pt", weights_only=False) for n in range(1, 5)}
        final = torch.load(run_dir / "checkpoint.pt", weights_only=False)
        report = json.loads((run_dir / "eval.json").read_text())
        # the same seed again, with videos on (recording must not change training)
        again = run_script(script, flags + ["--capture-video", "--video-episodes", "1"], cwd=second)
        assert again.returncode == 0, again.stderr
        # "interrupt" at step 2: resume from that checkpoint and finish the run, in the first run's folder
        middle = home / "interrupted_at_2.pt"
        shutil.copyfile(run_dir / "checkpoint_2.pt", middle)
        losses = tensorboard_scalars(run_dir, "losses/loss")
        resumed = run_script(script, flags + ["--resume", middle], cwd=first)
        assert resumed.returncode == 0, resumed.stderr
        # the normalizer statistics travel with the checkpoint: evaluate with no dataset anywhere in reach (and
        # every other flag at the run's own value)
        evaluated = evaluate_checkpoint([run_dir / "checkpoint.pt", "--dataset-path", "/nonexistent.zarr"],
                                        cwd=elsewhere)
        assert evaluated.returncode == 0, evaluated.stderr
        made[script] = {"proc": proc, "flags": flags, "run_dir": run_dir, "report": report,
                        "losses": losses, "final": final,
                        "checkpoints": checkpoints, "again": only_run_dir(second), "resumed": resumed,
                        "resumed_final": torch.load(run_dir / "checkpoint.pt", weights_only=False),
                        "resumed_report": json.loads((run_dir / "eval.json").read_text()),
                        "evaluated_dir": only_run_dir(elsewhere), "evaluated_proc": evaluated,
                        "evaluated": json.loads((only_run_dir(elsewhere) / "eval.json").read_text())}
        return made[script]
    return runs


@each_script
def test_smoke_train_eval(script, pusht_runs):
    runs = pusht_runs(script)
    proc, run_dir, report = runs["proc"], runs["run_dir"], runs["report"]
    assert f"{NETWORK_NAME[script]}: " in proc.stdout and "summary: LAST score=" in proc.stdout
    assert run_dir.name.startswith(f"pusht__{script}__3__")
    assert [e["step"] for e in report["evaluations"]] == [1, 2, 3, 4]
    for evaluation in report["evaluations"]:
        assert evaluation["seeds"] == [100000, 100001]
        assert len(evaluation["scores"]) == 2 and all(0.0 <= s <= 1.0 for s in evaluation["scores"])
        assert evaluation["score"] == pytest.approx(sum(evaluation["scores"]) / 2)
        assert evaluation["success_rate"] == sum(evaluation["successes"]) / 2
        assert evaluation["train_seconds"] >= 0 and evaluation["eval_seconds"] > 0
    summary = report["summary"]
    assert summary["last_step"] == 4
    assert summary["last_score"] == report["evaluations"][-1]["score"]
    assert summary["max_score"] == max(e["score"] for e in report["evaluations"])
    for tag in ("losses/loss", "charts/learning_rate", "charts/SPS", "eval/score", "eval/success_rate",
                "perf/inference_ms_per_chunk_batch1"):
        assert tensorboard_scalars(run_dir, tag), tag
    final = runs["final"]
    assert final["step"] == 4
    for key in ("model", "ema", "optimizer", "lr_scheduler", "step", "rng", "normalizer", "args"):
        assert key in final


@each_script
def test_same_seed_same_losses_and_scores_with_videos_on(script, pusht_runs):
    runs = pusht_runs(script)
    other = runs["again"]
    losses = runs["losses"]
    assert len(losses) == 4
    assert losses == tensorboard_scalars(other, "losses/loss")
    again = json.loads((other / "eval.json").read_text())["evaluations"]
    for mine, theirs in zip(runs["report"]["evaluations"], again, strict=True):
        assert_same_pusht_scores(theirs["scores"], mine["scores"])
        assert theirs["successes"] == mine["successes"]
    videos = sorted(glob.glob(str(other / "videos" / "*" / "*.mp4")))
    assert [Path(v).parent.name for v in videos] == ["1", "2", "3", "4"]
    assert all(os.path.getsize(v) > 0 for v in videos)


@each_script
def test_save_resume_matches_uninterrupted_run_and_evaluate_checkpoint(script, pusht_runs, pusht_zarr):
    runs = pusht_runs(script)
    assert runs["checkpoints"][2]["step"] == 2
    assert "resumed" in runs["resumed"].stdout
    resumed, report = runs["resumed_final"], runs["resumed_report"]
    assert resumed["step"] == 4
    assert_same_weights(runs["final"], resumed)
    assert [e["step"] for e in report["evaluations"]] == [1, 2, 3, 4]
    for mine, theirs in zip(runs["report"]["evaluations"], report["evaluations"], strict=True):
        assert_same_pusht_scores(theirs["scores"], mine["scores"])
    # the run names the data it learned from, in eval.json and the checkpoint: the zarr store's absolute path, the
    # size of its files in bytes (benchmarks/dataset_hash.py hashes them), and the episodes and frames used (all of
    # them: read here with zarr itself)
    dataset = report["dataset"]
    assert dataset == resumed["dataset"] == runs["final"]["dataset"]
    files = [os.path.join(folder, name) for folder, _, names in os.walk(pusht_zarr) for name in names]
    assert dataset["path"] == str(Path(pusht_zarr).resolve())
    assert dataset["bytes"] == sum(os.path.getsize(f) for f in files) and "sha256" not in dataset
    store = zarr.open(str(pusht_zarr), mode="r")
    ends = store["meta/episode_ends"][:]
    assert (dataset["episodes"], dataset["frames"]) == (len(ends), int(ends[-1])) and dataset["windows"] > 0
    # benchmarks/evaluate_checkpoint.py, with no dataset in reach, scores the final checkpoint as the run's own last
    # evaluation did, by the script that wrote it, in a run folder of its own beside the cwd's runs/
    evaluated, [last] = runs["evaluated"], runs["report"]["evaluations"][-1:]
    assert runs["evaluated_dir"].name.startswith(f"pusht__{script}__3__") and runs["evaluated_dir"].name.endswith(
        "__eval")
    [evaluation] = evaluated["evaluations"]
    assert evaluation["step"] == 4 and evaluation["checkpoint"] == str(runs["run_dir"] / "checkpoint.pt")
    assert evaluation["seeds"] == last["seeds"] == [100000, 100001]
    assert_same_pusht_scores(evaluation["scores"], last["scores"])
    assert evaluation["successes"] == last["successes"]
    assert evaluated["summary"]["last_step"] == 4 and evaluated["summary"]["last_score"] == evaluation["score"]
    assert evaluated["dataset"] == dataset  # the checkpoint's training data, though none is in reach here
    assert f"step=4 score={evaluation['score']:.3f}" in runs["evaluated_proc"].stdout
    assert tensorboard_scalars(runs["evaluated_dir"], "eval/score") == [(4, pytest.approx(evaluation["score"]))]


@pytest.mark.parametrize("script", ["dit1dlnet_pusht", "diffusion_bc"])  # the UNet's DDPM is DiT1dLnet's twin
def test_evaluate_checkpoint_with_compiled_sampling_scores_as_eager(script, pusht_runs, tmp_path):
    """--compile samples through the compiled denoising step (aot_eager here: traced, no code generation): the
    final checkpoint scores as the run's own eager evaluation did, on the same states, within float noise, and
    eval.json says so. (Inductor on the 6,000-step CPU-recipe checkpoint: docs/benchmarks.md.)"""
    runs = pusht_runs(script)
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    proc = evaluate_checkpoint([runs["run_dir"] / "checkpoint.pt", "--compile", "--compile-backend", "aot_eager"],
                               cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] >= 1  # it ran in this process: sampling compiled
    report = json.loads((only_run_dir(tmp_path) / "eval.json").read_text())
    [evaluation], last = report["evaluations"], runs["report"]["evaluations"][-1]
    assert report["run"]["compile"] is True and evaluation["compiled_sampling"] is True
    assert last["compiled_sampling"] is False and evaluation["seeds"] == last["seeds"]
    assert evaluation["scores"] == pytest.approx(last["scores"], rel=0, abs=1e-6)
    assert evaluation["successes"] == last["successes"]


@each_script
def test_a_resumed_run_first_evaluates_the_step_its_eval_json_lacks(script, pusht_runs, tmp_path):
    """The checkpoint is written before its evaluation: a run stopped during the evaluation of step 2 holds
    checkpoint.pt of step 2 and an eval.json that ends at step 1. Resumed from checkpoint.pt, it evaluates step 2
    first, with the scores and training time the uninterrupted run recorded, then trains on to the very weights,
    EMA, optimizer and generator state of the uninterrupted run (the evaluation touched no training state)."""
    runs = pusht_runs(script)
    run_dir = tmp_path / "runs" / runs["run_dir"].name
    shutil.copytree(runs["run_dir"], run_dir)
    shutil.copyfile(run_dir / "checkpoint_2.pt", run_dir / "checkpoint.pt")
    stopped = dict(runs["report"], evaluations=runs["report"]["evaluations"][:1])
    (run_dir / "eval.json").write_text(json.dumps(stopped))
    proc = run_inline(script, runs["flags"] + ["--resume", run_dir / "checkpoint.pt"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"resumed {run_dir / 'checkpoint.pt'} at step 2" in proc.stdout
    assert only_run_dir(tmp_path) == run_dir  # in the run's own folder
    evaluations = json.loads((run_dir / "eval.json").read_text())["evaluations"]
    assert [e["step"] for e in evaluations] == [1, 2, 3, 4]
    for mine, theirs in zip(runs["report"]["evaluations"], evaluations, strict=True):
        assert_same_pusht_scores(theirs["scores"], mine["scores"])
        assert theirs["successes"] == mine["successes"]
    assert evaluations[1]["train_seconds"] == runs["report"]["evaluations"][1]["train_seconds"]
    resumed = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert resumed["step"] == 4
    assert_same_weights(runs["final"], resumed)
    assert torch.equal(resumed["rng"]["generator"], runs["final"]["rng"]["generator"])
    assert resumed["optimizer"]["state"].keys() == runs["final"]["optimizer"]["state"].keys()
    for key, state in runs["final"]["optimizer"]["state"].items():
        assert all(torch.equal(value, resumed["optimizer"]["state"][key][name]) for name, value in state.items())


@each_script
# ------------------------------------------------------------------------------------------------------ bad input
def test_missing_dataset_path(script, tmp_path):
    proc = run_inline(script, ["--dataset-path", tmp_path / "nope.zarr"], cwd=tmp_path)
    assert_clean_error(proc, "nope.zarr", "does not exist")
    assert not (tmp_path / "runs").exists()


@each_script
def test_no_dataset_anywhere_and_download_fails(script, small_zarr, tmp_path):
    """A copy of the script with no data/ beside it, run from its folder, and an unreachable download URL. The
    dataset lies in ../shared/data, where the scripts no longer look: only data/ in the cwd and beside the script
    (and --dataset-path)."""
    home = tmp_path / "project"
    home.mkdir()
    shutil.copyfile(REPO / f"{script}.py", home / f"{script}.py")
    shutil.copytree(small_zarr, tmp_path / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr")
    proc = run_inline(script, ["--dataset-url", "http://127.0.0.1:9/pusht.zip"], cwd=home, script_dir=home)
    line = assert_clean_error(proc, "no Push-T dataset found",
                              f"(tried {home / 'data' / 'pusht' / 'pusht_cchi_v7_replay.zarr'})",
                              "http://127.0.0.1:9/pusht.zip")
    assert "--dataset-path" in line and "shared" not in line
    assert not (home / "runs").exists() and not (home / "data").exists()


def _damaged_copy(small_zarr, tmp_path, damage):
    path = tmp_path / "damaged.zarr"
    shutil.copytree(small_zarr, path)
    damage(path)
    return path


def _wrong_shape(path):
    import zarr

    root = zarr.open_group(str(path), mode="a", zarr_format=2)
    state = root["data/state"][:]
    del root["data/state"]
    root.create_array("data/state", shape=(len(state), 4), chunks=(64, 4), dtype="f4")[:] = state[:, :4]


@each_script
@pytest.mark.parametrize("damage,fragments", [
    (lambda p: shutil.rmtree(p / "data" / "keypoint"), ["'data/keypoint'"]),
    (lambda p: shutil.rmtree(p / "meta"), ["'meta/episode_ends'"]),
    (lambda p: os.remove(p / "data" / "action" / "1.0"), ["'data/action'", "missing 1 of"]),
    (_wrong_shape, ["'data/state'", "shape"]),
    (lambda p: shutil.rmtree(p), ["does not exist"]),
], ids=["missing-key", "missing-meta", "missing-chunk", "wrong-shape", "gone"])
def test_corrupt_zarr(script, small_zarr, tmp_path, damage, fragments):
    path = _damaged_copy(small_zarr, tmp_path, damage)
    proc = run_inline(script, ["--dataset-path", path], cwd=tmp_path)
    assert_clean_error(proc, *fragments)
    assert not (tmp_path / "runs").exists()


@each_script
def test_not_a_zarr(script, tmp_path):
    bogus = tmp_path / "bogus.zarr"
    bogus.write_text("not a zarr store")
    proc = run_inline(script, ["--dataset-path", bogus], cwd=tmp_path)
    assert_clean_error(proc, "bogus.zarr")


COMMON_BAD_FLAGS = [
    ("resume-missing", ["--resume", "missing.pt"], ["--resume missing.pt", "does not exist"]),
    ("other-env", ["--env-id", "kitchen"], ["--env-id kitchen"]),
    ("checkpoint-every-without-save", ["--checkpoint-every", "5"], ["--checkpoint-every", "--save-model"]),
    ("checkpoint-every-negative", ["--checkpoint-every", "-1", "--save-model"], ["--checkpoint-every", "0"]),
]
# Bad environments: a run is one process on one device (torchrun sets WORLD_SIZE for each of its processes).
BAD_ENVIRONMENTS = [
    ("torchrun", {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"},
     ["a run is one process on one device", "not torchrun", "benchmarks/paper_grid.py"]),
]
BAD_FLAGS = {
    "dit1dlnet_pusht": [
        ("action-steps", ["--action-steps", "16"], ["--action-steps 16", "horizon - obs_steps + 1 = 15"]),
        ("heads", ["--d-model", "36", "--n-heads", "8"], ["--d-model 36", "--n-heads 8"]),
        ("groupnorm", ["--d-model", "64", "--n-groups", "16"], ["GroupNorm", "d/8=8", "--n-groups 16"]),
        ("no-network", ["--no-dit-blocks", "--no-cnn-decoder"], ["--no-dit-blocks", "--no-cnn-decoder"]),
    ],
    "diffusion_policy_unet": [
        ("action-steps", ["--action-steps", "16"], ["--action-steps 16", "horizon - obs_steps + 1 = 15"]),
        ("horizon", ["--horizon", "10"], ["--horizon 10", "divisible by 4", "--horizon 8"]),
        ("groupnorm", ["--down-dims", "16", "32", "66"], ["GroupNorm", "16 32 66", "--n-groups 4"]),
    ],
    "diffusion_bc": [
        ("action-steps", ["--action-steps", "2"], ["--action-steps 2", "--horizon 1"]),
        ("heads", ["--network", "transformer", "--trans-dim", "30"], ["--trans-dim 30", "--n-heads 16"]),
    ],
}
BAD_CASES = [pytest.param(script, flags, {}, fragments, id=f"{script}-{name}")
             for script in SCRIPTS for name, flags, fragments in COMMON_BAD_FLAGS + BAD_FLAGS[script]] + \
    [pytest.param(script, [], env, fragments, id=f"{script}-{name}")
     for script in SCRIPTS for name, env, fragments in BAD_ENVIRONMENTS]


@pytest.mark.parametrize("script,flags,env,fragments", BAD_CASES)
def test_incompatible_flags(script, pusht_zarr, tmp_path, flags, env, fragments):
    proc = run_inline(script, ["--dataset-path", pusht_zarr, *flags], cwd=tmp_path, env=env)
    assert_clean_error(proc, *fragments)
    assert not (tmp_path / "runs").exists()


OTHER_ARCHITECTURE = {
    "dit1dlnet_pusht": [(["--d-model", "64"], "--d-model 32 (you passed 64)"),
                        (["--residual", "single"], "--residual triple (you passed single)")],
    "diffusion_policy_unet": [(["--down-dims", "32", "64", "128"],
                               "--down-dims (16, 32, 64) (you passed (32, 64, 128))")],
    "diffusion_bc": [(["--hidden-dim", "64"], "--hidden-dim 32 (you passed 64)"),
                     (["--network", "transformer"], "--network mlp-sieve (you passed transformer)")],
}


@each_script
def test_resume_with_a_different_architecture(script, pusht_zarr, tmp_path):
    proc = run_inline(script, ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "2"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    ckpt = run_dir / "checkpoint.pt"
    before = (ckpt.stat().st_mtime_ns, (run_dir / "eval.json").read_text())
    for flags, fragment in OTHER_ARCHITECTURE[script]:
        proc = run_inline(script, ["--dataset-path", pusht_zarr, "--resume", ckpt, "--total-steps", "4", *flags],
                          cwd=tmp_path)
        assert_clean_error(proc, "different architecture", fragment)
    proc = run_inline(script, ["--dataset-path", pusht_zarr, "--resume", run_dir / "eval.json"], cwd=tmp_path)
    assert_clean_error(proc, "not a readable checkpoint")
    assert (ckpt.stat().st_mtime_ns, (run_dir / "eval.json").read_text()) == before  # nothing overwritten
    assert len(list((tmp_path / "runs").iterdir())) == 1


def test_diverging_training_stops_and_keeps_last_good_checkpoint(pusht_zarr, tmp_path):
    # lr 10 without warm-up makes DiT1dLnet diverge within a few steps (at step 4 with these flags and seed)
    script = "dit1dlnet_pusht"
    proc = run_inline(script, ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "40",
                               "--learning-rate", "10", "--lr-warmup-steps", "0", "--batch-size", "16"],
                      cwd=tmp_path)
    line = assert_clean_error(proc, "the loss became nan by step", "its checkpoint of step", "--resume it")
    run_dir = only_run_dir(tmp_path)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    failed_at = int(line.split("by step ")[1].split(";")[0])
    assert ckpt["step"] < failed_at
    assert f"its checkpoint of step {ckpt['step']} is kept in {Path('runs', run_dir.name, 'checkpoint.pt')}" in line
    assert all(torch.isfinite(t).all() for t in ckpt["model"].values())


@each_script
def test_nan_loss_stops_without_touching_the_checkpoint(script, pusht_zarr, tmp_path):
    """Resume from a copy of a good checkpoint whose weights hold a NaN: the first loss is NaN, the run stops with
    one message, and the run's own checkpoint and eval.json stay as they were."""
    flags = ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "6", "--eval-every", "2"]
    proc = run_inline(script, flags + ["--total-steps", "2"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    good = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    poisoned = dict(good, model={k: v.clone() for k, v in good["model"].items()})
    name = next(k for k, v in poisoned["model"].items() if v.is_floating_point() and v.numel() > 1)
    poisoned["model"][name].view(-1)[0] = float("nan")
    torch.save(poisoned, tmp_path / "poisoned.pt")
    before = ((run_dir / "checkpoint.pt").read_bytes(), (run_dir / "eval.json").read_text())
    proc = run_inline(script, flags + ["--resume", tmp_path / "poisoned.pt"], cwd=tmp_path)
    # the loss is read at logging steps and before each checkpoint: here at step 3, where --log-every 1 logs it
    assert_clean_error(proc, "the loss became nan by step 3",
                       f"its checkpoint of step 2 is kept in {Path('runs', run_dir.name)}/checkpoint.pt")
    assert ((run_dir / "checkpoint.pt").read_bytes(), (run_dir / "eval.json").read_text()) == before


def test_a_run_stopped_in_an_evaluation_keeps_the_checkpoint_of_that_step(pusht_zarr, tmp_path):
    """The checkpoint is written just before its evaluation. Resume from a copy of a step-2 checkpoint whose EMA
    weights (the evaluated ones, which training never reads) are NaN: steps 3 and 4 train, the evaluation of step 4
    stops on non-finite actions, and the run's checkpoint.pt is then that of step 4, which eval.json lacks (a resumed
    run evaluates that step first: the test above)."""
    script = "dit1dlnet_pusht"
    flags = ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "4", "--eval-every", "2"]
    proc = run_inline(script, flags + ["--total-steps", "2"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    good = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    poisoned = dict(good, ema={k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                               for k, v in good["ema"].items()})
    torch.save(poisoned, tmp_path / "nan_ema.pt")
    proc = run_inline(script, flags + ["--resume", tmp_path / "nan_ema.pt"], cwd=tmp_path)
    assert_clean_error(proc, "non-finite actions", "at step 4",
                       f"its checkpoint of step 4 is kept in {Path('runs', run_dir.name, 'checkpoint.pt')}")
    stopped = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert stopped["step"] == 4 and all(torch.isfinite(v).all() for v in stopped["model"].values())
    assert [e["step"] for e in json.loads((run_dir / "eval.json").read_text())["evaluations"]] == [2]


def folder_snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@each_script
def test_resume_on_different_data_stops_before_writing_anything(script, pusht_zarr, tmp_path):
    """The README's promise: bad input stops before anything is written, TensorBoard events file included."""
    proc = run_inline(script, ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "2"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    before = folder_snapshot(run_dir)
    proc = run_inline(script, ["--dataset-path", pusht_zarr, "--resume", run_dir / "checkpoint.pt", "--total-steps",
                               "4", "--max-train-episodes", "2"], cwd=tmp_path)
    assert_clean_error(proc, "trained on different data")
    assert folder_snapshot(run_dir) == before
    assert len(list((tmp_path / "runs").iterdir())) == 1


def test_evaluate_checkpoint_refuses_what_it_cannot_evaluate_in_one_line(pusht_zarr, tmp_path):
    """benchmarks/evaluate_checkpoint.py: a missing file, a file that is no checkpoint, a checkpoint of no script of
    this repository (or of another script than it names), an architecture flag and a bad evaluation flag each end
    in one error line, exit 2, before any run folder is made. Resuming another script's checkpoint is refused too."""
    proc = run_inline("diffusion_policy_unet", ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "1"],
                      cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    ckpt = run_dir / "checkpoint.pt"
    saved = torch.load(ckpt, weights_only=False)
    torch.save({**saved, "script": "train.py"}, tmp_path / "foreign.pt")
    torch.save({"weights": saved["ema"]}, tmp_path / "weights_only.pt")
    torch.save({**saved, "script": "dit1dlnet_pusht.py"}, tmp_path / "relabelled.pt")  # the UNet's, named DiT's
    work = tmp_path / "work"
    work.mkdir()
    for args, fragments in (
            ([tmp_path / "missing.pt"], ["missing.pt does not exist"]),
            ([run_dir / "eval.json"], ["eval.json is not a readable checkpoint"]),
            ([tmp_path / "foreign.pt"], ["foreign.pt was not written by a script of this repository",
                                         "diffusion_policy_unet.py"]),
            ([tmp_path / "weights_only.pt"], ["weights_only.pt was not written by a script of this repository"]),
            ([tmp_path / "relabelled.pt"], ["relabelled.pt", "with the script that trained it"]),
            ([ckpt, "--down-dims", "32", "64", "128"], ["--down-dims: fixed by the checkpoint", "drop them"]),
            ([ckpt, "--horizon", "8", "--eval-episodes", "1"], ["--horizon: fixed by the checkpoint"]),
            ([ckpt, "--num-envs", "0"], ["--num-envs must be >= 1"])):
        proc = evaluate_checkpoint(args, cwd=work)
        assert proc.returncode == 2
        assert_clean_error(proc, *fragments)
    assert not (work / "runs").exists()
    proc = evaluate_checkpoint([], cwd=work)  # no checkpoint: the usage
    assert proc.returncode == 2 and "evaluate_checkpoint.py runs/<run>/checkpoint.pt" in proc.stderr
    for script in ("dit1dlnet_pusht", "diffusion_bc"):
        proc = run_inline(script, ["--dataset-path", pusht_zarr, "--resume", ckpt], cwd=tmp_path)
        assert_clean_error(proc, "written by diffusion_policy_unet.py", f"not {script}.py")
    assert len(list((tmp_path / "runs").iterdir())) == 1


def test_a_checkpoint_saved_on_another_device_type_stops_the_resume_in_one_line(pusht_zarr, tmp_path):
    """A CUDA generator's state (16 bytes: seed and offset) cannot be loaded into a CPU generator, nor the other way
    round: resuming a GPU checkpoint on a CPU stops with one line naming the device, before anything is written.
    The checkpoint is made to look like a GPU one."""
    script = "dit1dlnet_pusht"
    flags = ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "4", "--eval-every", "2"]
    proc = run_inline(script, flags + ["--total-steps", "2"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["rng"]["generator_device"] == "cpu"
    ckpt["rng"]["generator"] = torch.zeros(16, dtype=torch.uint8)  # the layout of a CUDA generator's state
    ckpt["rng"]["generator_device"] = "cuda"
    torch.save(ckpt, tmp_path / "from_gpu.pt")
    before = folder_snapshot(run_dir)
    proc = run_inline(script, flags + ["--resume", tmp_path / "from_gpu.pt"], cwd=tmp_path)
    assert_clean_error(proc, "from_gpu.pt was saved on cuda", "resume it on cuda")
    assert folder_snapshot(run_dir) == before
    assert len(list((tmp_path / "runs").iterdir())) == 1


@each_script
def test_ema_and_learning_rate_schedule_step_by_step(script, pusht_runs):
    """Diffusion Policy's recipe, from the checkpoints of every step: diffusers' cosine schedule with warm-up (lr
    factor n / warmup after n steps, then 0.5 (1 + cos(pi progress))), so the first step runs at lr 0; and the
    EMAModel decay, 0 at updates 1 and 2, then 1 - (n - 1)^-0.75."""
    ckpts = pusht_runs(script)["checkpoints"]
    for n, factor in {1: 0.5, 2: 1.0, 3: 0.5, 4: 0.0}.items():  # warm-up 2 of 4 steps
        assert ckpts[n]["lr_scheduler"]["_last_lr"][0] == pytest.approx(LR * factor, abs=1e-12), n
    # step 1 ran at lr 0: the weights are still the initial ones (the same seed builds them again here); buffers
    # (DiffusionBC's BatchNorm statistics) move with every forward pass, and the EMA copies them
    module = load_script(script)
    args = module.Args(**{k: v for k, v in ckpts[1]["args"].items() if k != "run_name"})
    torch.manual_seed(args.seed)
    model = module.build_model(args, 20, 2)
    params = [name for name, _ in model.named_parameters()]
    initial = model.state_dict()
    assert all(torch.equal(initial[k], ckpts[1]["model"][k]) for k in params)
    assert any(not torch.equal(initial[k], ckpts[2]["model"][k]) for k in params)
    decay = {1: 0.0, 2: 0.0, 3: 1 - 2 ** -0.75, 4: 1 - 3 ** -0.75}
    for name in ckpts[1]["ema"]:
        if name not in params:
            assert all(torch.equal(ckpts[n]["ema"][name], ckpts[n]["model"][name]) for n in ckpts), name
            continue
        expected = ckpts[1]["model"][name]
        torch.testing.assert_close(ckpts[1]["ema"][name], expected, rtol=0, atol=0)
        for n in range(2, 5):
            expected = decay[n] * expected + (1 - decay[n]) * ckpts[n]["model"][name]
            torch.testing.assert_close(ckpts[n]["ema"][name], expected, rtol=1e-5, atol=1e-7)


def test_amp_bf16_and_compile_run_on_a_cpu(small_zarr, tmp_path):
    """--amp bf16 and --compile (aot_eager: no C compiler needed) train the same tiny DiT1dLnet as a plain fp32 run:
    bf16 autocast changes the arithmetic (so it is on) but lands near the fp32 weights; compiling changes how, not
    what, is computed. d/8 = 8 channels in 4 GroupNorm groups (no bias alone in its group, where its gradient would
    be exactly zero), and lr 1e-2 without warm-up, so 4 Adam steps move the weights by up to about 0.04."""
    flags = ["--dataset-path", small_zarr, "--eval-episodes", "1", "--num-envs", "1", "--max-episode-steps", "8",
             "--d-model", "64", "--learning-rate", "1e-2", "--lr-warmup-steps", "0", "--save-model", "--seed", "3"]
    results = {}
    for name, extra in (("fp32", []), ("bf16", ["--amp", "bf16"]),
                        ("compiled", ["--compile", "--compile-backend", "aot_eager"])):
        home = tmp_path / name
        home.mkdir()
        proc = run_inline("dit1dlnet_pusht", flags + extra, cwd=home)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        results[name] = torch.load(only_run_dir(home) / "checkpoint.pt", weights_only=False)
    assert results["bf16"]["args"]["amp"] == "bf16" and results["compiled"]["args"]["compile"] is True

    def max_difference(a: dict, b: dict) -> float:
        return max((a[k] - b[k]).abs().max().item() for k in a)

    fp32 = results["fp32"]
    initial = load_script("dit1dlnet_pusht")
    args = initial.Args(**{k: v for k, v in fp32["args"].items() if k != "run_name"})
    torch.manual_seed(args.seed)
    assert max_difference(fp32["model"], initial.build_model(args, 20, 2).state_dict()) > 0.02  # the weights moved
    difference = max_difference(fp32["model"], results["bf16"]["model"])
    assert 1e-5 < difference < 0.05, difference
    assert max_difference(fp32["model"], results["compiled"]["model"]) < 1e-4


def start_run(script: str, flags: list, cwd: Path) -> subprocess.Popen:
    """conftest.run_script's command, started in the background."""
    cwd.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(REPO / f"{script}.py"), *TINY, *NET_TINY[script], *map(str, flags)]
    return subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_kill_9_with_checkpoint_every_resumes_bit_identical_to_the_uninterrupted_run(pusht_zarr, tmp_path):
    """kill -9 mid-run with --checkpoint-every 20: the last of those checkpoints is kept, and the run resumes from it
    to the same weights, generator, losses and scores as the run that was never stopped (SIGTERM, which writes a
    checkpoint at any step: tests/test_paper_grid.py). That run also shows what a job log gets: the device line,
    and a progress bar redrawn at most once a minute when stderr is no terminal."""
    script = "dit1dlnet_pusht"
    flags = ["--dataset-path", pusht_zarr, "--seed", "5", "--total-steps", "200", "--eval-every", "200",
             "--eval-episodes", "1", "--num-envs", "1"]
    (tmp_path / "whole").mkdir()
    whole = run_script(script, flags + ["--save-model"], cwd=tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr
    reference = only_run_dir(tmp_path / "whole")
    expected = torch.load(reference / "checkpoint.pt", weights_only=False)
    expected_losses = tensorboard_scalars(reference, "losses/loss")
    expected_scores = json.loads((reference / "eval.json").read_text())["evaluations"][-1]["scores"]
    no_gpu = "" if torch.cuda.is_available() else " (--cuda is on, but torch sees no usable GPU: training falls back"
    assert whole.stdout.splitlines()[0].startswith("device: cpu" + no_gpu), whole.stdout
    assert whole.stderr.count("train:") <= 3, whole.stderr  # drawn at the start and at the end, not 10 times a second
    report = json.loads((reference / "eval.json").read_text())
    assert report["run"] == {"device": whole.stdout.splitlines()[0][len("device: "):], "tf32": True, "amp": "none",
                             "compile": False}
    assert [e["compiled_sampling"] for e in report["evaluations"]] == [False]

    killed = start_run(script, flags + ["--save-model", "--checkpoint-every", "20"], tmp_path / "kill")
    deadline = time.time() + 120
    while not list((tmp_path / "kill").glob("runs/*/checkpoint.pt")) and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    killed.kill()
    killed.communicate(timeout=60)
    assert killed.returncode == -signal.SIGKILL
    killed_dir = only_run_dir(tmp_path / "kill")
    killed_step = torch.load(killed_dir / "checkpoint.pt", weights_only=False)["step"]
    assert 0 < killed_step < 200 and killed_step % 20 == 0, killed_step

    expected_losses = dict(expected_losses)
    resumed = run_script(script, flags + ["--save-model", "--checkpoint-every", "20", "--resume",
                                          killed_dir / "checkpoint.pt"], cwd=tmp_path / "kill")
    assert resumed.returncode == 0, resumed.stderr
    final = torch.load(killed_dir / "checkpoint.pt", weights_only=False)
    assert final["step"] == 200
    assert_same_weights(expected, final)
    assert torch.equal(final["rng"]["generator"], expected["rng"]["generator"])
    losses = dict(tensorboard_scalars(killed_dir, "losses/loss"))  # the resumed run's values come last
    assert [losses[n] for n in range(killed_step + 1, 201)] == \
        [expected_losses[n] for n in range(killed_step + 1, 201)]
    assert_same_pusht_scores(json.loads((killed_dir / "eval.json").read_text())["evaluations"][-1]["scores"],
                             expected_scores)
