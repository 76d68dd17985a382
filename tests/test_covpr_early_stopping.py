"""Early stopping (train.patience): stops on a validation plateau, records why in summary.json, logs the
per-epoch train loss and val recall@1/5/10, and a run killed during its 3rd epoch and resumed ends with the
same weights, logs and summary as an uninterrupted one. The kill is an exception raised from a step at a
fixed point (no timing), and the validation recall follows a fixed script so that the plateau falls on a
known epoch whatever the tiny model learns; the real validation still runs (and writes metrics.json)."""

from __future__ import annotations

import json

import pytest
import torch
from synthetic_data import write_synthetic_dataset

from covpr.config import load_config
from covpr.training.trainer import CKPT_DIR, SUMMARY_JSON, Trainer, epoch_checkpoints

SCRIPT = [0.2, 0.5, 0.5, 0.9, 0.1]  # best at epoch 2; epoch 3 does not beat it (an equal recall is no gain)
SETS = ["train.epochs=5", "train.patience=1", "train.batch_size=2", "train.max_queries_per_epoch=4",
        "train.lr_step_epochs=2", "train.kmeans_images=12", "train.kmeans_features_per_image=8",
        "data.image_size=32", "train.margin=0.5", "train.num_threads=1"]  # 1: no thread contention on a busy machine


class Killed(Exception):
    pass


class Scripted(Trainer):
    """Validation runs for real; the recall@1 it reports follows SCRIPT. ``kill_at``: raise after that many
    training steps (counted from this object's start), the step itself done."""

    kill_at: int | None = None

    def validate(self) -> float:
        super().validate()
        return SCRIPT[self.epoch - 1]

    def train_step(self, *args):
        out = super().train_step(*args)
        self.steps = getattr(self, "steps", 0) + 1
        if self.kill_at is not None and self.steps == self.kill_at:
            raise Killed
        return out


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "val": 1, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=2, queries_per_scene=4)


@pytest.fixture(scope="module")
def straight(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "straight"
    return run, Scripted(load_config("smoke", SETS), data, run, progress=False).run()


def _log(run, event):
    drop = ("seconds", "images_per_s")
    return [{k: v for k, v in r.items() if not k.endswith(drop)}
            for r in map(json.loads, (run / "log.jsonl").read_text().splitlines()) if r["event"] == event]


def test_stops_on_plateau_and_records_why(straight):
    run, summary = straight
    assert summary.stop_reason == "plateau" and summary.epochs == 3 and summary.best_epoch == 2
    doc = json.loads((run / SUMMARY_JSON).read_text())
    assert doc["stopped"] == "plateau" and doc["epochs_run"] == 3 and doc["max_epochs"] == 5
    assert doc["best_epoch"] == 2 and doc["best_val_recall@1"] == 0.5 and doc["validation"] == "val"
    assert [e["val_recall@1"] for e in doc["epochs"]] == SCRIPT[:3]
    assert [e["checkpoint"] for e in doc["epochs"]] == [f"{CKPT_DIR}/epoch_{e:03d}.pt" for e in range(1, 4)]
    assert [p.name for p in epoch_checkpoints(run)] == [f"epoch_{e:03d}.pt" for e in range(1, 4)]
    epochs = _log(run, "epoch")
    assert [e["epoch"] for e in epochs] == [1, 2, 3]
    for e in epochs:  # train loss and val recall@1/5/10 per epoch (5 and 10 from the real validation)
        assert e["loss"] >= 0 and 0 <= e["val_recall@5"] <= e["val_recall@10"] <= 1
    assert [e["lr"] for e in epochs] == pytest.approx([1e-4, 1e-4, 5e-5])  # the schedule still steps
    assert _log(run, "stop")[-1]["reason"] == "plateau"
    assert json.loads((run / "metrics.json").read_text())["epoch"] == 2  # best.pt's validation


def test_killed_in_epoch_3_and_resumed_equals_uninterrupted(straight, data, tmp_path):
    run, _ = straight
    split = tmp_path / "split"
    tr = Scripted(load_config("smoke", SETS), data, split, progress=False)
    tr.kill_at = 6  # 2 steps an epoch: the 6th is the last step of epoch 3, before its checkpoint
    with pytest.raises(Killed):
        tr.run()
    assert torch.load(split / CKPT_DIR / "last.pt", weights_only=True)["epoch"] == 2
    resumed = Scripted(load_config(split / "config.toml"), data, split, resume=True, progress=False).run()
    assert resumed.stop_reason == "plateau" and resumed.epochs == 3 and resumed.best_epoch == 2
    a = torch.load(run / CKPT_DIR / "last.pt", weights_only=True)
    b = torch.load(split / CKPT_DIR / "last.pt", weights_only=True)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert _log(run, "step") == _log(split, "step") and _log(run, "epoch") == _log(split, "epoch")
    assert json.loads((run / SUMMARY_JSON).read_text()) == json.loads((split / SUMMARY_JSON).read_text())


def test_resume_with_more_patience_goes_on_to_max_epochs(straight, data, tmp_path):
    import shutil

    run = tmp_path / "more"
    shutil.copytree(straight[0], run)
    cfg = load_config(run / "config.toml", ["train.patience=0", "train.epochs=4"])
    s = Scripted(cfg, data, run, resume=True, progress=False).run()
    assert s.stop_reason == "max_epochs" and s.epochs == 4 and s.best_epoch == 4
    doc = json.loads((run / SUMMARY_JSON).read_text())
    assert doc["stopped"] == "max_epochs" and doc["epochs_run"] == 4 and doc["patience"] == 0
