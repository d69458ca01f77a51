"""End-to-end runs of the three Push-T scripts with tiny flags: smoke, determinism, save/resume/eval-only and the EMA
and learning-rate schedule on one set of subprocess runs per script, and every bad input a script must refuse
cleanly, in the test process (conftest.run_inline)."""
import glob
import json
import os
import shutil
from pathlib import Path

import pytest
import torch
import zarr

from conftest import (REPO, SCRIPTS, assert_clean_error, assert_same_pusht_scores, assert_same_weights, load_script,
                      only_run_dir, run_inline, run_script)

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
# to show), the same run again with videos, a resume of the first from its step-2 checkpoint, and an eval-only of its
# final checkpoint from a folder with no dataset in reach.
LR, WARMUP = 0.01, 2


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
        # the normalizer statistics travel with the checkpoint: evaluate with no dataset anywhere in reach
        evaluated = run_inline(script, ["--eval-only", "--checkpoint", run_dir / "checkpoint.pt", "--dataset-path",
                                        "/nonexistent.zarr", "--eval-episodes", "2", "--num-envs", "2",
                                        "--max-episode-steps", "16", "--num-threads", "1"], cwd=elsewhere, tiny=False)
        assert evaluated.returncode == 0, evaluated.stderr
        made[script] = {"proc": proc, "run_dir": run_dir, "report": report, "losses": losses, "final": final,
                        "checkpoints": checkpoints, "again": only_run_dir(second), "resumed": resumed,
                        "resumed_final": torch.load(run_dir / "checkpoint.pt", weights_only=False),
                        "resumed_report": json.loads((run_dir / "eval.json").read_text()),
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
def test_save_resume_matches_uninterrupted_run_and_eval_only(script, pusht_runs, pusht_zarr):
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
    # eval-only, with no dataset in reach, scores the final checkpoint as the run's own last evaluation did
    evaluated = runs["evaluated"]
    assert evaluated["evaluations"][0]["step"] == 4
    assert_same_pusht_scores(evaluated["evaluations"][0]["scores"], report["evaluations"][-1]["scores"])
    assert evaluated["evaluations"][0]["successes"] == report["evaluations"][-1]["successes"]
    assert evaluated["dataset"] == dataset  # the checkpoint's training data, though none is in reach here


@each_script
# ------------------------------------------------------------------------------------------------------ bad input
def test_missing_dataset_path(script, tmp_path):
    proc = run_inline(script, ["--dataset-path", tmp_path / "nope.zarr"], cwd=tmp_path)
    assert_clean_error(proc, "nope.zarr", "does not exist")
    assert not (tmp_path / "runs").exists()


@each_script
def test_no_dataset_anywhere_and_download_fails(script, tmp_path):
    """A copy of the script with no data/ or ../shared/data beside it, and an unreachable download URL."""
    home = tmp_path / "project"
    home.mkdir()
    shutil.copyfile(REPO / f"{script}.py", home / f"{script}.py")
    proc = run_inline(script, ["--dataset-url", "http://127.0.0.1:9/pusht.zip"], cwd=home, script_dir=home)
    line = assert_clean_error(proc, "no Push-T dataset found", "data/pusht/pusht_cchi_v7_replay.zarr",
                              "shared/data/pusht/pusht_cchi_v7_replay.zarr", "http://127.0.0.1:9/pusht.zip")
    assert "--dataset-path" in line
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
    ("eval-only-no-ckpt", ["--eval-only"], ["--checkpoint"]),
    ("resume-missing", ["--resume", "missing.pt"], ["--resume missing.pt", "does not exist"]),
    ("other-env", ["--env-id", "kitchen"], ["--env-id kitchen"]),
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
BAD_CASES = [pytest.param(script, flags, fragments, id=f"{script}-{name}")
             for script in SCRIPTS for name, flags, fragments in COMMON_BAD_FLAGS + BAD_FLAGS[script]]


@pytest.mark.parametrize("script,flags,fragments", BAD_CASES)
def test_incompatible_flags(script, pusht_zarr, tmp_path, flags, fragments):
    proc = run_inline(script, ["--dataset-path", pusht_zarr, *flags], cwd=tmp_path)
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
    line = assert_clean_error(proc, "the loss became nan", "last good checkpoint")
    run_dir = only_run_dir(tmp_path)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    failed_at = int(line.split("at step ")[1].split(";")[0])
    assert ckpt["step"] < failed_at and f"step {ckpt['step']}" in line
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
    assert_clean_error(proc, "the loss became nan at step 3", "last good checkpoint, step 2")
    assert ((run_dir / "checkpoint.pt").read_bytes(), (run_dir / "eval.json").read_text()) == before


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


def test_eval_only_with_another_scripts_checkpoint_is_one_line(pusht_zarr, tmp_path):
    proc = run_inline("diffusion_policy_unet", ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "1"],
                      cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    ckpt = only_run_dir(tmp_path) / "checkpoint.pt"
    for script in ("dit1dlnet_pusht", "diffusion_bc"):
        proc = run_inline(script, ["--eval-only", "--checkpoint", ckpt], cwd=tmp_path, tiny=False)
        assert_clean_error(proc, "written by diffusion_policy_unet.py", f"not {script}.py")
        proc = run_inline(script, ["--dataset-path", pusht_zarr, "--resume", ckpt], cwd=tmp_path)
        assert_clean_error(proc, "written by diffusion_policy_unet.py")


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
