"""Step shapes of the training loop: by default (NetVLAD) a step drops the queries of its batch that violate
no margin, so its image count varies; ``train.fill_steps`` mines on until a step has ``batch_size``
violating queries, so every step but an epoch's last has the same shape (single agent)."""

from __future__ import annotations

import json

import pytest
from synthetic_data import write_synthetic_dataset

from covpr.config import load_config
from covpr.training.trainer import Trainer

SETS = ["train.batch_size=2", "train.kmeans_images=12", "train.kmeans_features_per_image=8", "data.image_size=32",
        "train.margin=0.1", "train.num_threads=1", "data.val_fraction=0", "train.epochs=1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=2, queries_per_scene=6, max_collaborators=1)


def _steps(run):
    return [r for r in map(json.loads, (run / "log.jsonl").read_text().splitlines()) if r["event"] == "step"]


@pytest.mark.parametrize("fill", [False, True])
def test_step_shapes(data, tmp_path, fill):
    cfg = load_config("smoke", [*SETS, f"train.fill_steps={str(fill).lower()}"])
    tr = Trainer(cfg, data, tmp_path / "run", progress=False)
    tr.run()
    steps = _steps(tmp_path / "run")
    per_query = 2 + cfg.train.num_negatives  # ego + positive + negatives
    violators = [round(s["violating_frac"] * s["queries"]) for s in steps]
    assert sum(s["queries"] for s in steps) == len(tr.targets)  # every query is mined once an epoch
    assert [s["images"] for s in steps] == [v * per_query for v in violators]
    if fill:  # full steps of batch_size violators; only the epoch's last may hold fewer
        assert all(v == 2 for v in violators[:-1]) and 0 <= violators[-1] <= 2
        assert len({s["images"] for s in steps[:-1]}) == 1
    else:  # the next batch_size queries each step, whatever violates
        assert all(s["queries"] == 2 for s in steps[:-1])
