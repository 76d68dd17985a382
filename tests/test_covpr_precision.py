"""train.precision = "bf16" on a CPU without native bfloat16 (AVX2 only: oneDNN falls back to reference
kernels, about 10x slower than fp32) warns, and the run's start line records ``bf16_native``."""

from __future__ import annotations

import json

import pytest
from synthetic_data import write_synthetic_dataset

from covpr.config import load_config
from covpr.models.precision import native_bf16
from covpr.training import trainer as T


def test_native_bf16_is_a_bool():
    assert isinstance(native_bf16(), bool) and isinstance(native_bf16("cpu"), bool)


def test_bf16_without_native_support_warns_and_is_logged(tmp_path, monkeypatch):
    data = write_synthetic_dataset(tmp_path / "syn", scenes={"train": 2, "test": 1}, size=32, room_m=(4.0, 3.0),
                                   yaws=2, queries_per_scene=2, max_collaborators=1)
    monkeypatch.setattr(T, "native_bf16", lambda device="cpu": False)
    cfg = load_config("smoke", ["train.precision=bf16", "train.kmeans_images=8", "train.kmeans_features_per_image=8",
                                "data.image_size=32", "data.val_fraction=0", "train.num_threads=1"])
    with pytest.warns(UserWarning, match="without native bfloat16"):
        T.Trainer(cfg, data, tmp_path / "run", progress=False)
    start = json.loads((tmp_path / "run" / "log.jsonl").read_text().splitlines()[0])
    assert start["event"] == "start" and start["bf16_native"] is False


def test_fp32_and_bf16_runs_of_one_seed_start_from_the_same_weights(tmp_path):
    """The k-means centroid init runs before the bf16 model goes channels_last, so the two arms of the
    paired recall test (benchmarks/precision_recall.py) start from identical weights."""
    import warnings

    import torch

    data = write_synthetic_dataset(tmp_path / "syn", scenes={"train": 2, "test": 1}, size=32, room_m=(4.0, 3.0),
                                   yaws=2, queries_per_scene=2, max_collaborators=1)
    states = {}
    for prec in ("fp32", "bf16"):
        cfg = load_config("smoke", [f"train.precision={prec}", "train.kmeans_images=8",
                                    "train.kmeans_features_per_image=8", "data.image_size=32", "data.val_fraction=0",
                                    "train.num_threads=1"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            tr = T.Trainer(cfg, data, tmp_path / prec, progress=False)
        states[prec] = tr.model.state_dict()
    assert tr.model.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    for k, v in states["fp32"].items():
        assert torch.equal(v, states["bf16"][k]), k


def test_precision_recall_verdict_needs_the_interval_inside_the_margin_and_enough_groups():
    import sys
    from pathlib import Path
    from types import SimpleNamespace

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from precision_recall import verdict

    est = lambda lo, hi: SimpleNamespace(ci95=(lo, hi))  # noqa: E731
    assert verdict(est(-0.02, 0.025), 1000, 0.03, 1000) == "equivalent"
    assert verdict(est(-0.02, 0.025), 999, 0.03, 1000) == "not decided at this size"  # too few groups
    assert verdict(est(-0.04, 0.01), 5000, 0.03, 1000) == "not decided at this size"  # crosses the margin
    assert verdict(est(-0.09, -0.04), 5000, 0.03, 1000) == "not equivalent"


def test_precision_recall_checkpoint_mode_pairs_one_model_in_two_precisions(tmp_path, capsys):
    """``--checkpoint``: no training; one model's test-split hits in fp32 and under bf16 autocast, paired."""
    import hashlib
    import sys
    from pathlib import Path

    import numpy as np
    import torch

    from covpr.config import config_from_dict
    from covpr.models.placenet import PlaceNet
    from covpr.training.checkpoint import save_checkpoint

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from precision_recall import main

    data = write_synthetic_dataset(tmp_path / "syn", scenes={"test": 3}, size=32, yaws=2, queries_per_scene=4,
                                   max_collaborators=1)
    cfg = config_from_dict({"model": {"layer": "layer3", "num_clusters": 4}, "data": {"image_size": 32}})
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    torch.manual_seed(0)
    save_checkpoint(run / "checkpoints" / "best.pt", cfg, PlaceNet("layer3", 4, "none"), 1, -1.0, -1, [])
    out = tmp_path / "pr.json"
    assert main(["--checkpoint", str(run), "--data", str(data), "--json", str(out)]) == 0  # a run folder: best.pt
    doc = json.loads(out.read_text())
    pq = doc["per_query"]
    h32, h16 = (np.array(pq["hits_at_1"][p], dtype=np.float64) for p in ("fp32", "bf16"))
    assert len(h32) == len(h16) == len(pq["query_id"]) == len(pq["scene_id"]) == 12
    assert set(h32) <= {0.0, 1.0} and set(h16) <= {0.0, 1.0} and len(set(pq["scene_id"])) == 3
    d = doc["recall_at_1_diff"]
    assert d["n"] == 12 and d["scenes"] == 3
    assert d["bf16_minus_fp32"] == pytest.approx(float((h16 - h32).mean()))
    assert doc["recall_at_1"] == pytest.approx({"fp32": h32.mean(), "bf16": h16.mean()})
    assert doc["verdict"] == "not decided at this size" and doc["min_groups"] == 1000
    assert doc["checkpoint_sha256"] == hashlib.sha256((run / "checkpoints" / "best.pt").read_bytes()).hexdigest()
    assert doc["dataset"]["manifest_sha256"] == hashlib.sha256((data / "manifest.json").read_bytes()).hexdigest()
    assert isinstance(doc["bf16_native"], bool) and set(doc["wall_s"]) == {"fp32", "bf16"}
    assert doc["image_size"] == 32 and doc["machine"]
    capsys.readouterr()

    no_test = write_synthetic_dataset(tmp_path / "notest", scenes={"train": 1}, size=32, yaws=2, queries_per_scene=2,
                                      max_collaborators=1)
    bad = tmp_path / "bad.json"
    for argv, option in ((["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(data)], "--checkpoint"),
                         (["--checkpoint", str(tmp_path / "syn"), "--data", str(data)], "--checkpoint"),
                         (["--checkpoint", str(run), "--data", str(no_test)], "--data"),
                         (["--checkpoint", str(run), "--data", str(tmp_path / "nowhere")], "--data")):
        assert main([*argv, "--json", str(bad)]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith(f"error: {option}") and err.count("\n") == 1, err
        assert not bad.exists()
