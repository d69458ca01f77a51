"""End-to-end runs of dit1dlnet_pusht.py as a subprocess, with tiny flags: smoke, determinism, save/resume/eval-only,
and every bad input the script must refuse cleanly."""
import glob
import json
import os
import shutil
from pathlib import Path

import pytest
import torch

from conftest import REPO, assert_clean_error, run_script

SCRIPT = "dit1dlnet_pusht"


def only_run_dir(cwd) -> Path:
    runs = sorted(Path(cwd, "runs").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


def tensorboard_scalars(run_dir: Path, tag: str):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def test_smoke_train_eval_and_same_seed_same_losses(pusht_zarr, tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    first.mkdir(), second.mkdir()
    proc = run_script(SCRIPT, ["--dataset-path", pusht_zarr, "--seed", "3"], cwd=first)
    assert proc.returncode == 0, proc.stderr
    assert "parameters" in proc.stdout and "summary: LAST score=" in proc.stdout
    run_dir = only_run_dir(first)
    assert run_dir.name.startswith("pusht__dit1dlnet_pusht__3__")
    report = json.loads((run_dir / "eval.json").read_text())
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    for evaluation in report["evaluations"]:
        assert evaluation["seeds"] == [100000, 100001]
        assert len(evaluation["scores"]) == 2 and all(0.0 <= s <= 1.0 for s in evaluation["scores"])
        assert evaluation["score"] == pytest.approx(sum(evaluation["scores"]) / 2)
        assert evaluation["success_rate"] == sum(evaluation["successes"]) / 2
    summary = report["summary"]
    assert summary["last_step"] == 4
    assert summary["last_score"] == report["evaluations"][-1]["score"]
    assert summary["max_score"] == max(e["score"] for e in report["evaluations"])
    for tag in ("losses/loss", "charts/learning_rate", "charts/SPS", "eval/score", "eval/success_rate",
                "perf/inference_ms_per_chunk_batch1"):
        assert tensorboard_scalars(run_dir, tag), tag
    # the same seed again, with videos on (recording must not change training): identical losses and scores
    proc = run_script(SCRIPT, ["--dataset-path", pusht_zarr, "--seed", "3", "--capture-video",
                               "--video-episodes", "1"], cwd=second)
    assert proc.returncode == 0, proc.stderr
    other = only_run_dir(second)
    losses = tensorboard_scalars(run_dir, "losses/loss")
    assert len(losses) == 4
    assert losses == tensorboard_scalars(other, "losses/loss")
    assert json.loads((other / "eval.json").read_text())["evaluations"][-1]["scores"] == \
        report["evaluations"][-1]["scores"]
    videos = sorted(glob.glob(str(other / "videos" / "*" / "*.mp4")))
    assert [Path(v).parent.name for v in videos] == ["2", "4"]
    assert all(os.path.getsize(v) > 0 for v in videos)


def test_save_resume_matches_uninterrupted_run_and_eval_only(pusht_zarr, tmp_path):
    flags = ["--dataset-path", pusht_zarr, "--seed", "5", "--total-steps", "6", "--eval-every", "3", "--save-model"]
    proc = run_script(SCRIPT, flags + ["--keep-checkpoints"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    final = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert final["step"] == 6
    for key in ("model", "ema", "optimizer", "lr_scheduler", "step", "rng", "normalizer", "args"):
        assert key in final
    # "interrupt" at step 3: resume from that checkpoint and finish the run
    middle = tmp_path / "interrupted_at_3.pt"
    shutil.copyfile(run_dir / "checkpoint_3.pt", middle)
    assert torch.load(middle, weights_only=False)["step"] == 3
    proc = run_script(SCRIPT, flags + ["--resume", middle], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "resumed" in proc.stdout
    resumed = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert resumed["step"] == 6
    for part in ("model", "ema"):
        for name, tensor in final[part].items():
            assert torch.equal(tensor, resumed[part][name]), (part, name)
    report = json.loads((run_dir / "eval.json").read_text())
    assert [e["step"] for e in report["evaluations"]] == [3, 6]
    # the normalizer statistics travel with the checkpoint: evaluate with no dataset anywhere in reach
    elsewhere = tmp_path / "no_data"
    elsewhere.mkdir()
    proc = run_script(SCRIPT, ["--eval-only", "--checkpoint", run_dir / "checkpoint.pt", "--dataset-path",
                               "/nonexistent.zarr", "--eval-episodes", "2", "--num-envs", "2", "--max-episode-steps", "16",
                               "--num-threads", "1"],
                      cwd=elsewhere, tiny=False)
    assert proc.returncode == 0, proc.stderr
    evaluated = json.loads((only_run_dir(elsewhere) / "eval.json").read_text())
    assert evaluated["evaluations"][0]["step"] == 6
    assert evaluated["evaluations"][0]["scores"] == report["evaluations"][-1]["scores"]


# ------------------------------------------------------------------------------------------------------ bad input
def test_missing_dataset_path(tmp_path):
    proc = run_script(SCRIPT, ["--dataset-path", tmp_path / "nope.zarr"], cwd=tmp_path)
    assert_clean_error(proc, "nope.zarr", "does not exist")
    assert not (tmp_path / "runs").exists()


def test_no_dataset_anywhere_and_download_fails(tmp_path):
    """A copy of the script with no data/ or ../shared/data beside it, and an unreachable download URL."""
    home = tmp_path / "project"
    home.mkdir()
    shutil.copyfile(REPO / f"{SCRIPT}.py", home / f"{SCRIPT}.py")
    proc = run_script(SCRIPT, ["--dataset-url", "http://127.0.0.1:9/pusht.zip"], cwd=home, script_dir=home)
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


@pytest.mark.parametrize("damage,fragments", [
    (lambda p: shutil.rmtree(p / "data" / "keypoint"), ["'data/keypoint'"]),
    (lambda p: shutil.rmtree(p / "meta"), ["'meta/episode_ends'"]),
    (lambda p: os.remove(p / "data" / "action" / "1.0"), ["'data/action'", "missing 1 of"]),
    (_wrong_shape, ["'data/state'", "shape"]),
    (lambda p: shutil.rmtree(p), ["does not exist"]),
], ids=["missing-key", "missing-meta", "missing-chunk", "wrong-shape", "gone"])
def test_corrupt_zarr(small_zarr, tmp_path, damage, fragments):
    path = _damaged_copy(small_zarr, tmp_path, damage)
    proc = run_script(SCRIPT, ["--dataset-path", path], cwd=tmp_path)
    assert_clean_error(proc, *fragments)
    assert not (tmp_path / "runs").exists()


def test_not_a_zarr(tmp_path):
    bogus = tmp_path / "bogus.zarr"
    bogus.write_text("not a zarr store")
    proc = run_script(SCRIPT, ["--dataset-path", bogus], cwd=tmp_path)
    assert_clean_error(proc, "bogus.zarr")


@pytest.mark.parametrize("flags,fragments", [
    (["--action-steps", "16"], ["--action-steps 16", "horizon - obs_steps + 1 = 15"]),
    (["--d-model", "36", "--n-heads", "8"], ["--d-model 36", "--n-heads 8"]),
    (["--d-model", "64", "--n-groups", "16"], ["GroupNorm", "d/8=8", "--n-groups 16"]),
    (["--no-dit-blocks", "--no-cnn-decoder"], ["--no-dit-blocks", "--no-cnn-decoder"]),
    (["--eval-only"], ["--checkpoint"]),
    (["--resume", "missing.pt"], ["--resume missing.pt", "does not exist"]),
], ids=["action-steps", "heads", "groupnorm", "no-network", "eval-only-no-ckpt", "resume-missing"])
def test_incompatible_flags(pusht_zarr, tmp_path, flags, fragments):
    proc = run_script(SCRIPT, ["--dataset-path", pusht_zarr, *flags], cwd=tmp_path)
    assert_clean_error(proc, *fragments)
    assert not (tmp_path / "runs").exists()


def test_resume_with_a_different_architecture(pusht_zarr, tmp_path):
    proc = run_script(SCRIPT, ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "2"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    ckpt = run_dir / "checkpoint.pt"
    before = (ckpt.stat().st_mtime_ns, (run_dir / "eval.json").read_text())
    for flags, fragment in ((["--d-model", "64"], "--d-model 32 (you passed 64)"),
                            (["--residual", "single"], "--residual triple (you passed single)")):
        proc = run_script(SCRIPT, ["--dataset-path", pusht_zarr, "--resume", ckpt, "--total-steps", "4", *flags],
                          cwd=tmp_path)
        assert_clean_error(proc, "different architecture", fragment)
    proc = run_script(SCRIPT, ["--dataset-path", pusht_zarr, "--resume", run_dir / "eval.json"], cwd=tmp_path)
    assert_clean_error(proc, "not a readable checkpoint")
    assert (ckpt.stat().st_mtime_ns, (run_dir / "eval.json").read_text()) == before  # nothing overwritten
    assert len(list((tmp_path / "runs").iterdir())) == 1


def test_nan_loss_stops_and_keeps_last_good_checkpoint(pusht_zarr, tmp_path):
    # lr 10 without warm-up diverges within a few steps (at step 4 with these flags and seed)
    proc = run_script(SCRIPT, ["--dataset-path", pusht_zarr, "--save-model", "--total-steps", "40",
                               "--learning-rate", "10", "--lr-warmup-steps", "0", "--batch-size", "16"],
                      cwd=tmp_path)
    line = assert_clean_error(proc, "the loss became nan", "last good checkpoint")
    run_dir = only_run_dir(tmp_path)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    failed_at = int(line.split("at step ")[1].split(";")[0])
    assert ckpt["step"] < failed_at and f"step {ckpt['step']}" in line
    assert all(torch.isfinite(t).all() for t in ckpt["model"].values())
