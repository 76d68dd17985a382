"""The place-batched multi-similarity recipe (train.recipe = "multisimilarity"): places equal a naive
reference, batches never pair confusable places, the light jitter is seeded and bounded, training is
deterministic and resumes bit-identically, the min_delta plateau rule reads the history, precision "auto"
follows the machine."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from synthetic_data import write_synthetic_dataset

from covpr.config import load_config
from covpr.data.reader import open_split
from covpr.data.torch_data import load_split_images
from covpr.errors import ConfigError
from covpr.models import precision as prec
from covpr.training.augment import LightJitter
from covpr.training.places import build_places, sample_batch
from covpr.training.trainer import CKPT_DIR, Trainer

SETS = ["train.recipe=multisimilarity", "train.places_per_batch=3", "train.views_per_place=3",
        "train.steps_per_epoch=2", "train.epochs=2", "train.augment=light", "train.kmeans_images=12",
        "train.kmeans_features_per_image=8", "data.image_size=32", "train.num_threads=1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "val": 1, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=4, queries_per_scene=6)


@pytest.fixture(scope="module")
def places(data):
    """The query-anchored places of the synthetic train split (1.5 m, 45 degrees)."""
    split = open_split(data, "train")
    return build_places(split, load_split_images(split, 32).agent_index.numpy(), 1.5, 45.0)


def _gap(a, b):
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def test_places_equal_a_naive_reference(data):
    split = open_split(data, "train")
    imgs = load_split_images(split, 32)
    for anchors in ("queries", "database"):
        places = build_places(split, imgs.agent_index.numpy(), 1.5, 45.0, anchors)
        expect = []
        items = ([(imgs.agent_index[i, 0].item(), q.agents[0]) for i, q in enumerate(split.queries)]
                 if anchors == "queries" else list(enumerate(split.database)))
        for row, fr in items:
            v = [j for j, f in enumerate(split.database)
                 if f.scene_id == fr.scene_id and (anchors == "queries" or j != row)
                 and np.linalg.norm(np.subtract([f.pose.x_m, f.pose.y_m, f.pose.z_m],
                                                [fr.pose.x_m, fr.pose.y_m, fr.pose.z_m])) <= 1.5
                 and _gap(f.pose.yaw_rad, fr.pose.yaw_rad) <= np.deg2rad(45.0)]
            if v:
                expect.append((row, v))
        assert [int(r) for r in places.anchor_row] == [r for r, _ in expect]
        assert [list(map(int, v)) for v in places.views] == [v for _, v in expect]
        assert len(places) > 0


def test_a_batch_never_holds_two_confusable_places(places):
    rng = np.random.default_rng(0)
    order = rng.permutation(len(places))
    pos = 0
    while pos < len(order):
        batch, pos = sample_batch(places, order, pos, 4, 3, 3.0, rng)
        taken = [int(np.flatnonzero(places.anchor_row == r)[0]) for r in batch.anchor_rows]
        for a in taken:
            for b in taken:
                if a < b and places.scene[a] == places.scene[b]:
                    assert np.linalg.norm(places.position[a] - places.position[b]) > 3.0
        # labels: one per anchor in order, then each database view labelled with its place
        n = len(batch.anchor_rows)
        assert list(batch.labels[:n]) == list(range(n))
        start = n
        for lab, i in enumerate(taken):
            k = int((batch.labels[n:] == lab).sum())
            assert k <= 2 and set(batch.db_rows[start - n:start - n + k]) <= set(places.views[i])
            start += k


def test_places_per_scene_fills_a_batch_from_few_buildings(places):
    rng = np.random.default_rng(1)
    order = rng.permutation(len(places))
    batch, _ = sample_batch(places, order, 0, 2, 2, 0.5, rng, per_scene=2)
    scenes = [int(places.scene[np.flatnonzero(places.anchor_row == r)[0]]) for r in batch.anchor_rows]
    assert len(scenes) == 2 and len(set(scenes)) == 1  # 2 // 2 = one building, both places from it
    first = int(places.scene[order[0]])
    assert scenes[0] == first


def test_light_jitter_is_seeded_bounded_and_identity_at_zero():
    imgs = torch.randint(0, 256, (5, 3, 8, 8), dtype=torch.uint8)
    j = LightJitter()
    a, b = j(imgs, torch.Generator().manual_seed(3)), j(imgs, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.dtype == torch.float32 and a.min() >= 0 and a.max() <= 255
    assert not torch.equal(a, j(imgs, torch.Generator().manual_seed(4)))
    same = LightJitter(0, 0, 0, 0)(imgs, torch.Generator().manual_seed(0))
    assert torch.allclose(same, imgs.float(), atol=1e-3)


def test_multisimilarity_loss_prefers_the_right_labels():
    from covpr.training.loss import multisimilarity

    fn = multisimilarity(1.0, 50.0, 0.0, 0.1)
    g = torch.Generator().manual_seed(0)
    centres = torch.nn.functional.normalize(torch.randn(4, 16, generator=g), dim=1)
    desc = torch.nn.functional.normalize(centres.repeat_interleave(3, 0) + 0.3 * torch.randn(12, 16, generator=g),
                                         dim=1)
    right = torch.arange(4).repeat_interleave(3)
    wrong = right[torch.randperm(12, generator=g)]
    assert fn(desc, right)[0] < fn(desc, wrong)[0]


def _run(data, run, sets=SETS, resume=False, cls=Trainer):
    cfg = load_config(run / "config.toml") if resume else load_config("smoke", sets)
    return cls(cfg, data, run, resume=resume, progress=False).run()


def test_training_is_deterministic_and_resumes_bit_identically(data, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _run(data, a)
    _run(data, b, [*SETS[:4], "train.epochs=1", *SETS[5:]])  # the same run stopped after epoch 1 ...
    cfg = load_config(b / "config.toml", ["train.epochs=2"])
    Trainer(cfg, data, b, resume=True, progress=False).run()  # ... and resumed to epoch 2
    ka = torch.load(a / CKPT_DIR / "last.pt", weights_only=True)["model"]
    kb = torch.load(b / CKPT_DIR / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(ka[k], kb[k]) for k in ka)
    steps = [json.loads(x) for x in (a / "log.jsonl").read_text().splitlines()]
    assert [r["images"] for r in steps if r["event"] == "step"] and all(
        r["loss"] >= 0 for r in steps if r["event"] == "step")
    start = next(r for r in steps if r["event"] == "start")
    assert start["precision"] == "fp32" or start["bf16_native"]


def test_light_augmentation_reaches_the_triplet_steps_and_stays_seeded(data, tmp_path, monkeypatch):
    sets = ["train.recipe=triplet", "train.epochs=1", "train.max_queries_per_epoch=4", "train.batch_size=2",
            "train.num_negatives=2", "train.kmeans_images=12", "train.kmeans_features_per_image=8",
            "data.image_size=32", "train.num_threads=1"]
    seen = []
    real = Trainer.jittered

    def spy(self, imgs):
        out = real(self, imgs)
        seen.append((imgs.clone(), out.clone()))
        return out

    monkeypatch.setattr(Trainer, "jittered", spy)
    weights, calls = [], {}
    for name, aug in (("a", "light"), ("b", "light"), ("c", "none")):
        seen.clear()
        _run(data, tmp_path / name, [*sets, f"train.augment={aug}"])
        calls[name] = list(seen)
        weights.append(torch.load(tmp_path / name / CKPT_DIR / "last.pt", weights_only=True)["model"])
    assert calls["a"] and all(not torch.equal(i.float(), o.float()) for i, o in calls["a"])  # every step jittered
    assert all(torch.equal(i, o) for i, o in calls["c"])  # without augmentation the batch itself
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])  # and seeded: two runs agree
    assert any(not torch.equal(weights[0][k], weights[2][k]) for k in weights[0])


def test_min_delta_plateau_reads_the_history(data, tmp_path):
    script = [0.50, 0.505, 0.508, 0.509, 0.60]  # +0.5, +0.8, +0.9 points over epoch 1: none beats it by a point

    class Scripted(Trainer):
        def validate(self):
            super().validate()
            return script[self.epoch - 1]

    s = _run(data, tmp_path / "r", [*SETS[:4], "train.epochs=5", "train.patience=3", "train.min_delta=0.01",
                                     *SETS[5:]], cls=Scripted)
    assert s.stop_reason == "plateau" and s.epochs == 4 and s.best_epoch == 4  # best.pt still follows the best


def test_precision_auto_follows_the_machine(monkeypatch):
    monkeypatch.setattr(prec, "native_bf16", lambda device="cpu": False)
    assert prec.resolve_precision("auto") == "fp32"
    monkeypatch.setattr(prec, "native_bf16", lambda device="cpu": True)
    assert prec.resolve_precision("auto") == "bf16" and prec.resolve_precision("fp32") == "fp32"


@pytest.mark.parametrize("sets, field", [(["train.recipe=multisimilarity", "train.views_per_place=1"],
                                          "train.views_per_place"),
                                         (["train.recipe=multisimilarity", "train.fusion=srf"], "train.recipe"),
                                         (["train.recipe=arcface"], "train.recipe"),
                                         (["train.min_delta=1.5"], "train.min_delta")])
def test_bad_recipe_settings_name_their_field(sets, field):
    with pytest.raises(ConfigError, match=field):
        load_config("smoke", sets)
