"""srf-confidence, the query-time rule that weights each collaborator by what the robots can know (measured
range, both robots' own retrieval confidence, agreement of their top-k) instead of its similarity to the ego:
the fusion's properties (a copy of the ego changes nothing, permutation invariance, a closed gate equals
single, one collaborator at weight 1 is average pooling), its features and label against naive references,
and its calibration on a val split where averaging helps near and hurts far."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from covpr.evaluation.descriptors import Descriptors
from covpr.evaluation.evaluate import evaluate_descriptors
from covpr.evaluation.gates import (
    CONFIDENCE_FEATURES,
    GateCalibration,
    calibrate,
    collaborator_hits,
    confidence_features,
    confidence_weights,
    describe,
    fused_fraction,
    keep_mask,
    measured_range,
)
from covpr.models.fusion import GATED, WEIGHTED, fuse

RULE = "srf-confidence"


def rand_unit(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(*shape, generator=g, dtype=torch.float64), dim=-1)


def rand_weights(b, n, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).random((b, n)))


# --- the fusion ---------------------------------------------------------------------------------------------


def test_the_rule_is_registered_as_a_query_time_method():
    from covpr.config import EVAL_METHODS, GATED_METHODS
    from covpr.evaluation.retrieval import METHODS

    assert RULE in GATED_METHODS and RULE in GATED and RULE in WEIGHTED and RULE in EVAL_METHODS and RULE in METHODS


def test_one_collaborator_interpolates_single_and_average_pooling():
    ego, coll = rand_unit(6, 16), rand_unit(6, 1, 16, seed=1)
    one = torch.ones(6, 1, dtype=torch.float64)
    torch.testing.assert_close(fuse(ego, coll, RULE, keep=one), fuse(ego, coll, "avg"))
    torch.testing.assert_close(fuse(ego, coll, RULE, keep=0 * one), ego)
    w = torch.linspace(0.1, 0.9, 6, dtype=torch.float64).unsqueeze(1)
    torch.testing.assert_close(fuse(ego, coll, RULE, keep=w), F.normalize(ego + w * coll[:, 0], dim=1))
    # unlike srf, a collaborator dissimilar to the ego still counts with its weight
    far = F.normalize(coll - 2 * ego.unsqueeze(1) * (coll * ego.unsqueeze(1)).sum(2, keepdim=True), dim=-1)
    torch.testing.assert_close(fuse(ego, far, RULE, keep=0.5 * one), F.normalize(ego + 0.5 * far[:, 0], dim=1))


@pytest.mark.parametrize("n", [1, 2, 4])
def test_a_copy_of_the_ego_changes_nothing_for_any_team_and_weight(n):
    ego, coll = rand_unit(6, 16), rand_unit(6, n, 16, seed=2)
    w = rand_weights(6, n + 1, seed=n)
    base = fuse(ego, coll, RULE, keep=w[:, :n])
    with_copy = fuse(ego, torch.cat([coll, ego.unsqueeze(1)], 1), RULE, keep=w)
    torch.testing.assert_close(with_copy, base)
    copies = ego.unsqueeze(1).repeat(1, n, 1)
    torch.testing.assert_close(fuse(ego, copies, RULE, keep=torch.ones(6, n, dtype=torch.float64)), ego)


def test_permutation_invariance_unit_norm_and_the_ego_matters():
    ego, coll = rand_unit(5, 12), rand_unit(5, 3, 12, seed=3)
    w = rand_weights(5, 3, seed=4)
    for perm in ([2, 0, 1], [1, 2, 0], [0, 2, 1]):
        torch.testing.assert_close(fuse(ego, coll, RULE, keep=w), fuse(ego, coll[:, perm], RULE, keep=w[:, perm]))
    out = fuse(ego, coll, RULE, keep=w)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(5, dtype=torch.float64))
    swapped = torch.cat([coll[:, :1], ego.unsqueeze(1), coll[:, 1:]], 1)[:, 1:]
    assert not torch.allclose(fuse(coll[:, 0], swapped, RULE, keep=w), out)


def test_a_closed_gate_equals_single_and_padding_never_counts():
    ego, coll = rand_unit(4, 10), rand_unit(4, 3, 10, seed=5)
    torch.testing.assert_close(fuse(ego, coll, RULE, keep=torch.zeros(4, 3, dtype=torch.float64)), ego)
    valid = torch.tensor([[True, False, False], [True, True, False], [False, False, False], [True, True, True]])
    w = torch.ones(4, 3, dtype=torch.float64)
    junk = coll.clone()
    junk[~valid] = rand_unit(int((~valid).sum()), 10, seed=6)
    torch.testing.assert_close(fuse(ego, junk, RULE, valid=valid, keep=w), fuse(ego, coll, RULE, valid=valid, keep=w))
    torch.testing.assert_close(fuse(ego, coll, RULE, valid=valid, keep=w)[2], ego[2])
    with pytest.raises(ValueError, match="needs its gate"):
        fuse(ego, coll, RULE)


# --- what the robots know -----------------------------------------------------------------------------------


@dataclass
class Group:
    query_id: str
    distance_m: tuple[float, ...]
    overlap: tuple[float, ...] = ()
    scene_id: str = "s0"
    condition: dict = field(default_factory=dict)

    @property
    def agents(self):
        return [None] * (1 + len(self.distance_m))


def fake_split(distances, db_position, query_position, db_scene=None, seed=7, split="val"):
    q = len(distances)
    return SimpleNamespace(
        queries=[Group(f"s_q{i:05d}", tuple(d), tuple(0.8 if x <= 2 else 0.0 for x in d))
                 for i, d in enumerate(distances)],
        max_agents=1 + max((len(d) for d in distances), default=0),
        manifest=SimpleNamespace(spec={"seed": seed}, name="fake"), split=split,
        db_position=db_position, db_scene=np.zeros(len(db_position), np.int64) if db_scene is None else db_scene,
        query_position=query_position, query_scene=np.zeros(q, np.int64))


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def test_features_and_label_equal_a_naive_reference():
    rng = np.random.default_rng(8)
    db = _unit(rng.standard_normal((50, 16)))
    agents = _unit(rng.standard_normal((12, 3, 16)))
    valid = np.ones((12, 3), bool)
    valid[::3, 2] = False
    desc = Descriptors(db, agents, valid)
    pos = rng.uniform(0, 30, (50, 3))
    scene = (np.arange(50) % 2).astype(np.int64)
    qpos = rng.uniform(0, 30, (12, 3))
    best = np.argmax(db @ agents[:4, 1].T, axis=0)
    scene[best], qpos[:4] = 0, pos[best]  # the first collaborators localise their ego
    split = fake_split([(1.0, 4.0)] * 12, pos, qpos, scene)
    f = confidence_features(desc, split, 0.3)
    rng_m = measured_range(split, 0.3)
    hits = collaborator_hits(desc, split, 1.5)
    assert f.shape == (12, 2, len(CONFIDENCE_FEATURES))
    assert hits[:4, 0].all()
    for i in range(12):
        s = [db @ agents[i, a] for a in range(3)]
        top = [np.argsort(-v, kind="stable")[:5] for v in s]
        for j in (1, 2):
            if not valid[i, j]:
                assert not f[i, j - 1].any() and not hits[i, j - 1]
                continue
            gaps = [np.linalg.norm(pos[a] - pos[b]) if scene[a] == scene[b] else 20.0 for a in top[0] for b in top[j]]
            sort = [np.sort(v)[::-1] for v in s]
            want = [np.log1p(rng_m[i, j - 1]), sort[0][0], sort[j][0], sort[0][0] - sort[0][1],
                    sort[j][0] - sort[j][1], np.log1p(min(min(gaps), 20.0))]
            np.testing.assert_allclose(f[i, j - 1], want, rtol=1e-5, atol=1e-6)
            t = top[j][0]
            assert hits[i, j - 1] == (scene[t] == 0 and np.linalg.norm(pos[t] - qpos[i]) <= 1.5)


def test_weights_are_zero_below_the_threshold_and_capped_at_one():
    model = {"mean": [0.0], "std": [1.0], "weights": [1.0], "bias": 0.0, "threshold": 0.5, "scale": 2.0}
    x = np.array([[-3.0], [0.1], [1.0], [5.0]])
    p = 1 / (1 + np.exp(-x[:, 0]))
    np.testing.assert_allclose(confidence_weights(x, model), [0.0, min(1, 2 * p[1]), 1.0, 1.0])
    assert confidence_weights(x, {**model, "threshold": 0.999})[:3].tolist() == [0.0, 0.0, 0.0]


# --- calibration on val -------------------------------------------------------------------------------------


def _scenario(q, seed, split="val"):
    """Each ego is ambiguous between its place and another one, a third of them degraded (pulled towards the
    other place); a near collaborator (1 m) sees the ego's place (averaging helps, however unlike the ego it
    looks), a far one (6 m) sees the other place (averaging hurts)."""
    rng = np.random.default_rng(seed)
    n_db, d = 40, 32
    db = _unit(rng.standard_normal((n_db, d))).astype(np.float64)
    pos = np.stack([np.arange(n_db) * 5.0, np.zeros(n_db), np.zeros(n_db)], 1)
    truth = rng.integers(0, n_db, q)
    other = (truth + 1 + rng.integers(0, n_db - 1, q)) % n_db
    noise = 0.15 / np.sqrt(d)
    lean = np.where(rng.random(q) < 0.6, 0.6, 0.35)[:, None]
    ego = lean * db[truth] + (1.0 - lean) * db[other] + noise * rng.standard_normal((q, d))
    near = rng.random(q) < 0.5
    coll = np.where(near[:, None], db[truth], db[other]) + noise * rng.standard_normal((q, d))
    desc = Descriptors(db.astype(np.float32), _unit(np.stack([ego, coll], 1)), np.ones((q, 2), bool))
    sp = fake_split([(1.0,) if n else (6.0,) for n in near], pos, pos[truth], split=split)
    return desc, sp, near


def test_calibration_weights_near_collaborators_zeroes_far_ones_and_never_uses_test():
    desc, split, near = _scenario(240, 10)
    cal = calibrate([(desc, split)], threshold_m=1.5, range_noise_m=0.3)
    conf = cal.confidence
    assert conf["features"] == list(CONFIDENCE_FEATURES) and conf["collaborators"] == 240
    assert conf["positives"] == int(collaborator_hits(desc, split, 1.5).sum()) > 0
    w = keep_mask(RULE, desc, split, cal, 1.5)[:, 0]
    assert (w[~near] < 0.1).all() and (w[near] > 0.5).all()  # far: closed or next to nothing
    obj = cal.objective[RULE]
    chosen = obj["grid"].index([conf["threshold"], conf["scale"]])
    assert obj["recall@1"][chosen] == max(obj["recall@1"])
    assert GateCalibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal
    assert "confidence weight" in describe(cal)
    with pytest.raises(ValueError, match="no confidence model"):
        keep_mask(RULE, desc, split, GateCalibration(0.5, 1.0, 1), 1.5)
    with pytest.raises(ValueError, match="test split"):
        calibrate([(desc, _scenario(40, 10, split="test")[1])], 1.5)
    # on other groups of the same kind (a test split, never seen): the averaging gain near, no loss far
    test, tsplit, tnear = _scenario(300, 11, split="test")
    res = evaluate_descriptors(test, tsplit, ("single", "avg", "srf", RULE), (1,), 1.5, calibration=cal)
    hits = {m: np.array([r.hits[0] for r in res.per_query if r.method == m]) for m in res.methods}
    gain = {m: hits[m].astype(float) - hits["single"] for m in hits}
    assert gain[RULE][tnear].mean() >= 0.8 * gain["avg"][tnear].mean() > 0
    assert gain[RULE][tnear].mean() > gain["srf"][tnear].mean()
    assert gain[RULE][~tnear].mean() == 0 > gain["avg"][~tnear].mean()
    frac = [r.fused for r in res.per_query if r.method == RULE]
    assert all(0 <= f <= 1 for f in frac)
    np.testing.assert_allclose(frac, fused_fraction(res.keep[RULE], test.valid[:, 1:]), atol=1e-6)  # 6 decimals


# --- the targets, from per-query files ----------------------------------------------------------------------


def _targets_study(folder):
    """Per-query files of a study (2 seeds) where, on the single-agent model, averaging gains +0.6 on the
    positive control and loses 30% of the far sweep hits, SRF gains +0.2 on the control and +0.25 near,
    and srf-confidence is averaging near (and on the control) and single far."""
    from covpr.study.per_query import GroupInfo, write_jsonl_gz

    rng = np.random.default_rng(12)
    bins = (1, 2, 3, 5, 8)
    groups = {"control": [GroupInfo(f"c_{b}_{i}", f"test_{b}", 2, 0.8, ego_degraded=True)
                          for b in range(12) for i in range(12)],
              "sweep": [GroupInfo(f"s_{b}_{i}", f"test_{b}", 2, float(bins[i % 5]), float(bins[i % 5]))
                        for b in range(10) for i in range(30)],
              "gibson_like": [GroupInfo(f"g_{b}_{i}", f"test_{b}", 2, 0.8) for b in range(12) for i in range(20)]}
    folder.mkdir(parents=True)
    for d, gs in groups.items():
        write_jsonl_gz(folder / f"groups_{d}.jsonl.gz", [g.__dict__ for g in gs])
    for s in (0, 1):
        rows = []
        for d, gs in groups.items():
            q = len(gs)
            single = rng.random(q) < (0.2 if d == "control" else 0.6)
            near = np.array([(g.distance_bin_m or 0.8) <= 1.5 for g in gs])
            far = np.array([(g.distance_bin_m or 0.8) >= 3 for g in gs])
            win = rng.random(q) < np.where(d == "control", 0.75, np.where(near, 0.5, 0.0))
            avg = (single | win) & ~(far & (rng.random(q) < 0.3))
            srf = single | (win & (rng.random(q) < 0.4 if d == "control" else win))
            rule = np.where(far, single, single | win)
            for m, h in (("single", single), ("avg", avg), ("srf", srf), (RULE, rule)):
                rows += [{"dataset": d, "seed": s, "trained": "none", "method": m, "group": g.group,
                          **{f"hit@{k}": int(x) for k in (1, 5, 10)}} for g, x in zip(gs, h, strict=True)]
        rows.sort(key=lambda r: (r["dataset"], r["trained"], r["method"], r["group"]))
        write_jsonl_gz(folder / f"hits_s{s}.jsonl.gz", rows)
    return folder


def test_fusion_targets_from_per_query_files(tmp_path):
    from covpr.study.analysis import resample_for
    from covpr.study.gates import CONTROL_SHARE, fusion_targets
    from covpr.study.per_query import Study

    study = Study.load(_targets_study(tmp_path / "pq"), (1, 5, 10))
    rss = {d: resample_for(study, d, 500) for d in study.groups}
    doc = fusion_targets(study, rss)
    rule, avg, srf = (doc["methods"][m] for m in (RULE, "avg", "srf"))
    assert rule["targets"] == {"control_share": True, "far": True, "gibson_vs_srf": True, "near_vs_srf": True}
    assert rule["control_share"]["mean"] >= CONTROL_SHARE and rule["far"]["gain"]["mean"] == 0
    assert avg["targets"]["far"] is False and avg["far"]["decided"] == -1  # averaging loses far away
    assert srf["targets"]["control_share"] is False and srf["control_share"]["mean"] < 0.6
    assert doc["model"] == "none" and "srf-tau" not in doc["methods"]  # only what the study evaluated
    from covpr.study.report import fusion_targets_section

    text = "\n".join(fusion_targets_section({"fusion_targets": doc}))
    assert "## A fusion rule" in text and f"| `{RULE}` | met | met | met | met |" in text
    assert "| `avg` | met | missed |" in text


# --- avg-range: average pooling with the collaborators the robots measure to be near -----------------------

AVG_RANGE = "avg-range"


def test_avg_range_is_registered_and_its_gate_is_the_measured_range():
    from covpr.config import EVAL_METHODS
    from covpr.study.gates import DECIDE_BEFORE_SENDING, RULES

    assert AVG_RANGE in GATED and AVG_RANGE in WEIGHTED and AVG_RANGE in EVAL_METHODS and AVG_RANGE in RULES
    assert AVG_RANGE in DECIDE_BEFORE_SENDING  # the range is measured before anything is sent
    desc, split, _ = _scenario(50, 13)
    cal = GateCalibration(0.5, 1.0, 1, 0.3, avg_range_max_m=2.0)
    w = keep_mask(AVG_RANGE, desc, split, cal, 1.5)
    np.testing.assert_array_equal(w, (measured_range(split, 0.3) <= 2.0).astype(float))
    old = GateCalibration.from_dict({k: v for k, v in cal.to_dict().items() if k != "avg_range_max_m"})
    with pytest.raises(ValueError, match="no avg-range r_max"):  # a calibration made before the rule
        keep_mask(AVG_RANGE, desc, split, old, 1.5)
    assert cal.covers(["srf-range", AVG_RANGE]) and not old.covers(["srf", AVG_RANGE]) and old.covers(["srf-tau"])


@pytest.mark.parametrize("n", [1, 3])
def test_avg_range_fusion_properties(n):
    ego, coll = rand_unit(6, 16), rand_unit(6, n, 16, seed=20 + n)
    keep = torch.from_numpy(np.random.default_rng(n).random((6, n)) < 0.5).to(torch.float64)
    out = fuse(ego, coll, AVG_RANGE, keep=keep)
    # a copy of the ego changes nothing; permutation invariance; a closed gate is single; one open is avg
    with_copy = fuse(ego, torch.cat([coll, ego.unsqueeze(1)], 1), AVG_RANGE,
                     keep=torch.cat([keep, torch.ones(6, 1, dtype=torch.float64)], 1))
    torch.testing.assert_close(with_copy, out)
    perm = list(range(n))[::-1]
    torch.testing.assert_close(fuse(ego, coll[:, perm], AVG_RANGE, keep=keep[:, perm]), out)
    torch.testing.assert_close(fuse(ego, coll, AVG_RANGE, keep=0 * keep), ego)
    one = torch.ones(6, 1, dtype=torch.float64)
    torch.testing.assert_close(fuse(ego, coll[:, :1], AVG_RANGE, keep=one), fuse(ego, coll[:, :1], "avg"))


def test_avg_range_calibration_averages_near_and_keeps_the_ego_alone_far():
    desc, split, near = _scenario(240, 10)
    cal = calibrate([(desc, split)], threshold_m=1.5, range_noise_m=0.3)
    # near collaborators are 1 m away, far ones 6 m: the chosen r_max takes every near one and no far one,
    # and ties go to the least fusing value
    rng_m = measured_range(split, 0.3)[:, 0]
    assert rng_m[near].max() <= cal.avg_range_max_m < rng_m[~near].min()
    obj = cal.objective[AVG_RANGE]
    assert obj["recall@1"][obj["grid"].index(cal.avg_range_max_m)] == max(obj["recall@1"])
    assert GateCalibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal
    assert "avg-range r_max" in describe(cal)
    test, tsplit, tnear = _scenario(300, 11, split="test")
    res = evaluate_descriptors(test, tsplit, ("single", "avg", AVG_RANGE), (1,), 1.5, calibration=cal)
    hits = {m: np.array([r.hits[0] for r in res.per_query if r.method == m]) for m in res.methods}
    gain = {m: hits[m].astype(float) - hits["single"] for m in hits}
    np.testing.assert_array_equal(gain[AVG_RANGE][tnear], gain["avg"][tnear])  # one collaborator: avg itself
    assert gain[AVG_RANGE][tnear].mean() > 0
    assert gain[AVG_RANGE][~tnear].mean() == 0 > gain["avg"][~tnear].mean()


def test_avg_range_margin_takes_the_widest_gate_within_a_point_of_the_best():
    from covpr.evaluation.gates import GATE_MARGIN, RANGE_GRID_M

    desc, split, near = _scenario(240, 10)
    cal = calibrate([(desc, split)], threshold_m=1.5, range_noise_m=0.3)
    r1 = cal.objective["avg-range-margin"]["recall@1"]
    i = list(RANGE_GRID_M).index(cal.avg_margin_max_m)
    assert r1[i] >= max(r1) - GATE_MARGIN - 1e-9 and all(v < max(r1) - GATE_MARGIN for v in r1[i + 1:])
    assert cal.avg_margin_max_m >= cal.avg_range_max_m
    assert "margin variant" in describe(cal) and cal.covers(["avg-range-margin"])
    w = keep_mask("avg-range-margin", desc, split, cal, 1.5)
    np.testing.assert_array_equal(w, (measured_range(split, 0.3) <= cal.avg_margin_max_m).astype(float))
