"""Runs of the benchmark tooling: the side-by-side size/latency script, the plots, the results table, the Push-T
protocol re-evaluation and the dataset hash, and the generator diagnostics under scripts/."""
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import (REPO, assert_clean_error, assert_same_pusht_scores, content_sha256, load_script, only_run_dir,
                      run_inline)


def load_latency():
    return load_script("model_size_latency", REPO / "benchmarks" / "model_size_latency.py")


def test_model_size_latency_smoke(tmp_path):
    """The CPU-recipe Lift-ph networks through the CLI, eager and compiled (aot_eager: traced, no code generation),
    run from the repo root without --markdown: it prints its tables and leaves docs/benchmarks.md alone. Then
    --markdown's rewrite on a copy, and the paper-size networks (Table 4) built as the benchmark builds them."""
    bench = load_latency()
    out, doc = tmp_path / "latency.json", REPO / "docs" / "benchmarks.md"
    before = doc.read_bytes()
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "model_size_latency.py"), "--repeats", "1",
                           "--warmup", "0", "--configs", "lift-ph", "--sizes", "cpu_recipe", "--compile-backend",
                           "aot_eager", "--train-batch", "4", "--threads", "1", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    assert results["machine"]["threads"] == 1 and results["machine"]["matmul_peak_gflops"] > 0
    compiled = dict(results["compile"])
    assert compiled.pop("setup_s") > 0 and compiled == {"backend": "aot_eager", "mode": None, "dynamic": False}
    assert "configs" not in results  # the paper sizes' rows, which benchmarks/gpu_check.py reads, were not measured
    rows = results["sizes"]["cpu_recipe"]["lift-ph"]
    assert set(rows) == {"DiT1dLnet", "UNet (Chi)", "DiffusionBC (MLP sieve)"}
    # the networks, batches and envs of benchmarks/robomimic_cpu_recipe*.sh, read from those files
    assert rows["DiT1dLnet"]["changes"] == {"d_model": 128, "n_heads": 4, "n_res_blocks": 1}
    assert rows["UNet (Chi)"]["changes"] == {"down_dims": [32, 64, 128], "step_embed_dim": 128, "obs_embed_dim": 128}
    assert rows["DiffusionBC (MLP sieve)"]["changes"] == {}
    assert abs(rows["DiT1dLnet"]["params_m"] - 0.80) < 0.01  # "0.80M parameters on Lift-ph" (the recipe)
    assert [r["own_batch"] for r in rows.values()] == [64, 64, 512]
    assert all(r["eval_batch"] == 10 for r in rows.values())  # the recipes' --num-envs
    assert rows["DiffusionBC (MLP sieve)"]["passes_default"] == 58  # 50 DDPM steps + 8 Diffusion-X
    assert rows["DiT1dLnet"]["passes_default"] == rows["DiT1dLnet"]["passes_equal"] == 50
    for row in rows.values():
        assert all(row[k] > 0 for k in (
            "infer_b1_default_ms", "infer_b1_equal_ms", "infer_batch_default_ms", "infer_b1_default_compiled_ms",
            "infer_batch_default_compiled_ms", "compile_s_b1", "compile_s_batch", "train_own_batch_ms",
            "train_common_batch_ms", "flops_forward_b1", "aten_ops_forward_b1"))
        assert row["flops_forward_batch"] == 10 * row["flops_forward_b1"]  # matmuls and convolutions: linear in B
        for label in ("b1", "batch"):
            for mode, suffix in (("eager", ""), ("compiled", "_compiled")):
                seconds = row[f"infer_{label}_default{suffix}_ms"] / 1e3
                expected = row[f"flops_forward_{label}"] * row["passes_default"] / seconds / 1e9
                assert row[f"gflops_{label}_{mode}"] == pytest.approx(expected)
    assert "## lift-ph, CPU-recipe sizes" in proc.stdout and "DiT1dLnet d_model 128, n_heads 4" in proc.stdout
    assert "| DiT1dLnet | 1 | 50 |" in proc.stdout and "| DiT1dLnet | 10 | 50 |" in proc.stdout
    assert doc.read_bytes() == before
    # --markdown rewrites what it generated and keeps the hand-written section from its heading on
    copy = tmp_path / "benchmarks.md"
    copy.write_text("# old title\n\nold table\n\n## How to read these numbers\n\n- by hand\n")
    bench.rewrite_markdown(copy, bench.markdown_table(results))
    text = copy.read_text()
    assert text.startswith("# Model size and speed") and "old table" not in text
    assert text.endswith("\n## How to read these numbers\n\n- by hand\n") and text.count("by hand") == 1
    # the scripts' real default networks on lift-ph: the paper's Table 4 sizes
    built = {name: bench.Method(name, bench.load_script(per_config["lift-ph"]), "lift-ph", bench.CONFIGS["lift-ph"],
                                torch.device("cpu")) for name, per_config in bench.METHODS.items()}
    assert abs(built["DiT1dLnet"].params / 1e6 - 13.482) / 13.482 < 0.05
    assert abs(built["UNet (Chi)"].params / 1e6 - 68.913) / 68.913 < 0.01
    assert abs(built["DiffusionBC (MLP sieve)"].params / 1e6 - 0.834) / 0.834 < 0.10
    assert all(m.eval_batch == 50 and m.changes == {} for m in built.values())  # the paper's 50 episodes


def test_model_size_latency_counts_flops_and_operators_by_hand():
    """FLOPs of one DiT1dLnet forward (DiT blocks with attention, the CNN decoder) against a count by hand of its
    matmuls, convolutions and attention products, 2 per multiply-add, at two batches; the operator count of a
    Linear + ReLU (transpose, addmm, relu)."""
    bench, script = load_latency(), load_script("dit1dlnet_pusht")
    d, blocks, kernel, horizon, obs_steps, obs_dim, action_dim = 32, 2, 5, 16, 2, 20, 2
    args = script.Args(d_model=d, n_heads=4, n_dit_blocks=blocks, n_res_blocks=1, n_groups=4, kernel_size=kernel)
    model = script.build_model(args, obs_dim, action_dim)
    for batch in (1, 3):
        def linear(i, o, tokens=1):
            return 2 * batch * tokens * i * o

        def conv(i, o, k):
            return 2 * batch * horizon * i * o * k
        hand = linear(obs_steps * obs_dim, d) + linear(d, d)  # observation MLP
        hand += linear(d, 4 * d) + linear(4 * d, d) + linear(action_dim, d, horizon)  # step MLP, action input
        hand += blocks * (linear(d, 5 * d)  # adaLN modulation
                          + linear(d, 3 * d, horizon) + 2 * 2 * batch * horizon * horizon * d  # qkv, QK^T and AV
                          + linear(d, d, horizon) + linear(d, 4 * d, horizon) + linear(4 * d, d, horizon))
        in_ch = d
        for width in (d // 8, d // 4, d // 2):  # one ChiResidualBlock a stage, its 1x1 skip, the triple residual
            hand += conv(in_ch, width, kernel) + conv(width, width, kernel) + linear(d, 2 * width)
            hand += conv(in_ch, width, 1) + conv(action_dim, width, 1)
            in_ch = width
        hand += conv(d // 2, action_dim, 1)
        inputs = (torch.randn(batch, horizon, action_dim), torch.full((batch,), 4), torch.randn(batch, 2, obs_dim))
        assert bench.forward_flops(model, inputs) == hand
    assert bench.forward_ops(torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.ReLU()), (torch.randn(2, 4),)) == 3
    assert bench.forward_ops(model, inputs) > 50


def test_model_size_latency_compiled_network_samples_the_eager_chunk():
    """The benchmark's compiled denoising step (aot_eager), in the script's own sampling loop, draws the eager loop's
    chunk within 1e-5, as one graph for all five steps. The weights are perturbed off DiT's zero-initialised gates
    so that every layer counts."""
    bench, script = load_latency(), load_script("dit1dlnet_pusht")
    torch.manual_seed(0)
    model = script.build_model(script.Args(d_model=32, n_heads=4, n_dit_blocks=1, n_res_blocks=1, n_groups=4), 20, 2)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    counters = torch._dynamo.utils.counters
    torch._dynamo.reset()
    counters.clear()
    ddpm, obs = script.DDPM(5, "cpu"), torch.randn(3, 2, 20)
    compiled = bench.compile_network(ddpm.denoise_step, "aot_eager", torch.device("cpu"))
    eager = ddpm.sample(model.eval(), obs, 16, 2, torch.Generator().manual_seed(1))
    chunk = ddpm.sample(model, obs, 16, 2, torch.Generator().manual_seed(1), denoise_step=compiled)
    assert (chunk - eager).abs().max() < 1e-5 and eager.abs().max() > 0.1
    assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"]


def test_plot_learning_curves(tmp_path):
    for name, scores in (("a", [0.2, 0.5]), ("b", [0.3, 0.9])):
        (tmp_path / name).mkdir()
        evaluations = [{"step": 10 * (i + 1), "score": s, "success_rate": s / 2} for i, s in enumerate(scores)]
        (tmp_path / name / "eval.json").write_text(json.dumps({"evaluations": evaluations}))
    out = tmp_path / "curve.png"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "plot_learning_curves.py"), str(tmp_path / "a"),
                           str(tmp_path / "b"), "--labels", "A", "B", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the same label twice: two seeds of one method, drawn as a mean with a band
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "plot_learning_curves.py"), str(tmp_path / "a"),
                           str(tmp_path / "b"), "--labels", "A", "A", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_results_table_takes_last_and_the_best_of_the_last_10_then_mean_and_std_over_seeds(tmp_path):
    """Two seeds of 12 evaluations each. Seed 0's best score (step 1) lies outside its last 10; the mean and the
    sample standard deviation over the seeds are written out by hand."""
    runs = {0: ([0.99, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.5, 0.4, 0.3, 0.6], [0.9] + [0.1] * 10 + [0.2]),
            1: ([0.1] * 11 + [0.8], [0.0] * 5 + [0.5] + [0.0] * 6)}
    folders = []
    for seed, (scores, rates) in runs.items():
        folder = tmp_path / f"pusht__evidence_x__{seed}__123"
        folder.mkdir()
        evaluations = [{"step": 100 * (i + 1), "score": s, "success_rate": r, "eval_states": "dp"}
                       for i, (s, r) in enumerate(zip(scores, rates))]
        (folder / "eval.json").write_text(json.dumps({"evaluations": evaluations}))
        folders.append(str(folder))
    out = tmp_path / "table.json"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "results_table.py"), *folders, "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    [row] = json.loads(out.read_text())
    assert (row["env_id"], row["exp_name"], row["seeds"], row["protocols"]) == ("pusht", "evidence_x", [0, 1], ["dp"])
    # LAST: 0.6 and 0.8; MAX score: 0.8 (not 0.99) and 0.8; MAX success: 0.2 (not 0.9) and 0.5
    for metric, (mean, std) in {"last_score": (0.7, 0.1414213562), "max_score": (0.8, 0.0),
                                "last_success_rate": (0.1, 0.1414213562), "max_success_rate": (0.35, 0.2121320344)
                                }.items():
        assert row[metric][0] == pytest.approx(mean) and row[metric][1] == pytest.approx(std), metric
    assert "| pusht | evidence_x | 0, 1 | dp | 12 | 0.700 ± 0.141 |" in proc.stdout
    assert row["datasets"] == [] and "warning" not in proc.stderr  # these eval.json predate the dataset record


def test_results_table_lists_the_datasets_and_warns_when_seeds_learned_from_different_ones(tmp_path):
    folders = []
    for seed, sha in ((0, "a" * 64), (1, "a" * 64), (2, "b" * 64)):
        folder = tmp_path / f"square-ph__robo_x__{seed}__123"
        folder.mkdir()
        (folder / "eval.json").write_text(json.dumps({
            "dataset": {"path": "/data/low_dim_v15.hdf5", "sha256": sha, "episodes": 200, "frames": 40240,
                        "windows": 40240}, "evaluations": [{"step": 10, "score": 0.5, "success_rate": 0.5}]}))
        folders.append(str(folder))
    out = tmp_path / "table.json"
    command = [sys.executable, str(REPO / "benchmarks" / "results_table.py"), "--out", str(out)]
    proc = subprocess.run(command + folders[:2], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())[0]["datasets"] == ["a" * 64] and "warning" not in proc.stderr
    proc = subprocess.run(command + folders, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())[0]["datasets"] == ["a" * 64, "b" * 64]
    assert "warning: the seeds of square-ph robo_x learned from 2 different datasets (SHA-256 aaaaaaaaaaaa, " \
        "bbbbbbbbbbbb)" in proc.stderr
    # the content hash, where recorded, decides: two regenerations of the same demos (different file hashes, same
    # content) are one dataset, the same file bytes with other episodes selected are two
    for folder, (sha, content) in zip(folders, (("a" * 64, "c" * 64), ("b" * 64, "c" * 64), ("a" * 64, "d" * 64))):
        report = json.loads((Path(folder) / "eval.json").read_text())
        report["dataset"].update(sha256=sha, content_sha256=content)
        (Path(folder) / "eval.json").write_text(json.dumps(report))
    proc = subprocess.run(command + folders[:2], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())[0]["datasets"] == ["c" * 64] and "warning" not in proc.stderr
    proc = subprocess.run(command + folders, capture_output=True, text=True, timeout=120)
    assert json.loads(out.read_text())[0]["datasets"] == ["c" * 64, "d" * 64]
    assert "learned from 2 different datasets (SHA-256 cccccccccccc, dddddddddddd)" in proc.stderr
    # a group where one seed predates the content hash compares the files' hashes, not one kind against the other
    report = json.loads((Path(folders[2]) / "eval.json").read_text())
    del report["dataset"]["content_sha256"]
    report["dataset"]["sha256"] = "a" * 64
    (Path(folders[2]) / "eval.json").write_text(json.dumps(report))
    proc = subprocess.run(command + [folders[0], folders[2]], capture_output=True, text=True, timeout=120)
    assert json.loads(out.read_text())[0]["datasets"] == ["a" * 64] and "warning" not in proc.stderr
    # runs now record the path and the size in bytes: those two decide, between seeds that all record them...
    for folder, (path, size) in zip(folders, (("/data/low_dim_v15.hdf5", 100), ("/data/low_dim_v15.hdf5", 100),
                                               ("/data/low_dim_v15.hdf5", 101))):
        report = json.loads((Path(folder) / "eval.json").read_text())
        report["dataset"] = {"path": path, "bytes": size, "episodes": 200, "frames": 40240, "windows": 40240}
        (Path(folder) / "eval.json").write_text(json.dumps(report))
    proc = subprocess.run(command + folders[:2], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    table = json.loads(out.read_text())[0]
    assert table["datasets"] == ["/data/low_dim_v15.hdf5 (100 bytes)"] and table["dataset_kind"] == "bytes"
    assert "warning" not in proc.stderr
    proc = subprocess.run(command + folders, capture_output=True, text=True, timeout=120)
    assert json.loads(out.read_text())[0]["datasets"] == ["/data/low_dim_v15.hdf5 (100 bytes)",
                                                          "/data/low_dim_v15.hdf5 (101 bytes)"]
    assert "learned from 2 different datasets (path and size /data/low_dim_v15.hdf5 (100 bytes), " \
        "/data/low_dim_v15.hdf5 (101 bytes))" in proc.stderr
    # ...and beside a seed that recorded a hash and no size, the path alone
    old = {"path": "/data/low_dim_v15.hdf5", "sha256": "a" * 64, "episodes": 200, "frames": 40240, "windows": 40240}
    (Path(folders[2]) / "eval.json").write_text(json.dumps({"dataset": old, "evaluations": [
        {"step": 10, "score": 0.5, "success_rate": 0.5}]}))
    proc = subprocess.run(command + [folders[0], folders[2]], capture_output=True, text=True, timeout=120)
    table = json.loads(out.read_text())[0]
    assert table["datasets"] == ["/data/low_dim_v15.hdf5"] and table["dataset_kind"] == "path"
    assert "warning" not in proc.stderr
    (Path(folders[2]) / "eval.json").write_text(json.dumps({"dataset": {**old, "path": "/other/low_dim_v15.hdf5"},
                                                            "evaluations": [{"step": 10, "score": 0.5,
                                                                             "success_rate": 0.5}]}))
    proc = subprocess.run(command + [folders[0], folders[2]], capture_output=True, text=True, timeout=120)
    assert "learned from 2 different datasets (path /data/low_dim_v15.hdf5, /other/low_dim_v15.hdf5)" in proc.stderr


def test_results_table_gives_kitchen_runs_the_p_table(tmp_path):
    """A Kitchen run's evaluations carry p1..p7: the second table has LAST / MAX of p1..p4 (MAX of each p on its
    own, over the last 10 evaluations), and of Diffusion Policy's tasks / 7, derived from the episodes' task lists
    where an eval.json predates its record (distinct tasks: 1/7, 3/14, then 1/7)."""
    folder = tmp_path / "kitchen-complete__kitchen_x__0__123"
    folder.mkdir()
    ps = [[1.0, 0.5, 0.2, 0.0], [0.8, 0.8, 0.4, 0.1], [0.9, 0.6, 0.3, 0.05]]
    tasks = [[["microwave", "kettle"], []], [["microwave", "kettle", "microwave"], ["kettle"]], [["kettle"]] * 2]
    evaluations = [{"step": 10 * (i + 1), "score": sum(p) / 4, "success_rate": p[3], "tasks": tasks[i],
                    **{f"p{j + 1}": v for j, v in enumerate(p)}, "p5": 0.0, "p6": 0.0, "p7": 0.0}
                   for i, p in enumerate(ps)]
    (folder / "eval.json").write_text(json.dumps({"evaluations": evaluations}))
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "results_table.py"), str(folder)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert ("| kitchen-complete | kitchen_x | 0 | 0.900 ± 0.000 / 1.000 ± 0.000 | 0.600 ± 0.000 / 0.800 ± 0.000 | "
            "0.300 ± 0.000 / 0.400 ± 0.000 | 0.050 ± 0.000 / 0.100 ± 0.000 | 0.143 ± 0.000 / 0.214 ± 0.000 |") \
        in proc.stdout
    assert "| kitchen-complete | kitchen_x | 0 | - | 3 | 0.463 ± 0.000 | 0.050 ± 0.000 | 0.525 ± 0.000 |" \
        in proc.stdout


def test_results_table_gives_each_runs_speed(tmp_path):
    """8,000 steps in 400 training seconds is 20.0 steps/s; the median of 90, 110 and 300 ms is 110; the evaluations
    took 60 to 75 s. A run whose evaluations carry no timings gets no speed row."""
    timed = tmp_path / "square-ph__robo_x__0__123"
    timed.mkdir()
    evaluations = [{"step": 2000 * (i + 1) + (2000 if i == 2 else 0), "score": 0.5, "success_rate": 0.5,
                    "train_seconds": t, "eval_seconds": e, "inference_ms_batch1": ms}
                   for i, (t, e, ms) in enumerate([(90.0, 75.0, 300.0), (180.0, 60.0, 90.0), (400.0, 70.0, 110.0)])]
    (timed / "eval.json").write_text(json.dumps({"evaluations": evaluations}))
    untimed = tmp_path / "square-ph__robo_y__0__124"
    untimed.mkdir()
    (untimed / "eval.json").write_text(json.dumps({"evaluations": [{"step": 10, "score": 1.0, "success_rate": 1.0}]}))
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "results_table.py"), str(timed), str(untimed)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "| square-ph__robo_x__0__123 | 8000 | 20.0 | 110 | 60-75 |" in proc.stdout
    assert "| square-ph__robo_y__0__124 |" not in proc.stdout


def test_plot_ablations_draws_the_mean_of_each_variants_best_evaluations(tmp_path):
    # two seeds of the full model and one of only-DiT; MAX is the best evaluation of each run, then the mean
    runs = {"pusht__evidence_dit1dlnet__0__1": [0.5, 0.9, 0.8], "pusht__evidence_dit1dlnet__1__2": [0.6, 0.7, 0.7],
            "pusht__evidence_only_dit__0__3": [0.2, 0.4, 0.3]}
    for name, scores in runs.items():
        (tmp_path / name).mkdir()
        evaluations = [{"step": 10 * (i + 1), "score": s, "success_rate": s / 2, "eval_states": "dp"}
                       for i, s in enumerate(scores)]
        (tmp_path / name / "eval.json").write_text(json.dumps({"evaluations": evaluations}))
    out = tmp_path / "bars.png"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "plot_ablations.py"),
                           *[str(tmp_path / n) for n in runs], "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = [line for line in proc.stdout.splitlines() if "MAX score" in line]
    # (0.9 + 0.7) / 2 = 0.8, sample std of (0.9, 0.7) = 0.141; success halves both
    assert lines[0] == "full: MAX score 0.800 ± 0.141, MAX success 0.400 ± 0.071 (2 seeds)", lines
    assert lines[1] == "only DiT: MAX score 0.400 ± 0.000, MAX success 0.200 ± 0.000 (1 seeds)", lines
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "plot_ablations.py"), str(tmp_path / "none")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "error:" in proc.stderr


def test_robomimic_demo_stats_against_analytic_motions(tmp_path):
    """Lengths, jerk and idle fraction of hand-made demos whose values are known in closed form."""
    import h5py
    import numpy as np

    path = tmp_path / "mh.hdf5"
    t = np.arange(20, dtype=np.float64)
    line = np.stack([0.01 * t, 0 * t, 0 * t], 1)  # constant velocity: no jerk, never idle
    cubic = np.stack([1e-4 * t ** 3, 0 * t, 0 * t], 1)  # third difference 6e-4 m every step
    paused = np.concatenate([line[:10], np.repeat(line[9:10], 10, 0)])  # moves for 9 steps, then holds for 10
    with h5py.File(path, "w") as f:
        for i, p in enumerate((line, cubic, paused)):
            actions = np.zeros((len(p), 7))
            actions[:, :3] = p
            f.create_dataset(f"data/demo_{i}/actions_abs", data=actions)
        f.create_dataset("mask/better", data=np.array([b"demo_0", b"demo_1"]))
        f.create_dataset("mask/worse", data=np.array([b"demo_2"]))
    out = tmp_path / "stats.json"
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "robomimic_demo_stats.py"), str(path),
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(out.read_text())[str(path)]
    assert stats["all"]["demos"] == 3 and stats["all"]["length_mean"] == 20
    assert stats["better"]["demos"] == 2 and "okay" not in stats
    # better: jerk of the line 0 and of the cubic 6e-4 / 0.05^3 = 4.8 m/s^3; the line is never idle, the cubic's
    # first two steps (1e-4 and 7e-4 m) are under 1 mm: idle (0 + 2/19) / 2
    assert abs(stats["better"]["jerk_mean"] - (0 + 4.8) / 2) < 1e-9
    assert abs(stats["better"]["idle_mean"] - 1 / 19) < 1e-12
    # worse: 10 of its 19 steps hold still
    assert abs(stats["worse"]["idle_mean"] - 10 / 19) < 1e-12
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "robomimic_demo_stats.py"),
                           str(tmp_path / "missing.hdf5")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.startswith("error:")


# -------------------------------------------------------------------------------------------- Push-T protocols
def test_pusht_protocols_reevaluates_every_checkpoint_of_a_run_as_a_run_of_its_own(pusht_zarr, tmp_path):
    """A run folder with checkpoint_2.pt, checkpoint_4.pt and checkpoint.pt (step 4 again): one evaluation per step,
    from gym-pusht's states for the run's own evaluation seeds, by the script's evaluate (the same scores as the
    tool's functions called here), in a run folder that results_table.py reads as a group of its own."""
    proc = run_inline("dit1dlnet_pusht", ["--dataset-path", pusht_zarr, "--seed", "3", "--save-model",
                                          "--keep-checkpoints"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    work = tmp_path / "protocols"
    work.mkdir()
    tool = REPO / "benchmarks" / "pusht_protocols.py"
    proc = run_inline(tool.stem, [run_dir, "--protocol", "gym", "--num-threads", "1"], cwd=work, tiny=False,
                      script_dir=tool.parent)
    assert proc.returncode == 0, proc.stderr
    out = only_run_dir(work)
    assert out.name.startswith("pusht__dit1dlnet_pusht-gym__3__")
    report = json.loads((out / "eval.json").read_text())
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert report["dataset"] == ckpt["dataset"] and report["source_run"] == run_dir.name
    assert report["protocol"] == "gym" and [e["step"] for e in report["evaluations"]] == [2, 4]
    protocols = load_script("pusht_protocols", tool)
    pusht = protocols.load_script("dit1dlnet_pusht.py")
    flags = protocols.Args(str(run_dir), "gym", num_threads=1)
    for evaluation in report["evaluations"]:
        assert evaluation["eval_states"] == "gym" and evaluation["seeds"] == [100000, 100001]
        np.testing.assert_array_equal(evaluation["initial_states"],
                                      [protocols.gym_initial_state(seed) for seed in (100000, 100001)])
        path = run_dir / f"checkpoint_{evaluation['step']}.pt"
        again = protocols.evaluate_checkpoint(pusht, torch.load(path, weights_only=False), str(path), flags)
        assert_same_pusht_scores(again["scores"], evaluation["scores"])
        assert again["successes"] == evaluation["successes"]
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "results_table.py"), str(run_dir), str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "| pusht | dit1dlnet_pusht | 3 | dp |" in proc.stdout
    assert "| pusht | dit1dlnet_pusht-gym | 3 | gym |" in proc.stdout
    # a folder without checkpoints, or another family's checkpoint, is one error line
    proc = run_inline(tool.stem, [work, "--protocol", "single"], cwd=tmp_path, tiny=False, script_dir=tool.parent)
    assert_clean_error(proc, "holds no checkpoint_<step>.pt or checkpoint.pt")
    torch.save({**ckpt, "script": "dit1dlnet_robomimic.py"}, tmp_path / "robomimic.pt")
    proc = run_inline(tool.stem, [tmp_path / "robomimic.pt", "--protocol", "single"], cwd=tmp_path, tiny=False,
                      script_dir=tool.parent)
    assert_clean_error(proc, "written by dit1dlnet_robomimic.py, not by a Push-T script")


def test_reevaluate_run_evaluates_each_kept_checkpoint_as_evaluate_checkpoint_does(small_zarr, tmp_path):
    """benchmarks/reevaluate_run.py over a run with --keep-checkpoints (checkpoint_2.pt, checkpoint_4.pt): one
    evaluation per kept checkpoint, in step order, with other evaluation flags, each the one that
    benchmarks/evaluate_checkpoint.py gives that checkpoint with the same flags; in a run folder of its own named
    by the tag. A folder without kept checkpoints, and an architecture flag, are one error line."""
    proc = run_inline("dit1dlnet_pusht", ["--dataset-path", small_zarr, "--seed", "3", "--save-model",
                                          "--keep-checkpoints"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = only_run_dir(tmp_path)
    tools = REPO / "benchmarks"
    flags = "--eval-seed 7 --eval-episodes 3 --num-envs 2"
    work = tmp_path / "reevaluated"
    work.mkdir()
    proc = run_inline("reevaluate_run", [run_dir, "--tag", "seed7", f"--flags={flags}"], cwd=work, tiny=False,
                      script_dir=tools)
    assert proc.returncode == 0, proc.stderr
    out = only_run_dir(work)
    assert out.name.startswith("pusht__dit1dlnet_pusht-seed7__3__")
    report = json.loads((out / "eval.json").read_text())
    assert report["source_run"] == run_dir.name and report["eval_flags"] == flags
    assert report["dataset"] == torch.load(run_dir / "checkpoint.pt", weights_only=False)["dataset"]
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    for evaluation in report["evaluations"]:
        path = run_dir / f"checkpoint_{evaluation['step']}.pt"
        assert evaluation["checkpoint"] == str(path) and evaluation["seeds"] == [7, 8, 9]
        alone = tmp_path / f"alone_{evaluation['step']}"
        alone.mkdir()
        proc = run_inline("evaluate_checkpoint", [path, *flags.split()], cwd=alone, tiny=False, script_dir=tools)
        assert proc.returncode == 0, proc.stderr
        [expected] = json.loads((only_run_dir(alone) / "eval.json").read_text())["evaluations"]
        assert expected["step"] == evaluation["step"] and expected["seeds"] == evaluation["seeds"]
        assert expected["initial_states"] == evaluation["initial_states"]
        assert_same_pusht_scores(evaluation["scores"], expected["scores"])
        assert evaluation["successes"] == expected["successes"]
    # the evaluations differ between the checkpoints: each was evaluated with its own weights
    assert report["evaluations"][0]["scores"] != report["evaluations"][1]["scores"]
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = run_inline("reevaluate_run", [empty, "--tag", "x"], cwd=empty, tiny=False, script_dir=tools)
    assert_clean_error(proc, "holds no checkpoint_<step>.pt", "--keep-checkpoints")
    proc = run_inline("reevaluate_run", [run_dir, "--tag", "x", "--flags=--d-model 64"], cwd=empty, tiny=False,
                      script_dir=tools)
    assert_clean_error(proc, "--d-model: fixed by the checkpoint")
    assert not (empty / "runs").exists()


# ------------------------------------------------------------------------------------------------- dataset hash
def test_dataset_hash_names_the_bytes_not_the_place(tmp_path):
    """A file's hash is the SHA-256 of its bytes (hashlib); a folder's (a zarr store) follows every file's bytes and
    name, and not where the folder lies."""
    tool = REPO / "benchmarks" / "dataset_hash.py"
    (tmp_path / "a.bin").write_bytes(b"push-t" * 1000)
    proc = subprocess.run([sys.executable, str(tool), str(tmp_path / "a.bin")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == {"path": str((tmp_path / "a.bin").resolve()),
                                       "sha256": hashlib.sha256(b"push-t" * 1000).hexdigest()}
    sha256 = load_script("dataset_hash", tool).file_sha256
    store = tmp_path / "store.zarr"
    (store / "data" / "action").mkdir(parents=True)
    (store / "data" / "action" / "0.0").write_bytes(bytes(range(256)))
    (store / ".zgroup").write_text('{"zarr_format": 2}')
    original = sha256(str(store))
    copy = tmp_path / "elsewhere" / "copy.zarr"
    shutil.copytree(store, copy)
    assert sha256(str(copy)) == original
    (copy / "data" / "action" / "0.0").write_bytes(bytes(range(255)) + b"\x00")  # one byte changed
    assert sha256(str(copy)) != original
    shutil.rmtree(copy)
    shutil.copytree(store, copy)
    (copy / "data" / "action" / "0.0").rename(copy / "data" / "action" / "1.0")  # same bytes, another chunk
    assert sha256(str(copy)) != original
    shutil.rmtree(copy)
    shutil.copytree(store, copy)
    (copy / ".zgroup").write_text('{"zarr_format": 3}')  # zarr's hidden metadata files count too
    assert sha256(str(copy)) != original


def test_dataset_hash_content_is_the_hash_of_the_arrays_the_script_trains_on(small_zarr):
    """--content: keypoint observations (state_to_obs is pinned against the dataset's own keypoints in
    test_pusht_units), actions, episode ends and the training episodes, read here with zarr itself; another
    --max-train-episodes selects other episodes and hashes differently."""
    import zarr

    command = [sys.executable, str(REPO / "benchmarks" / "dataset_hash.py"), small_zarr, "--content",
               "dit1dlnet_pusht.py"]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    store = zarr.open(small_zarr, mode="r")
    ends = store["meta/episode_ends"][:]
    obs = load_script("dit1dlnet_pusht").state_to_obs(store["data/state"][:], "keypoints")
    assert report["content_sha256"] == content_sha256(
        [obs, store["data/action"][:].astype(np.float32), ends.astype(np.int64), np.arange(len(ends))])
    proc = subprocess.run(command + ["--flags=--max-train-episodes 2"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["content_sha256"] != report["content_sha256"]
    assert json.loads(proc.stdout)["sha256"] == report["sha256"]


def test_compare_runs_against_textbook_values(tmp_path):
    """benchmarks/compare_runs.py: Fisher's exact test on the lady-tasting-tea table [[3, 1], [1, 3]] is 34/70 =
    0.4857 (two-sided); the exact permutation test of seed means [1, 2, 3] against [4, 5, 6] finds 2 of the 20 splits
    as extreme (p = 0.1); neither separates. All-success against all-failure over 3 x 50 episodes does."""
    compare = load_script("compare_runs", REPO / "benchmarks" / "compare_runs.py").compare

    def run(name, score, scores, successes):
        folder = tmp_path / name
        folder.mkdir()
        evaluation = {"step": 10, "score": score, "success_rate": sum(successes) / max(len(successes), 1),
                      "scores": scores, "successes": successes}
        (folder / "eval.json").write_text(json.dumps({"evaluations": [{**evaluation, "step": 5}, evaluation]}))
        return str(folder)

    a = [run("a0", 1.0, [1.0, 1.0], [True, True]), run("a1", 2.0, [1.0, 0.0], [True, False]),
         run("a2", 3.0, [], [])]
    b = [run("b0", 4.0, [0.0, 0.0], [False, False]), run("b1", 5.0, [1.0, 0.0], [True, False]),
         run("b2", 6.0, [], [])]
    result = compare(a, b)
    assert result["fisher_p"] == pytest.approx(34 / 70)
    assert result["permutation_p"] == pytest.approx(0.1)
    assert result["successes"] == {"a": 3, "b": 1} and result["episodes"] == {"a": 4, "b": 4}
    assert result["mean_std"]["a"] == pytest.approx((2.0, 1.0)) and result["verdict"] == "not separated"
    good = [run(f"g{i}", 0.9 + i / 100, [1.0] * 50, [True] * 50) for i in range(3)]
    bad = [run(f"x{i}", 0.1 + i / 100, [0.0] * 50, [False] * 50) for i in range(3)]
    assert compare(good, bad)["verdict"] == "a ahead" and compare(bad, good)["verdict"] == "b ahead"
