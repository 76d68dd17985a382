"""The shipped indoor model (covpr-indoor): its file is loaded only when its sha256 matches (a corrupt or
substituted file is one clear error), fp16 storage loads into the fp32 network, a whole-model file serves both
``model.weights = "covpr-indoor"`` (its backbone) and ``--checkpoint covpr-indoor`` (the whole PlaceNet), and its
pretraining buildings are shared with no other committed spec."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

from covpr.errors import UsageError
from covpr.models import backbone
from covpr.models.backbone import ResNet18, load_backbone_weights
from covpr_sim.scene_asset import layout_seed
from covpr_sim.spec import load_spec

REPO = Path(__file__).resolve().parents[1]


def _ship(tmp_path, monkeypatch) -> tuple[Path, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    net = ResNet18("layer3")
    state = {k: v.half() if v.is_floating_point() else v for k, v in net.state_dict().items()}
    path = tmp_path / "covpr_indoor.pt"
    torch.save({"backbone": state, "meta": {"image_size": 128}}, path)
    monkeypatch.setattr(backbone, "INDOOR_FILE", str(path))
    monkeypatch.setattr(backbone, "INDOOR_SHA256", hashlib.sha256(path.read_bytes()).hexdigest())
    return path, state


def test_shipped_weights_load_when_their_hash_matches(tmp_path, monkeypatch):
    _, state = _ship(tmp_path, monkeypatch)
    net = ResNet18("layer3")
    load_backbone_weights(net, "covpr-indoor")
    for k, v in net.state_dict().items():
        assert v.dtype == state[k].float().dtype if v.is_floating_point() else True
        assert torch.equal(v, state[k].float() if v.is_floating_point() else state[k]), k


def test_corrupt_or_replaced_weights_are_one_clear_error(tmp_path, monkeypatch):
    path, _ = _ship(tmp_path, monkeypatch)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(UsageError, match="sha256") as e:
        load_backbone_weights(ResNet18("layer3"), "covpr-indoor")
    assert "\n" not in str(e.value)
    torch.save({"backbone": {}}, path)                     # a well-formed but other file
    with pytest.raises(UsageError, match="corrupt or replaced"):
        load_backbone_weights(ResNet18("layer3"), "covpr-indoor")
    monkeypatch.setattr(backbone, "INDOOR_SHA256", None)   # a checkout without the weights
    with pytest.raises(UsageError, match="pretrain_indoor.py"):
        load_backbone_weights(ResNet18("layer3"), "covpr-indoor")


def _ship_whole(tmp_path, monkeypatch):
    from covpr.config import load_config
    from covpr.models.placenet import model_from_config
    from covpr.training.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = load_config("smoke", ["model.num_clusters=4", "data.image_size=32"])
    net = model_from_config(cfg)
    path = tmp_path / "covpr_indoor.pt"
    save_checkpoint(path, cfg, net.half().float(), 3, 0.5, 3, [])
    monkeypatch.setattr(backbone, "INDOOR_FILE", str(path))
    monkeypatch.setattr(backbone, "INDOOR_SHA256", hashlib.sha256(path.read_bytes()).hexdigest())
    return path, net


def test_a_whole_shipped_model_serves_weights_and_checkpoint(tmp_path, monkeypatch):
    from covpr.errors import CheckpointError
    from covpr.models.checkpoint import load_checkpoint

    path, net = _ship_whole(tmp_path, monkeypatch)
    ck = load_checkpoint("covpr-indoor")
    assert ck.path == path and ck.epoch == 3
    assert all(torch.equal(ck.model[k], v) for k, v in net.state_dict().items())
    bb = ResNet18("layer3")
    load_backbone_weights(bb, "covpr-indoor")
    assert all(torch.equal(v, net.backbone.state_dict()[k]) for k, v in bb.state_dict().items())
    path.write_bytes(path.read_bytes() + b"x")  # replaced: refused by the hash, one line
    with pytest.raises((UsageError, CheckpointError), match="sha256"):
        load_checkpoint("covpr-indoor")


def _buildings(spec) -> set[tuple[str, str, int]]:
    sc = spec.scenes
    ids = [f"{split}_{i}" for split in ("train", "val", "test") for i in range(getattr(sc, split))]
    over = repr(sorted(sc.overrides.items()))
    return {(sc.family_of(i), over, layout_seed(spec, sid)) for i, sid in enumerate(ids)}


@pytest.mark.parametrize("name", ["pretrain.toml", "pretrain_v2.toml"])
def test_pretraining_buildings_are_shared_with_no_other_spec(name):
    pre = load_spec(REPO / "datasets" / name)
    assert pre.scenes.train >= 60 and pre.queries.train >= 5000 and pre.queries.val >= 300
    assert {pre.scenes.family_of(i) for i in range(pre.scenes.train)} == {"apartment", "office", "hall"}
    mine = _buildings(pre)
    assert len(mine) == pre.scenes.train + pre.scenes.val
    for other in sorted((REPO / "datasets").glob("*.toml")):
        if other.name == name:
            continue
        spec = load_spec(other)
        if spec.scenes.family == "mesh":
            continue
        assert not mine & _buildings(spec), other.name


def test_the_committed_weights_match_their_hash_size_and_card():
    """The file in the repository: at most 12 MB, its sha256 the one in the code, loadable, and the numbers of
    docs/results/covpr_indoor/training.json (the card's source) are the ones it was exported with."""
    import json

    if backbone.INDOOR_SHA256 is None:
        pytest.fail("covpr/models/backbone.py: INDOOR_SHA256 is None but the weights are committed") \
            if Path(backbone.INDOOR_FILE).is_file() else pytest.skip("the shipped weights are not built yet")
    path = Path(backbone.INDOOR_FILE)
    assert path.stat().st_size <= 12 * 2 ** 20
    assert hashlib.sha256(path.read_bytes()).hexdigest() == backbone.INDOOR_SHA256
    card = json.loads((REPO / "docs" / "results" / "covpr_indoor" / "training.json").read_text())
    assert card["sha256"] == backbone.INDOOR_SHA256 and card["bytes"] == path.stat().st_size
    net = ResNet18("layer3")
    load_backbone_weights(net, "covpr-indoor")
    assert all(torch.isfinite(v).all() for v in net.state_dict().values() if v.is_floating_point())
    from covpr.models.checkpoint import load_checkpoint

    ck = load_checkpoint("covpr-indoor")  # the whole model: the card's numbers are its numbers
    assert ck.train_state is None and ck.config.model.layer == card["layer"]
    shipped = next(s for s in card["segments"] if s["run_id"] == card["shipped"]["run_id"])
    assert ck.config.data.image_size == card["image_size"] and ck.epoch == shipped["val"]["epoch"] == \
        card["shipped"]["epoch"]
    import sys

    sys.path.insert(0, str(REPO / "scripts"))
    from pretrain_indoor import card_block

    assert card_block(card) in (REPO / "docs" / "covpr_indoor.md").read_text()  # the card's block is generated


def test_covpr_eval_runs_the_committed_model_on_any_dataset(tmp_path):
    """``covpr eval --checkpoint covpr-indoor`` as a user runs it: the shipped whole model, no training."""
    import json

    from synthetic_data import write_synthetic_dataset

    from covpr.cli import main

    if backbone.INDOOR_SHA256 is None:
        pytest.skip("the shipped weights are not built yet")
    data = write_synthetic_dataset(tmp_path / "d", scenes={"train": 1, "test": 1}, size=48, room_m=(4.0, 3.0),
                                   yaws=2, queries_per_scene=4)
    assert main(["eval", "--checkpoint", "covpr-indoor", "--data", str(data), "--out", str(tmp_path / "e"),
                 "--methods", "single,srf"]) == 0
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert set(m["methods"]) == {"single", "srf"} and 0 <= m["methods"]["single"]["recall@1"] <= 1


def test_a_segment_that_does_not_beat_the_shipped_model_leaves_it_in_place(tmp_path, monkeypatch):
    """scripts/pretrain_indoor.py's export on two real (tiny) runs: the first ships; a second whose best val R@1
    is lower is recorded in the card and the file stays; once it is better it ships."""
    import json
    import shutil
    import sys

    from synthetic_data import write_synthetic_dataset

    from covpr.config import load_config
    from covpr.training.trainer import Trainer

    sys.path.insert(0, str(REPO / "scripts"))
    import pretrain_indoor as P

    data = write_synthetic_dataset(tmp_path / "d", scenes={"train": 2, "val": 1}, size=32, room_m=(4.0, 3.0), yaws=4,
                                   queries_per_scene=6)
    sets = ["train.epochs=1", "train.max_queries_per_epoch=4", "train.batch_size=2", "train.num_negatives=2",
            "train.kmeans_images=12", "train.kmeans_features_per_image=8", "data.image_size=32", "train.num_threads=1"]
    Trainer(load_config("smoke", sets), data, tmp_path / "r1", progress=False).run()
    shutil.copytree(tmp_path / "r1", tmp_path / "r2")  # a second segment: its own log head, a lower best
    log = (tmp_path / "r2" / "log.jsonl").read_text().split("\n")
    (tmp_path / "r2" / "log.jsonl").write_text("\n".join([log[0] + " ", *log[1:]]))  # another head: another run

    def best(run, r1):
        p = run / "summary.json"
        (p.write_text(json.dumps({**json.loads(p.read_text()), "best_val_recall@1": r1})))

    best(tmp_path / "r1", 0.5)
    best(tmp_path / "r2", 0.4)
    weights, card_md, bb = tmp_path / "w.pt", tmp_path / "card.md", tmp_path / "backbone.py"
    card_md.write_text(f"# card\n{P.BEGIN}\n{P.END}\n")
    bb.write_text('INDOOR_SHA256: str | None = None\n')
    monkeypatch.setattr(backbone, "INDOOR_FILE", str(weights))
    for name, value in (("CARD_JSON", tmp_path / "training.json"), ("CARD_MD", card_md), ("BACKBONE_PY", bb),
                        ("REPO", tmp_path)):
        monkeypatch.setattr(P, name, value)
    first = P.export(tmp_path / "r1", data)
    assert bb.read_text() == f'INDOOR_SHA256: str | None = "{first}"\n'
    stamp = weights.read_bytes()
    assert P.export(tmp_path / "r2", data) == first and weights.read_bytes() == stamp  # 0.4 < 0.5: kept
    card = json.loads((tmp_path / "training.json").read_text())
    assert len(card["segments"]) == 2 and card["shipped"]["val_recall@1"] == 0.5
    assert "the file is segment 1's epoch" in card_md.read_text()
    best(tmp_path / "r2", 0.6)
    P.export(tmp_path / "r2", data)
    card = json.loads((tmp_path / "training.json").read_text())
    assert len(card["segments"]) == 2 and card["shipped"]["val_recall@1"] == 0.6
    assert "the file is segment 2's epoch" in card_md.read_text()
    steps = sum('"event": "step"' in ln for ln in (tmp_path / "r2" / "log.jsonl").read_text().split("\n"))
    assert steps > 0 and card["segments"][1]["epochs"][0]["steps"] == steps
    assert card["shipped"]["optimizer_steps"] == steps  # from random weights: its own steps only


def test_the_steps_that_made_the_shipped_model_follow_its_lineage():
    """Each segment starts from the shipped model of its day (the first best val R@1 before it), up to the
    epoch that was shipped; a segment that did not beat it is not in the chain."""
    import sys

    sys.path.insert(0, str(REPO / "scripts"))
    from pretrain_indoor import lineage_steps

    def seg(rid, init, best_epoch, r1, steps):
        return {"run_id": rid, "init_from": init, "best_epoch": best_epoch, "best_val_recall@1": r1,
                "epochs": [{"epoch": e, "steps": n} for e, n in enumerate(steps, 1)]}

    segs = [seg("a", None, 2, 0.5, [10, 20, 30]),            # from random weights, ships epoch 2
            seg("b", "covpr-indoor", 1, 0.45, [5, 5]),        # does not beat a: not in the chain
            seg("c", "covpr-indoor", 2, 0.6, [7, 8, 9])]      # from a's epoch 2, ships epoch 2
    card = {"segments": segs, "shipped": {"run_id": "c", "epoch": 2}}
    assert lineage_steps(card) == 10 + 20 + 7 + 8
    assert lineage_steps({**card, "shipped": {"run_id": "a", "epoch": 2}}) == 30
    segs[0]["epochs"][0]["steps"] = None  # a segment recorded before the counts
    assert lineage_steps(card) is None
    assert lineage_steps({"segments": [segs[2]], "shipped": {"run_id": "c", "epoch": 2}}) is None  # unknown start
