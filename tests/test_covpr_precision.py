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
