"""Distance / team / condition grouping on hand-made per-query records (exact values), the collaborator
subset curve, and ``covpr sweep`` end to end on a dataset whose groups carry distance bins."""

import json
import math

import numpy as np
import pytest
from synthetic_data import write_synthetic_dataset

from covpr.cli import main
from covpr.config import config_from_dict
from covpr.evaluation.descriptors import Descriptors
from covpr.evaluation.evaluate import EvalResult, QueryResult, read_per_query
from covpr.evaluation.sweep import (
    collaborator_subsets,
    condition_sweeps,
    distance_sweep,
    result_from_per_query,
    team_sweep,
)
from covpr.models.placenet import PlaceNet
from covpr.training.checkpoint import save_checkpoint

KS = (1, 5)


def _rec(qid, method, hits, bin_m=None, dist=(1.0,), team=2, **cond):
    c = dict(cond, team_size=team)
    if bin_m is not None:
        c["distance_bin_m"] = bin_m
    return QueryResult(qid, "s", method, team, tuple(dist), c, tuple(hits), 0, 0.0)


def _result(recs):
    methods = tuple(dict.fromkeys(r.method for r in recs))
    recall = {m: {k: float(np.mean([r.hits[j] for r in recs if r.method == m])) for j, k in enumerate(KS)}
              for m in methods}
    return EvalResult(KS, 1.5, len({r.query_id for r in recs}), recall, tuple(recs))


def test_distance_sweep_recall_and_gain_exact():
    recs = []
    # bin 1: 2 queries, single hits 1 of 2 at @1, srf hits 2 of 2; bin 5: single 1/2, srf 0/2
    for q, (s, f) in enumerate([((1, 1), (1, 1)), ((0, 1), (1, 1))]):
        recs += [_rec(f"a{q}", "single", s, 1), _rec(f"a{q}", "srf", f, 1)]
    for q, (s, f) in enumerate([((1, 1), (0, 1)), ((0, 0), (0, 0))]):
        recs += [_rec(f"b{q}", "single", s, 5.0), _rec(f"b{q}", "srf", f, 5.0)]
    g = distance_sweep(_result(recs))
    assert g.values == (1, 5) and g.counts == (2, 2)  # 5.0 and 5 are the same bin
    np.testing.assert_allclose(g.recall["single"], [[0.5, 1.0], [0.5, 0.5]])
    np.testing.assert_allclose(g.recall["srf"], [[1.0, 1.0], [0.0, 0.5]])
    np.testing.assert_allclose(g.gain()["srf"], [[0.5, 0.0], [-0.5, 0.0]])
    d = g.to_dict()
    assert d["gain"]["srf"]["@1"] == [0.5, -0.5] and d["values"] == [1, 5]


def test_distance_bin_falls_back_to_rounded_distance_and_skips_lone_egos():
    recs = [_rec("a", "single", (1, 1), dist=(2.4,)), _rec("b", "single", (0, 0), dist=(0.6, 2.6)),
            _rec("c", "single", (1, 1), dist=(), team=1)]
    g = distance_sweep(_result(recs))
    assert g.values == (2, 3) and g.counts == (1, 1)


def test_team_and_condition_grouping():
    recs = [_rec("a", "single", (1, 1), team=2, occluder=True), _rec("b", "single", (0, 1), team=3, occluder=False),
            _rec("c", "single", (0, 0), team=3, occluder=True)]
    t = team_sweep(_result(recs))
    assert t.values == (1, 2) and t.counts == (1, 2)
    np.testing.assert_allclose(t.recall["single"][:, 0], [1.0, 0.0])
    c = condition_sweeps(_result(recs))
    assert set(c) == {"occluder"}  # light_changed / moved not recorded: left out
    assert c["occluder"].values == (False, True)
    np.testing.assert_allclose(c["occluder"].recall["single"][:, 1], [1.0, 0.5])


def test_per_query_roundtrip(tmp_path):
    from covpr.evaluation.evaluate import write_results

    recs = [_rec("a", "single", (1, 1), 2), _rec("a", "srf", (0, 1), 2)]
    res = _result(recs)
    write_results(tmp_path, res)
    back = result_from_per_query(read_per_query(tmp_path / "per_query.jsonl"), KS, 1.5)
    assert back.recall == res.recall and back.num_queries == 1
    assert distance_sweep(back).to_dict() == distance_sweep(res).to_dict()


def test_collaborator_subsets_zero_collaborators_is_single():
    rng = np.random.default_rng(0)
    db = rng.normal(size=(20, 8)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    agents = db[rng.integers(0, 20, size=(6, 3))] + 0.3 * rng.normal(size=(6, 3, 8)).astype(np.float32)
    agents /= np.linalg.norm(agents, axis=2, keepdims=True)
    valid = np.ones((6, 3), bool)
    valid[0, 2] = False  # one group with fewer collaborators: excluded from the curve
    pos_db = np.c_[np.arange(20.0), np.zeros(20), np.zeros(20)]
    qpos = pos_db[rng.integers(0, 20, size=6)]
    g = collaborator_subsets(Descriptors(db, agents, valid), qpos, pos_db, np.zeros(6, int), np.zeros(20, int),
                             ["single", "avg", "srf"], KS, 0.5)
    assert g.values == (0, 1, 2) and g.counts == (5, 5, 5)
    np.testing.assert_allclose(g.recall["avg"][0], g.recall["single"][0])
    np.testing.assert_allclose(g.recall["srf"][0], g.recall["single"][0])
    np.testing.assert_allclose(g.recall["single"], np.repeat(g.recall["single"][:1], 3, axis=0))


@pytest.fixture(scope="module")
def sweep_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweepdata")
    data = write_synthetic_dataset(root / "data", scenes={"test": 1}, size=32, queries_per_scene=16,
                                   max_collaborators=1, max_distance_m=3.0)
    cfg = config_from_dict({"model": {"layer": "layer3", "num_clusters": 4}, "data": {"image_size": 32}})
    model = PlaceNet("layer3", 4, "none")
    ckpt = root / "random.pt"
    save_checkpoint(ckpt, cfg, model, 0, -1.0, -1, [])  # untrained weights: the plumbing is what is tested
    return data, ckpt


def test_sweep_cli_writes_json_and_heatmap(sweep_data, tmp_path, capsys):
    data, ckpt = sweep_data
    out = tmp_path / "sweep"
    rc = main(["sweep", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(out),
               "--methods", "srf,avg"])
    assert rc == 0 and "distance bins" in capsys.readouterr().out
    doc = json.loads((out / "sweep.json").read_text())
    d = doc["distance"]
    bins = d["values"]
    assert bins == sorted(bins) and set(bins) <= {1, 2, 3} and sum(d["n"]) == 16
    assert set(d["recall"]) == {"single", "srf", "avg"} and set(d["gain"]) == {"srf", "avg"}

    def mean(rows):
        return [r["mean"] for r in rows]

    for m in ("srf", "avg"):
        for k in ("@1", "@5", "@10"):
            np.testing.assert_allclose(mean(d["gain"][m][k]),
                                       np.subtract(mean(d["recall"][m][k]), mean(d["recall"]["single"][k])), atol=2e-6)
            for r in d["gain"][m][k]:  # every gain: an interval around it and an exact p-value
                assert r["ci95"][0] <= r["mean"] <= r["ci95"][1] and 0 <= r["p_value"] <= 1
        assert "ci95" in d["slope"]["@1"][m] and "ci95" in doc["overall_intervals"][m]
    per = read_per_query(out / "per_query.jsonl")
    for i, b in enumerate(bins):  # the bin recall is the mean of that bin's per-query hits
        hits = [r["hits"]["@1"] for r in per if r["method"] == "srf" and r["condition"]["distance_bin_m"] == b]
        assert math.isclose(d["recall"]["srf"]["@1"][i]["mean"], np.mean(hits), abs_tol=1e-6)
        assert d["n"][i] == len(hits)
    for png in ("gain_heatmap.png", "recall_vs_distance.png"):
        assert (out / png).stat().st_size > 5000
    assert (out / "sweep.md").read_text().startswith("# Distance sweep")
    # refuses a non-empty --out without --force (exit 2, one line)
    assert main(["sweep", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(out)]) == 2


def test_sweep_cli_bad_input(sweep_data, tmp_path, capsys):
    data, ckpt = sweep_data
    assert main(["sweep", "--checkpoint", str(tmp_path / "nope.pt"), "--data", str(data),
                 "--out", str(tmp_path / "o")]) == 2
    assert main(["sweep", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(tmp_path / "o2"),
                 "--methods", "srf,bogus"]) == 2
    err = capsys.readouterr().err
    assert "nope.pt" in err and "bogus" in err
