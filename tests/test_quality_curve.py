"""The quality curve (covpr.study.quality, benchmarks/quality_curve.py): the slope of gain against single
R@1 against references, the pools, a plot whose tick labels do not collide, resumable and mergeable runs of
real checkpoints on a tiny generated dataset, and bad input as a user meets it."""

from __future__ import annotations

import importlib.util
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_data import write_synthetic_dataset

from covpr.config import config_from_dict
from covpr.evaluation.stats import Resample
from covpr.models.placenet import PlaceNet
from covpr.study import quality as Q
from covpr.study.layout import CURVE_TRAINED
from covpr.study.per_query import GroupInfo, Study
from covpr.training.checkpoint import save_checkpoint

KS = (1, 5, 10)
REPO = Path(__file__).resolve().parents[1]


# --- synthetic per-query hits with a known slope -------------------------------------------------------
def synthetic_study(slope: float, singles=(0.30, 0.42, 0.52, 0.62, 0.72, 0.82), buildings: int = 16,
                    per_building: int = 40, seeds: int = 1, rng: int = 0, bins=(1, 2, 3, 5)) -> Study:
    """A sweep-like dataset: checkpoint c has single recall ``singles[c]`` and every fused method a gain
    ``0.15 + slope * (singles[c] - 0.55)`` (method "flat": gain 0.1 everywhere), with a building effect
    on recall so the buildings are real clusters."""
    g = np.random.default_rng(rng)
    q = buildings * per_building
    scene = np.repeat([f"b{j:02d}" for j in range(buildings)], per_building)
    effect = np.repeat(g.normal(0, 0.08, buildings), per_building)
    binv = np.array([bins[i % len(bins)] for i in range(q)])
    groups = tuple(GroupInfo(f"g{i:04d}", scene[i], 2, float(binv[i]), int(binv[i])) for i in range(q))
    hits: dict[tuple[str, str], np.ndarray] = {}
    for c, p in enumerate(singles):
        label = f"{CURVE_TRAINED}{c + 1}"
        u = g.random((seeds, q))
        base = u < np.clip(p + effect, 0.01, 0.99)
        hits[(label, "single")] = np.repeat(base[:, :, None], len(KS), axis=2)
        for m, gain in (("srf", 0.15 + slope * (p - 0.55)), ("flat", 0.10)):
            fused = base.copy()
            v = g.random((seeds, q))
            if gain >= 0:  # misses turned into hits: expected gain = gain
                fused |= (~base) & (v < gain / max(1 - p, 1e-9))
            else:
                fused &= ~(base & (v < -gain / max(p, 1e-9)))
            hits[(label, m)] = np.repeat(fused[:, :, None], len(KS), axis=2)
    return Study(KS, tuple(range(seeds)), {"sweep": groups}, {"sweep": hits})


def _arrays(study: Study, method: str):
    labels = sorted({t for (t, _) in study.hits["sweep"]}, key=lambda t: int(t[len(CURVE_TRAINED):]))
    return ([study.get("sweep", t, "single", 1) for t in labels], [study.get("sweep", t, method, 1) for t in labels])


def test_slope_equals_a_naive_refit_of_every_replicate():
    """Point estimate = polyfit of the per-checkpoint means; the interval = the expanded-percentile interval of
    a slope refit by an explicit loop over replicates (buildings drawn with their groups, seeds drawn)."""
    study = synthetic_study(-0.6, buildings=8, per_building=15, seeds=2)
    singles, fused = _arrays(study, "srf")
    rs = Resample.draw(2, study.buildings("sweep"), 300, rng=3)
    mask = np.array([g.distance_bin_m >= 2 for g in study.groups["sweep"]])
    e = Q.slope_vs_quality(singles, fused, rs, mask)
    x = [s[:, mask].mean() for s in singles]
    y = [(f - s)[:, mask].mean() for f, s in zip(fused, singles, strict=True)]
    assert e.value == pytest.approx(np.polyfit(x, y, 1)[0], abs=1e-6)
    assert e.n == int(mask.sum()) and e.buildings == 8
    reps = []
    for b in range(rs.num_resamples):
        w_group = rs.cluster_draws[b][rs.clusters].astype(np.float64) * mask           # (Q,) copies of each group
        w_seed = rs.seed_weights[b].astype(np.float64)

        def mean(a, w_group=w_group, w_seed=w_seed):
            per_seed = (a * w_group).sum(axis=1) / w_group.sum()
            return float((per_seed * w_seed).sum() / w_seed.sum())

        xs = [mean(s) for s in singles]
        ys = [mean(f - s) for f, s in zip(fused, singles, strict=True)]
        reps.append(np.polyfit(xs, ys, 1)[0] if np.ptp(xs) > 0 else np.nan)
    assert e.resamples == 300  # not refined: the ends are far from 0, so the reference is this draw
    a = rs.tail(mask)
    ref = np.quantile(np.array(reps)[np.isfinite(reps)], [a, 1 - a])
    np.testing.assert_allclose(e.ci95, ref, atol=1e-5)


def test_wls_equals_the_closed_form():
    x = np.array([0.31, 0.40, 0.52, 0.60, 0.71, 0.83])
    y = np.array([0.21, 0.20, 0.12, 0.10, 0.07, -0.01])
    se = np.array([0.03, 0.02, 0.025, 0.02, 0.03, 0.04])
    slope, (lo, hi), p = Q.wls_slope(x, y, se)
    from scipy.stats import t

    X = np.c_[np.ones_like(x), x]
    W = np.diag(1 / se ** 2)
    cov = np.linalg.inv(X.T @ W @ X)
    beta = cov @ X.T @ W @ y
    r = y - X @ beta
    s2 = (r @ W @ r) / (len(x) - 2)
    sd = math.sqrt(s2 * cov[1, 1])
    assert slope == pytest.approx(beta[1], rel=1e-10)
    assert (lo, hi) == pytest.approx((beta[1] - t.ppf(0.975, 4) * sd, beta[1] + t.ppf(0.975, 4) * sd), rel=1e-9)
    assert p == pytest.approx(2 * t.sf(abs(beta[1] / sd), 4), rel=1e-9)
    assert Q.wls_slope(x[:2], y[:2], se[:2]) is None and Q.wls_slope(x, y, np.r_[0.0, se[1:]]) is None
    assert Q.wls_slope(x, 0.3 - x, se) is None  # an exact line: no residual to test with


def test_the_bootstrap_slope_finds_a_real_slope_and_not_a_flat_one():
    study = synthetic_study(-0.5, buildings=16, per_building=60)
    res = Q.analyse(study, ["srf", "flat"], num_resamples=1000)
    allp = res.pool("sweep", "all")
    srf = next(s for s in allp.slopes if s.method == "srf").bootstrap
    flat = next(s for s in allp.slopes if s.method == "flat").bootstrap
    assert srf.ci95[0] < -0.5 < srf.ci95[1] and srf.ci95[1] < 0 and srf.excludes_zero() == -1
    assert flat.ci95[0] < 0 < flat.ci95[1] and flat.excludes_zero() == 0
    assert allp.scheme == "buildings" and allp.buildings == 16


def test_pools_gains_and_the_results_document():
    study = synthetic_study(0.2, buildings=6, per_building=20, seeds=2)
    res = Q.analyse(study, ["srf", "flat"], num_resamples=300)
    names = [p.pool for p in res.pools]
    assert names == ["all", "near <= 1.5 m", "far >= 3 m", "bin 1 m", "bin 2 m", "bin 3 m", "bin 5 m"]
    bins = np.array([g.distance_bin_m for g in study.groups["sweep"]])
    assert res.pool("sweep", "near <= 1.5 m").n == int((bins <= 1.5).sum())
    assert res.pool("sweep", "far >= 3 m").n == int((bins >= 3).sum())
    far = res.pool("sweep", "far >= 3 m")
    m = bins >= 3
    for c in far.points:  # gain = recall difference on the pool, Holm never below the raw p
        single = study.get("sweep", c.label, "single", 1)[:, m].mean()
        assert c.single.value == pytest.approx(single)
        g = c.gains["srf"]
        assert g.value == pytest.approx(study.get("sweep", c.label, "srf", 1)[:, m].mean() - single)
        assert g.p_adjusted >= g.p_value and g.ci95[0] <= g.value <= g.ci95[1]
    assert res.span.dataset == "sweep" and res.span.low == pytest.approx(min(c.single.value for c in res.pools[0].points))
    doc = json.loads(json.dumps(res.to_dict()))
    assert doc["pools"][0]["slope"]["srf"]["bootstrap"]["ci95"][0] is not None
    assert doc["span"]["meets_target"] == (res.span.width >= 0.40)
    md = Q.markdown(res)
    rows = [line for line in md.splitlines() if line.startswith("|")]
    assert rows and max(line.count("|") - 1 for line in rows) <= 10


def _overlaps(boxes) -> bool:
    return any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])


@pytest.mark.parametrize("singles", [(0.638, 0.640, 0.642, 0.645, 0.648, 0.650), (0.30, 0.42, 0.55, 0.63, 0.72, 0.86)])
def test_the_plot_has_distinct_non_overlapping_ticks(singles, tmp_path):
    """Both a narrow R@1 range (the broken committed curve spanned 0.638 to 0.650) and a wide one: every
    panel's tick labels are distinct and do not overlap, nor do the panels' titles and axis labels."""
    study = synthetic_study(-0.3, singles=singles, buildings=6, per_building=15)
    res = Q.analyse(study, ["srf", "flat"], num_resamples=200)
    fig = Q.quality_figure(res)
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 3  # all, near, far (no single bins)
    for ax in axes:
        for axis in (ax.xaxis, ax.yaxis):
            labels = [t for t in axis.get_ticklabels() if t.get_visible() and t.get_text()]
            texts = [t.get_text() for t in labels]
            assert len(texts) >= 3 and len(set(texts)) == len(texts), texts
            assert not _overlaps([t.get_window_extent(r) for t in labels]), texts
        assert len(ax.containers) == 4  # per method: y error bars with its points, x error bars; no band
        assert not ax.collections or all(type(c).__name__ == "LineCollection" for c in ax.collections)
    blocks = [ax.title.get_window_extent(r) for ax in axes] + [ax.xaxis.label.get_window_extent(r) for ax in axes]
    assert not _overlaps(blocks)
    path = Q.plot_quality_curve(res, tmp_path / "q.png")
    assert path.stat().st_size > 10_000


# --- real checkpoints on a tiny generated dataset ------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A sweep-like synthetic dataset (distance bins 1 to 3 m) and three epoch checkpoints of one 'training'
    (random weights: the plumbing is what is tested)."""
    root = tmp_path_factory.mktemp("quality")
    data = write_synthetic_dataset(root / "data", scenes={"test": 1}, size=32, queries_per_scene=8,
                                   max_collaborators=1, max_distance_m=3.0, grid_m=2.5, yaws=2)
    cfg = config_from_dict({"model": {"layer": "layer3", "num_clusters": 4}, "data": {"image_size": 32}})
    run = root / "run"
    (run / "checkpoints").mkdir(parents=True)
    for epoch in (1, 2, 3):
        torch.manual_seed(epoch)
        save_checkpoint(_ck(run, epoch), cfg, PlaceNet("layer3", 4, "none"), epoch, -1.0, -1, [])
    return data, run


def _ck(run: Path, epoch: int) -> Path:
    return run / "checkpoints" / f"epoch_{epoch:03d}.pt"


def _quiet(_: str) -> None:
    pass


@pytest.fixture(scope="module")
def curve_a(tiny, tmp_path_factory):
    """Epochs 1 and 2 of seed 0 evaluated with avg and srf (the folder is copied by the tests that change it)."""
    data, run = tiny
    out = tmp_path_factory.mktemp("curve") / "a"
    s = Q.run_curve(Q.make_plan([_ck(run, 1), _ck(run, 2)], [f"sweep={data}"], ("avg", "srf")), out, log=_quiet)
    assert len(s.evaluated) == 2 and not s.skipped
    return out


def test_a_second_run_recomputes_nothing_and_a_longer_list_only_the_new(tiny, curve_a, tmp_path, monkeypatch):
    data, run = tiny
    out = tmp_path / "curve"
    shutil.copytree(curve_a, out)
    units = sorted((out / Q.HITS_DIR).iterdir())
    stamp = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in units}

    import covpr.evaluation.evaluate as ev

    def boom(*a, **k):
        raise AssertionError("recomputed a unit that was done")

    monkeypatch.setattr(ev, "evaluate_model", boom)
    s2 = Q.run_curve(Q.make_plan([_ck(run, 1), _ck(run, 2)], [f"sweep={data}"], ("avg", "srf")), out, log=_quiet)
    assert not s2.evaluated and len(s2.skipped) == 2
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in units} == stamp
    monkeypatch.undo()
    s3 = Q.run_curve(Q.make_plan([run], [f"sweep={data}"], ("avg", "srf")), out, log=_quiet)
    assert s3.evaluated == ("s0_e003_sweep.jsonl.gz",) and len(s3.skipped) == 2
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in units} == stamp
    study = Q.gather(out)
    assert sorted(t for (t, m) in study.hits["sweep"] if m == "single") == [f"{CURVE_TRAINED}{e}" for e in (1, 2, 3)]
    assert {m for (_, m) in study.hits["sweep"]} == {"single", "avg", "srf"}


def test_a_unit_holds_what_covpr_eval_writes(tiny, curve_a, tmp_path):
    """The curve's hits are covpr eval's (the same evaluation code): every method, every group, every K."""
    from covpr.evaluation.evaluate import evaluate_checkpoint, read_per_query
    from covpr.study.per_query import read_jsonl_gz

    data, run = tiny
    evaluate_checkpoint(_ck(run, 2), data, ("single", "avg", "srf"), tmp_path / "eval")
    ref = {(r["method"], r["query_id"]): tuple(int(r["hits"][f"@{k}"]) for k in KS)
           for r in read_per_query(tmp_path / "eval" / "per_query.jsonl")}
    rows = read_jsonl_gz(curve_a / Q.HITS_DIR / "s0_e002_sweep.jsonl.gz")
    got = {(r["method"], r["group"]): tuple(r[f"hit@{k}"] for k in KS) for r in rows}
    assert got == ref and {r["trained"] for r in rows} == {f"{CURVE_TRAINED}2"}


def test_merge_of_two_seeds_and_what_it_refuses(tiny, curve_a, tmp_path):
    data, run = tiny
    b = tmp_path / "b"
    Q.run_curve(Q.make_plan([_ck(run, 2)], [f"sweep={data}"], ("avg", "srf"), seed=1), b, log=_quiet)
    plan = Q.merge_runs([curve_a, b], tmp_path / "m")
    assert plan.seeds == (0, 1) and len(plan.checkpoints) == 3
    study = Q.gather(tmp_path / "m")
    assert study.seeds == (0, 1)
    # epoch 1 has only seed 0: a merged curve keeps the epochs every seed reached
    assert {t for (t, _) in study.hits["sweep"]} == {f"{CURVE_TRAINED}2"}
    res = Q.finish(tmp_path / "m", num_resamples=200)
    assert res.seeds == (0, 1) and (tmp_path / "m" / Q.RESULTS_JSON).is_file()
    # another file for the same (seed, epoch), or another dataset under the same name: refused
    c = tmp_path / "c"
    shutil.copytree(b, c)
    doc = json.loads((c / Q.PLAN_JSON).read_text())
    doc["checkpoints"][0]["sha256"] = "0" * 64
    (c / Q.PLAN_JSON).write_text(json.dumps(doc))
    with pytest.raises(Q.UsageError, match="seed 1 epoch 2"):
        Q.merge_runs([b, c], tmp_path / "m2")
    other = write_synthetic_dataset(tmp_path / "other", scenes={"test": 1}, size=32, queries_per_scene=4, seed=7,
                                    grid_m=2.5, yaws=1)
    with pytest.raises(Q.UsageError, match="not the dataset the folder was made on"):
        Q.run_curve(Q.make_plan([_ck(run, 2)], [f"sweep={other}"], ("srf",), seed=1), b, log=_quiet)


def test_a_later_segment_counts_its_epochs_after_the_earlier_ones(tiny):
    data, run = tiny
    plan = Q.make_plan([_ck(run, 1), _ck(run, 3)], [f"sweep={data}"], ("avg",), epoch_offset=9)
    assert [c.epoch for c in plan.checkpoints] == [10, 12] and plan.checkpoints[0].label == f"{CURVE_TRAINED}10"
    with pytest.raises(Q.UsageError, match="--epoch-offset"):
        Q.make_plan([_ck(run, 1)], [f"sweep={data}"], ("avg",), epoch_offset=-1)


def test_the_initial_checkpoint_is_the_k_means_start_of_a_training(tiny, tmp_path):
    from covpr.models.checkpoint import load_checkpoint

    data = write_synthetic_dataset(tmp_path / "train", scenes={"train": 2, "val": 1}, size=32, queries_per_scene=6,
                                   max_collaborators=1, max_distance_m=3.0, grid_m=2.5, yaws=2)
    cfg = tmp_path / "c.toml"
    cfg.write_text('[model]\nlayer = "layer3"\nnum_clusters = 4\nweights = "none"\n[data]\nimage_size = 32\n'
                   '[train]\nkmeans_images = 8\nkmeans_features_per_image = 8\nnum_threads = 1\n')
    out = tmp_path / "epoch_000.pt"
    assert _script().main(["initial", str(cfg), "--data", str(data), "--out", str(out)]) == 0
    ck = load_checkpoint(out)
    assert ck.epoch == 0 and ck.config.model.num_clusters == 4
    c = ck.model["netvlad.centroids"]
    assert torch.isfinite(c).all() and c.abs().sum() > 0  # centroids from k-means
    plan = Q.make_plan([out], [f"sweep={tiny[0]}"], ("avg",))
    assert plan.checkpoints[0].epoch == 0
    rc = _script().main(["initial", str(cfg), "--data", str(data), "--out", str(tmp_path / "x.pt"),
                         "--set", "train.init_from=covpr-indoor"])
    assert rc == 2 and not (tmp_path / "x.pt").exists()


def _script():
    spec = importlib.util.spec_from_file_location("quality_curve_script", REPO / "benchmarks" / "quality_curve.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv, field", [
    (["run", "--checkpoint", "/nonexistent.pt", "--data", "DATA", "--out", "O"], "--checkpoint"),
    (["run", "--checkpoint", "RUN", "--data", "sweep=/nonexistent", "--out", "O"], "--data"),
    (["run", "--checkpoint", "RUN", "--data", "DATA", "--out", "O", "--methods", "srf,fancy"], "--methods"),
    (["run", "--checkpoint", "RUN", "--data", "DATA", "--out", "O", "--methods", "srf-tau"], "--calibrate-on"),
    (["report", "O"], "quality.json"),
])
def test_bad_input_is_one_line_and_exit_2(argv, field, tiny, tmp_path, capsys):
    data, run = tiny
    argv = [str(run) if a == "RUN" else str(data) if a == "DATA" else str(tmp_path / "o") if a == "O" else a
            for a in argv]
    rc = _script().main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and field in err[0], err
    assert not (tmp_path / "o" / Q.RESULTS_JSON).exists()


@pytest.mark.e2e
def test_the_script_end_to_end(tiny, tmp_path, capsys):
    data, run = tiny
    out = tmp_path / "curve"
    argv = ["run", "--checkpoint", str(run), "--data", f"sweep={data}", "--out", str(out), "--bootstrap", "200"]
    assert _script().main(argv) == 0
    assert "3 units evaluated" in capsys.readouterr().out
    assert _script().main(argv) == 0
    assert "0 units evaluated" in capsys.readouterr().out
    doc = json.loads((out / Q.RESULTS_JSON).read_text())
    bins = {g.distance_bin_m for g in Q.gather(out).groups["sweep"]}
    expected = ["all"] + (["near <= 1.5 m"] if 1 in bins else []) + (["far >= 3 m"] if 3 in bins else []) + \
        [f"bin {b} m" for b in sorted(bins)]
    assert [p["pool"] for p in doc["pools"]] == expected
    assert set(doc["methods"]) == {"avg", "reorder", "srf", "srf-cluster"}
    assert len(doc["pools"][0]["points"]) == 3
    md = (out / Q.REPORT_MD).read_text()
    assert "## Slope of the gain" in md and (out / Q.PLOT_PNG).stat().st_size > 10_000


def test_rule_targets_at_every_checkpoint_equal_the_study_s_on_the_same_hits(tmp_path):
    from dataclasses import replace as dc_replace

    from test_fusion_rule import RULE, _targets_study

    from covpr.study.analysis import resample_for
    from covpr.study.gates import fusion_targets

    study = Study.load(_targets_study(tmp_path / "pq"), KS)
    rss = {d: resample_for(study, d, 300) for d in study.groups}
    want = fusion_targets(study, rss)
    # the same hits as checkpoints 1 and 2 of a curve whose positive control is named as the script names it
    name = {"control": "positive_control"}
    curve = Study(study.ks, study.seeds, {name.get(d, d): g for d, g in study.groups.items()},
                  {name.get(d, d): {(f"{CURVE_TRAINED}{e}", m): v for (_, m), v in hs.items() for e in (1, 2)}
                   for d, hs in study.hits.items()})
    got = Q.rule_targets(curve, 300)
    assert list(got) == [f"{CURVE_TRAINED}1", f"{CURVE_TRAINED}2"]
    for doc in got.values():
        for m in want["methods"]:
            a, b = doc["methods"][m], want["methods"][m]
            assert a["targets"] == b["targets"]
            assert a["far"]["gain"]["mean"] == pytest.approx(b["far"]["gain"]["mean"])
            assert a["control_share"]["mean"] == pytest.approx(b["control_share"]["mean"])
    res = dc_replace(Q.analyse(curve, num_resamples=300), targets=got)
    md = Q.markdown(res)
    assert "## The fusion rules against their targets, checkpoint by checkpoint" in md
    assert "| 2 | " in md and f"| `{RULE}` |" in md and "4 of 4" in md
    rows = [line for line in md.splitlines() if line.startswith("|")]
    assert max(line.count("|") - 1 for line in rows) <= 10
    assert json.loads(json.dumps(res.to_dict()))["fusion_targets"]["1"]["methods"][RULE]["targets"]["far"] is True
