"""``benchmarks/*.py --json PATH`` writes {"benchmark", "machine", "rates", "ratios"} with the named ratios
(tiny sizes here; the real runs are the scripts themselves)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def run_benchmark(name: str, tmp_path: Path, *args: str) -> dict:
    out = tmp_path / f"{name}.json"
    env = {**os.environ, "PYTHONPATH": str(REPO), "COVPR_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / f"{name}.py"), *args, "--json", str(out)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert {"benchmark", "machine", "rates", "ratios"} <= set(doc) and doc["benchmark"] == name
    assert all(isinstance(v, float) for v in [*doc["rates"].values(), *doc["ratios"].values()])
    return doc


def test_retrieval_json(tmp_path):
    doc = run_benchmark("retrieval", tmp_path, "--db", "600", "--queries", "20", "--dim", "32")
    assert {"torch_vs_faiss", "ivf_recall_of_exact_topk", "ivf_top1_agreement"} <= set(doc["ratios"])
    assert 0.0 <= doc["ratios"]["ivf_recall_of_exact_topk"] <= 1.0
    assert doc["exact_engine"] in ("faiss", "torch")


@pytest.mark.slow  # long: runs in `make test-scale` (CI runs it too), keeping `make test` short
@pytest.mark.gl
def test_render_fps_json(tmp_path):
    doc = run_benchmark("render_fps", tmp_path, "--scene", "box", "--sizes", "32", "--workers", "1",
                        "--frames", "4", "--rounds", "1")
    assert "ours_vs_bare_pyrender" in doc["ratios"] and doc["gl_device"].startswith("GL platform")


def test_compression_json(tmp_path):
    doc = run_benchmark("compression", tmp_path, "--train", "300", "--messages", "40", "--dim", "128", "--rank", "16")
    assert "mean_cos_none" in doc["ratios"] and doc["ratios"]["mean_cos_none"] > 0.99


@pytest.mark.gl
def test_scene_build_json_has_ratios_with_intervals(tmp_path):
    doc = run_benchmark("scene_build", tmp_path, "--seeds", "1", "--rounds", "2", "--block", "2",
                        "--families", "apartment")
    for name in ("procedural_vs_box_apartment", "procedural_vs_unlit_apartment", "untiled_vs_box_apartment",
                 "bare_rooms_vs_box_apartment", "bare_untiled_vs_box_apartment"):
        r = doc["ratios"]
        assert r[f"{name}_lo"] <= r[name] <= r[f"{name}_hi"] and r[name] > 0
    # the building without furniture has fewer triangles than the shipped one
    assert 0 < doc["rates"]["apartment_bare_rooms_triangles"] < doc["rates"]["apartment_triangles"]


@pytest.mark.gl
def test_render_beside_threads_json(tmp_path):
    doc = run_benchmark("render_beside_threads", tmp_path, "--rounds", "1", "--block", "2", "--switch-intervals", "0.005")
    for name in ("gil_free", "png_encoder@0.005", "python@0.005", "scene_build@0.005"):
        r = doc["ratios"]
        assert r[f"{name}_vs_alone_lo"] <= r[f"{name}_vs_alone"] <= r[f"{name}_vs_alone_hi"]


@pytest.mark.gl
def test_png_encode_json(tmp_path):
    doc = run_benchmark("png_encode", tmp_path, "--frames", "4", "--size", "32", "--rounds", "2")
    assert "shipped_speedup_vs_level_3_default_strategy" in doc["ratios"]
    assert doc["rates"]["file_kib_shipped"] > 0


def test_interleaved_takes_turns_and_rate_ratio_recovers_a_known_ratio():
    """interleaved: one warm-up call each, then every job once per round, in turn. rate_ratio: loops whose
    rates differ by exactly 2x in every round give 2, and a noisy pair gives an interval around its ratio."""
    import numpy as np

    sys.path.insert(0, str(REPO / "benchmarks"))
    from common import interleaved, rate_ratio

    calls: list[str] = []
    t = interleaved({"a": lambda: calls.append("a") or 3, "b": lambda: calls.append("b") or 5}, rounds=4)
    assert calls == ["a", "b"] * 5
    assert t["a"].shape == (4, 2) and (t["a"][:, 0] == 3).all() and (t["b"][:, 0] == 5).all()
    slow = np.array([[10, s] for s in (2.0, 2.2, 1.8, 2.4, 1.6, 2.0)])
    fast = slow.copy()
    fast[:, 1] /= 2
    assert rate_ratio(fast, slow) == pytest.approx((2.0, 2.0, 2.0))
    noisy = slow.copy()
    noisy[:, 1] = [1.0, 1.3, 0.8, 1.1, 0.9, 1.0]
    est, lo, hi = rate_ratio(noisy, slow)
    assert lo < est < hi and lo < 2.0 < hi
