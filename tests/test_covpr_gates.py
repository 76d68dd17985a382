"""Gated SRF (srf-tau, srf-range, srf-consistent, srf-learned-gate): the fusion's properties for any gate, the gates' decisions
against hand-made cases and naive references, calibration on a split that is never the test split, and
``covpr eval`` end to end on a synthetic dataset."""

from __future__ import annotations

import json
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from synthetic_data import write_synthetic_dataset

from covpr.evaluation.descriptors import Descriptors
from covpr.evaluation.gates import (
    GateCalibration,
    agreement,
    calibrate,
    fit_logistic,
    fused_fraction,
    keep_mask,
    learned_features,
    learned_scores,
    measured_range,
    similarities,
)
from covpr.models.fusion import GATED, WEIGHTED, fuse


def rand_unit(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(*shape, generator=g, dtype=torch.float64), dim=-1)


def random_keep(b, n, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).random((b, n)) < 0.5)


# --- the fusion, for any gate -------------------------------------------------------------------------------


@pytest.mark.parametrize("method", [m for m in GATED if m not in WEIGHTED])  # srf-confidence: test_fusion_rule.py
def test_open_gate_on_one_collaborator_is_srf_and_closed_is_single(method):
    ego, coll = rand_unit(5, 16), rand_unit(5, 1, 16, seed=1)
    coll = F.normalize(coll + 0.9 * ego.unsqueeze(1), dim=-1)  # positive similarity: srf fuses
    open_ = fuse(ego, coll, method, keep=torch.ones(5, 1, dtype=torch.bool))
    torch.testing.assert_close(open_, fuse(ego, coll, "srf"))
    closed = fuse(ego, coll, method, keep=torch.zeros(5, 1, dtype=torch.bool))
    torch.testing.assert_close(closed, ego)


@pytest.mark.parametrize("n", [1, 2, 4])
def test_a_copy_of_the_ego_changes_nothing_for_any_team_and_gate(n):
    ego, coll = rand_unit(6, 16), rand_unit(6, n, 16, seed=2)
    keep = random_keep(6, n + 1, seed=n)
    base = fuse(ego, coll, "srf-tau", keep=keep[:, :n])
    with_copy = fuse(ego, torch.cat([coll, ego.unsqueeze(1)], 1), "srf-tau", keep=keep)
    torch.testing.assert_close(with_copy, base)
    copies = ego.unsqueeze(1).repeat(1, n, 1)
    torch.testing.assert_close(fuse(ego, copies, "srf-range", keep=keep[:, :n]), ego)


def test_gated_fusion_is_permutation_invariant_with_its_gate_and_unit_norm():
    ego, coll = rand_unit(4, 12), rand_unit(4, 3, 12, seed=3)
    coll = F.normalize(coll + 0.5 * ego.unsqueeze(1), dim=-1)
    keep = random_keep(4, 3, seed=4)
    perm = [2, 0, 1]
    a = fuse(ego, coll, "srf-consistent", keep=keep)
    b = fuse(ego, coll[:, perm], "srf-consistent", keep=keep[:, perm])
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a.norm(dim=1), torch.ones(4, dtype=torch.float64))


def test_gated_fusion_needs_its_gate():
    ego, coll = rand_unit(2, 8), rand_unit(2, 2, 8)
    with pytest.raises(ValueError, match="needs its gate"):
        fuse(ego, coll, "srf-tau")
    with pytest.raises(ValueError, match="needs its gate"):
        fuse(ego, coll, "srf-tau", keep=torch.ones(2, 3, dtype=torch.bool))


# --- the gates ----------------------------------------------------------------------------------------------


@dataclass
class FakeGroup:
    query_id: str
    distance_m: tuple[float, ...]
    overlap: tuple[float, ...] = ()


def fake_split(distances, seed=7, split="val", db_position=None, db_scene=None, query_position=None):
    """Collaborators within 2 m share the ego's view (overlap 0.8), farther ones do not (0)."""
    q = len(distances)
    return SimpleNamespace(
        queries=[FakeGroup(f"s_q{i:05d}", tuple(d), tuple(0.8 if x <= 2 else 0.0 for x in d))
                 for i, d in enumerate(distances)],
        max_agents=1 + max((len(d) for d in distances), default=0),
        manifest=SimpleNamespace(spec={"seed": seed}, name="fake"), split=split,
        db_position=db_position, db_scene=db_scene, query_position=query_position,
        query_scene=np.zeros(q, np.int64))


def test_measured_range_is_reproducible_has_the_stated_noise_and_is_exact_without_noise():
    dist = [(4.0,)] * 4000
    a, b = measured_range(fake_split(dist), 0.3), measured_range(fake_split(dist), 0.3)
    assert np.array_equal(a, b)
    assert abs(a.mean() - 4.0) < 0.02 and abs(a.std() - 0.3) < 0.02
    assert not np.array_equal(a, measured_range(fake_split(dist, seed=8), 0.3))  # another dataset, other noise
    exact = measured_range(fake_split([(1.0, 2.5), (3.0,)]), 0.0)
    assert exact[0].tolist() == [1.0, 2.5] and exact[1, 0] == 3.0 and np.isinf(exact[1, 1])


def naive_agreement(desc, split, k, radius):
    out = np.zeros(desc.valid[:, 1:].shape, bool)
    for i in range(len(desc.agents)):
        top = [np.argsort(-(desc.database @ desc.agents[i, a]), kind="stable")[:k] for a in range(desc.agents.shape[1])]
        for j in range(1, desc.agents.shape[1]):
            if desc.valid[i, j]:
                out[i, j - 1] = any(np.linalg.norm(split.db_position[x] - split.db_position[y]) <= radius
                                    for x in top[0] for y in top[j])
    return out


def test_agreement_equals_a_naive_reference():
    rng = np.random.default_rng(0)
    db = rng.standard_normal((60, 16)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    agents = rng.standard_normal((25, 3, 16)).astype(np.float32)
    agents /= np.linalg.norm(agents, axis=2, keepdims=True)
    valid = np.ones((25, 3), bool)
    valid[::4, 2] = False
    desc = Descriptors(db, agents, valid)
    split = fake_split([(1.0, 2.0)] * 25, db_position=rng.uniform(0, 10, (60, 3)), db_scene=np.zeros(60, np.int64))
    for k in (1, 3):
        assert np.array_equal(agreement(desc, split, k, 1.5), naive_agreement(desc, split, k, 1.5))


def test_keep_masks_follow_their_parameter_and_never_open_padding():
    rng = np.random.default_rng(1)
    agents = rng.standard_normal((4, 3, 8)).astype(np.float32)
    agents /= np.linalg.norm(agents, axis=2, keepdims=True)
    valid = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 1]], bool)
    desc = Descriptors(agents[:, 0], agents, valid)
    split = fake_split([(1.0, 9.0), (0.5,), (), (2.0, 2.4)])
    cal = GateCalibration(tau=-1.0, range_max_m=2.2, consistent_k=1, range_noise_m=0.0)
    assert np.array_equal(keep_mask("srf-tau", desc, split, cal, 1.5), valid[:, 1:])
    assert keep_mask("srf-range", desc, split, cal, 1.5).tolist() == [[True, False], [True, False], [False, False],
                                                                    [True, False]]
    c = similarities(desc)
    tau = float(np.median(c[valid[:, 1:]]))
    assert np.array_equal(keep_mask("srf-tau", desc, split, GateCalibration(tau, 0, 1, 0.0), 1.5),
                          (c > tau) & valid[:, 1:])
    frac = fused_fraction(keep_mask("srf-range", desc, split, cal, 1.5), valid[:, 1:])
    assert frac[0] == 0.5 and frac[1] == 1.0 and np.isnan(frac[2])


def test_calibration_closes_the_gate_on_harmful_collaborators_and_never_uses_test():
    """Each ego view is ambiguous between its place and another one. A near collaborator (1 m) sees the ego's
    place and pulls the fusion to it; a far one (6 m) sees the other place and pulls it away. The range gate
    must learn to fuse the near ones only; every calibrated gate does at least as well on its split as
    fusing always and as fusing never (both ends of its grid)."""
    rng = np.random.default_rng(2)
    n_db, d = 40, 32
    db = rng.standard_normal((n_db, d))
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    pos = np.stack([np.arange(n_db) * 5.0, np.zeros(n_db), np.zeros(n_db)], 1)
    q = 200
    truth = rng.integers(0, n_db, q)
    other = (truth + 1 + rng.integers(0, n_db - 1, q)) % n_db
    noise = 0.15 / np.sqrt(d)
    lean = np.where(rng.random(q) < 0.5, 0.58, 0.5)[:, None]  # half the egos right alone, half wrong
    ego = lean * db[truth] + (1.08 - lean) * db[other] + noise * rng.standard_normal((q, d))
    near = rng.random(q) < 0.5
    coll = np.where(near[:, None], db[truth], db[other]) + noise * rng.standard_normal((q, d))
    agents = np.stack([ego, coll], 1)
    agents /= np.linalg.norm(agents, axis=2, keepdims=True)
    desc = Descriptors(db.astype(np.float32), agents.astype(np.float32), np.ones((q, 2), bool))
    split = fake_split([(1.0,) if n else (6.0,) for n in near], db_position=pos, db_scene=np.zeros(n_db, np.int64),
                       query_position=pos[truth])
    cal = calibrate([(desc, split)], threshold_m=1.5, range_noise_m=0.3)
    assert 1.0 < cal.range_max_m < 6.0
    keep = keep_mask("srf-range", desc, split, cal, 1.5)[:, 0]
    assert keep[near].all() and not keep[~near].any()
    assert cal.learned["collaborators"] == q and cal.learned["positives"] == int(near.sum())
    for method, chosen in (("srf-tau", cal.tau), ("srf-range", cal.range_max_m), ("srf-consistent", cal.consistent_k),
                           ("srf-learned-gate", cal.learned["threshold"])):
        obj = cal.objective[method]
        r1 = obj["recall@1"][obj["grid"].index(chosen)]
        assert r1 == max(obj["recall@1"])
    tau = cal.objective["srf-tau"]
    assert tau["fused"][0] == 0 and tau["fused"][-1] == 1  # the grid runs from fusing never to fusing always
    assert cal.objective["srf-range"]["recall@1"][0] < max(cal.objective["srf-range"]["recall@1"])
    with pytest.raises(ValueError, match="test split"):
        calibrate([(desc, fake_split([(1.0,)] * q, split="test", db_position=pos, db_scene=np.zeros(n_db, np.int64),
                                     query_position=pos[truth]))], 1.5)
    # two calibration splits are pooled: the same groups split in two give the same parameters
    half = np.arange(q) < q // 2
    parts = [(desc.take_queries(np.flatnonzero(m)),
              fake_split([(1.0,) if n else (6.0,) for n in near[m]], db_position=pos, db_scene=np.zeros(n_db, np.int64),
                         query_position=pos[truth][m])) for m in (half, ~half)]
    for (_, sp), m in zip(parts, (half, ~half), strict=True):
        sp.queries = [g for g, keep in zip(split.queries, m, strict=True) if keep]  # the same query ids: same noise
    two = calibrate(parts, threshold_m=1.5, range_noise_m=0.3)
    assert (two.tau, two.range_max_m, two.consistent_k) == (cal.tau, cal.range_max_m, cal.consistent_k)
    np.testing.assert_allclose(two.learned["weights"], cal.learned["weights"], rtol=1e-9, atol=1e-12)
    assert GateCalibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal
    with pytest.raises(ValueError, match="no learned gate"):
        keep_mask("srf-learned-gate", desc, split, GateCalibration(0.5, 1.0, 1), 1.5)


def test_logistic_fit_equals_a_generic_optimiser_and_separates_shared_views():
    from scipy.optimize import minimize

    rng = np.random.default_rng(3)
    x = rng.standard_normal((400, 4)) * [1.0, 2.0, 0.5, 3.0] + [0.0, 1.0, -2.0, 5.0]
    y = (x @ [1.5, -0.5, 2.0, 0.0] + rng.standard_normal(400) > 0.3)
    fit = fit_logistic(x, y, ridge=1e-2)
    z = (x - x.mean(0)) / x.std(0)

    def loss(beta):  # the same penalised negative log-likelihood
        t = z @ beta[:4] + beta[4]
        return np.sum(np.logaddexp(0, t) - y * t) + 0.5 * 1e-2 * len(x) * np.sum(beta[:4] ** 2)

    ref = minimize(loss, np.zeros(5), method="BFGS", options={"gtol": 1e-10}).x
    np.testing.assert_allclose(fit["weights"], ref[:4], atol=1e-4)
    assert abs(fit["bias"] - ref[4]) < 1e-4
    p = learned_scores(x, fit)
    assert ((p > 0.5) == y).mean() > 0.85
    const = fit_logistic(x, np.ones(400, bool))  # one class only: a constant score
    assert const["weights"] == [0.0] * 4 and np.all(learned_scores(x, const) == 0.5)


def test_learned_features_equal_a_naive_reference():
    rng = np.random.default_rng(4)
    db = rng.standard_normal((50, 16)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    agents = rng.standard_normal((12, 3, 16)).astype(np.float32)
    agents /= np.linalg.norm(agents, axis=2, keepdims=True)
    valid = np.ones((12, 3), bool)
    valid[::3, 2] = False
    desc = Descriptors(db, agents, valid)
    pos = rng.uniform(0, 30, (50, 3))
    scene = (np.arange(50) % 2).astype(np.int64)
    split = fake_split([(1.0, 2.0)] * 12, db_position=pos, db_scene=scene)
    f = learned_features(desc, split)
    assert f.shape == (12, 2, 6)
    for i in range(12):
        s = [db @ agents[i, a] for a in range(3)]
        top = [np.argsort(-v, kind="stable")[:5] for v in s]
        for j in (1, 2):
            if not valid[i, j]:
                assert not f[i, j - 1].any()
                continue
            gaps = [np.linalg.norm(pos[a] - pos[b]) if scene[a] == scene[b] else 20.0 for a in top[0] for b in top[j]]
            want = [agents[i, 0] @ agents[i, j], s[0].max(), s[j].max(), agents[i, j] @ db[top[0][0]],
                    agents[i, 0] @ db[top[j][0]], np.log1p(min(min(gaps), 20.0))]
            np.testing.assert_allclose(f[i, j - 1], want, rtol=1e-5, atol=1e-6)


# --- covpr eval end to end ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from covpr.cli import main

    root = tmp_path_factory.mktemp("gates")
    data = write_synthetic_dataset(root / "data", size=32, queries_per_scene=8, max_distance_m=4.0)
    run = root / "run"
    assert main(["train", "smoke", "--data", str(data), "--out", str(run), "--no-progress",
                 "--set", "train.epochs=1", "--set", "train.kmeans_images=12", "--set", "data.image_size=32",
                 "--set", "train.kmeans_features_per_image=8", "--set", "train.max_queries_per_epoch=8",
                 "--set", "train.num_threads=1"]) == 0
    return data, run / "checkpoints" / "best.pt"


def test_eval_gated_methods_calibrate_on_val_and_record_it(trained, tmp_path, capsys):
    from covpr.cli import main

    data, ckpt = trained
    out = tmp_path / "e"
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(out),
                 "--methods", "single,srf,srf-tau,srf-range,srf-consistent"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["gates"]["source"].endswith("val, 8 groups")
    assert set(m["gates"]["objective"]) == set(GATED)
    rows = [json.loads(x) for x in (out / "per_query.jsonl").read_text().splitlines()]
    assert all(0 <= r["fused"] <= 1 for r in rows if r["method"] in GATED)
    assert all("fused" not in r for r in rows if r["method"] not in GATED)
    # a closed gate is the single-agent result, query by query
    hits = {(r["method"], r["query_id"]): r for r in rows}
    for r in rows:
        if r["method"] in GATED and r["fused"] == 0:
            assert r["hits"] == hits[("single", r["query_id"])]["hits"]
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(tmp_path / "v"),
                 "--split", "val", "--methods", "single,srf-tau"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --methods:") and "calibrate" in err and "\n" not in err
    assert not (tmp_path / "v" / "metrics.json").exists()
