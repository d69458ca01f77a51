"""Smoke runs of the benchmark tooling: the side-by-side size/latency script and the learning-curve plot."""
import json
import subprocess
import sys

from conftest import REPO


def test_model_size_latency_smoke(tmp_path):
    """Run from the repo root without --markdown: it prints its tables and leaves docs/benchmarks.md alone."""
    out, doc = tmp_path / "latency.json", REPO / "docs" / "benchmarks.md"
    before = doc.read_bytes()
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "model_size_latency.py"), "--repeats", "1",
                           "--warmup", "0", "--configs", "lift-ph", "--eval-batch", "2", "--train-batch", "4",
                           "--threads", "1", "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    assert results["machine"]["threads"] == 1
    rows = results["configs"]["lift-ph"]
    assert set(rows) == {"DiT1dLnet", "UNet (Chi)", "DiffusionBC (MLP sieve)"}
    # the scripts' real default networks on lift-ph: the paper's Table 4 sizes
    assert abs(rows["DiT1dLnet"]["params_m"] - 13.482) / 13.482 < 0.05
    assert abs(rows["UNet (Chi)"]["params_m"] - 68.913) / 68.913 < 0.01
    assert abs(rows["DiffusionBC (MLP sieve)"]["params_m"] - 0.834) / 0.834 < 0.10
    assert rows["DiffusionBC (MLP sieve)"]["passes_default"] == 58  # 50 DDPM steps + 8 Diffusion-X
    assert rows["DiT1dLnet"]["passes_default"] == rows["DiT1dLnet"]["passes_equal"] == 50
    for row in rows.values():
        assert all(row[k] > 0 for k in ("infer_b1_default_ms", "infer_b1_equal_ms", "infer_batch_default_ms",
                                        "train_own_batch_ms", "train_common_batch_ms"))
    assert "| DiT1dLnet | 13.9" in proc.stdout and "68.913" in proc.stdout
    assert doc.read_bytes() == before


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
