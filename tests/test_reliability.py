"""Regression tests for the reliability sweep: every case that once broke (a traceback, a silent failure,
bad data used silently, a state that looked complete but was not) is kept here, on tiny data made in the
test. Crashes are injected at the exact step (monkeypatching), never by timing."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
import torch
from conftest import run_cli
from synthetic_data import write_synthetic_dataset

from covpr.cli import main as covpr_main

TINY_TRAIN = ["--set", "train.epochs=1", "--set", "train.kmeans_images=12", "--set", "train.kmeans_features_per_image=8",
              "--set", "train.max_queries_per_epoch=8", "--set", "data.val_fraction=0", "--set", "data.image_size=32",
              "--set", "train.margin=0.5", "--no-progress"]


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    """Two train scenes and one test scene, 32 px, no val split."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "test": 1}, size=32,
                                   queries_per_scene=6)


@pytest.fixture(scope="module")
def syn_other(tmp_path_factory):
    """A different dataset of the same shape (another seed)."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn_other"), scenes={"train": 2, "test": 1}, size=32,
                                   queries_per_scene=6, seed=1)


def _weights_sha(run) -> str:
    ck = torch.load(run / "checkpoints/last.pt", weights_only=True)
    return hashlib.sha256(b"".join(v.numpy().tobytes() for v in ck["model"].values())).hexdigest()


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


# --- training: determinism, resume, validation rule --------------------------------------------------


def test_two_same_thread_training_runs_are_bit_identical(syn, tmp_path):
    """Two separate processes, 2 threads each: identical weights (k-means, steps, everything)."""
    runs = [tmp_path / "a", tmp_path / "b"]
    for run in runs:
        r = run_cli("covpr", "train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN,
                    "--set", "train.num_threads=2")
        assert r.returncode == 0, r.stderr
    assert _weights_sha(runs[0]) == _weights_sha(runs[1])
    logs = [[json.loads(x) for x in (r / "log.jsonl").read_text().splitlines()] for r in runs]
    assert [e for e in logs[0] if e["event"] == "start"][0]["threads"] == 2
    alphas = [[e["alpha"] for e in log if e["event"] == "kmeans"] for log in logs]
    assert alphas[0] == alphas[1] and alphas[0]


def test_resume_on_another_dataset_is_refused(syn, syn_other, tmp_path, capsys):
    run = tmp_path / "run"
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN]) == 0
    before = (run / "checkpoints/last.pt").read_bytes()
    rc = covpr_main(["train", str(run / "config.toml"), "--data", str(syn_other), "--out", str(run), "--resume",
                     "--set", "train.epochs=2", "--no-progress"])
    assert rc == 2
    _one_line_error(capsys, "--data", "not the dataset this run was trained on")
    assert (run / "checkpoints/last.pt").read_bytes() == before  # nothing touched
    ck = torch.load(run / "checkpoints/last.pt", weights_only=True)
    assert ck["dataset"]["manifest_sha256"] == hashlib.sha256((syn / "manifest.json").read_bytes()).hexdigest()


def test_epoch_without_validation_never_replaces_a_validated_best(syn, tmp_path, monkeypatch):
    """A validated best (epoch 1) is kept when a later epoch has no validation."""
    from covpr.config import load_config
    from covpr.training import trainer as T

    cfg = load_config("smoke", [a.split("=", 1)[0] + "=" + a.split("=", 1)[1] for a in TINY_TRAIN[1:-1:2]]
                      + ["train.epochs=2", "data.val_fraction=0.5"])
    tr = T.Trainer(cfg, syn, tmp_path / "run", progress=False)
    assert tr.val_split is not None
    tr.run_epoch()
    assert tr.best_epoch == 1 and tr.best_recall >= 0
    monkeypatch.setattr(tr, "validate", lambda: float("nan"))  # epoch 2 without validation
    tr.run_epoch()
    assert tr.best_epoch == 1
    assert torch.load(tmp_path / "run/checkpoints/best.pt", weights_only=True)["epoch"] == 1
    assert json.loads((tmp_path / "run/metrics.json").read_text())["epoch"] == 1


def test_run_without_validation_keeps_last_epoch_as_best(syn, tmp_path):
    run = tmp_path / "run"
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN,
                       "--set", "train.epochs=2"]) == 0
    best = torch.load(run / "checkpoints/best.pt", weights_only=True)
    assert best["epoch"] == 2 and best["best_recall"] == -1.0
    assert not (run / "metrics.json").exists()  # no validation: no validation metrics claimed


def test_disk_full_checkpoint_write_leaves_no_temp_file(tmp_path, monkeypatch):
    from covpr.config import load_config
    from covpr.models.placenet import build_placenet
    from covpr.training import checkpoint as C

    def full(obj, f, *a, **k):
        with open(f, "wb") as fh:
            fh.write(b"x" * 100)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(C.torch, "save", full)
    model = build_placenet("layer3", 4, "none", "none")
    with pytest.raises(OSError):
        C.save_checkpoint(tmp_path / "best.pt", load_config("smoke"), model, 1, -1.0, 1, [])
    assert list(tmp_path.iterdir()) == []


def test_weights_copied_dataset(syn, tmp_path):
    """A byte-identical copy of a dataset is the same dataset (the manifest hash, not the path, identifies it)."""
    copy = tmp_path / "copy"
    shutil.copytree(syn, copy)
    run = tmp_path / "run"
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN]) == 0
    assert covpr_main(["train", str(run / "config.toml"), "--data", str(copy), "--out", str(run), "--resume",
                       "--set", "train.epochs=2", "--no-progress"]) == 0
