"""The non-inferiority test of a claim of absence (covpr.evaluation.stats.noninferiority) against references
on small hand-made data: statsmodels' paired t-test (ttost_paired's lower one-sided test, and the one-sided
t bound) on the flat case of one seed with every group its own cluster, a naive loop bootstrap over buildings
and seeds, its false-declaration rate at the margin on simulated studies, and the power the report states."""

import math

import numpy as np
import pytest
from scipy.stats import norm
from statsmodels.stats.weightstats import DescrStatsW, ttost_paired

from covpr.evaluation.stats import (
    ALPHA,
    NonInferiority,
    Resample,
    critical_value,
    noninferiority,
    noninferiority_verdict,
)

MARGIN = 0.01


def _pair(rng, q, p_base, gain, seeds=1):
    """(S, Q) 0/1 hits of a method and its baseline: the method flips a baseline miss into a hit (or a hit
    into a miss) so that its expected gain is ``gain``."""
    base = (rng.random((seeds, q)) < p_base).astype(float)
    u = rng.random((seeds, q))
    if gain >= 0:
        hits = np.where(base == 0, (u < gain / (1 - p_base)).astype(float), 1.0)
    else:
        hits = np.where(base == 1, (u >= -gain / p_base).astype(float), 0.0)
    # a few discordant pairs the other way, so the differences take the values -1, 0, +1
    flip = rng.random((seeds, q)) < 0.05
    return np.where(flip, 1 - hits, hits), base


def test_flat_case_equals_the_paired_t_test_of_statsmodels():
    """One seed, every group its own cluster: the expanded percentile bound is the one-sided t bound, and the
    decision is ttost_paired's lower one-sided test at 5%, on every dataset not within reach of the edge."""
    rng = np.random.default_rng(0)
    agree = 0
    for case in range(14):
        q = int(rng.integers(120, 250))
        gain = float(rng.uniform(-0.06, 0.05))
        hits, base = _pair(rng, q, 0.6, gain)
        rs = Resample.draw(1, q, 2000, rng=case)
        t = noninferiority(hits, base, rs, MARGIN)
        d = hits[0] - base[0]
        lo_t = DescrStatsW(d).tconfint_mean(alpha=2 * ALPHA)[0]  # the one-sided 95% lower bound
        se = d.std(ddof=1) / math.sqrt(q)
        lattice = 1 / q  # the bootstrap means of 0 / +-1 differences lie on a grid of step 1 / Q
        assert t.lower == pytest.approx(lo_t, abs=lattice + 0.1 * se)
        assert t.clusters == q and t.estimate.n == q
        _, (_, p_lower, _), _ = ttost_paired(hits[0], base[0], -MARGIN, 1.0)
        if abs(lo_t + MARGIN) > lattice + 0.2 * se:  # decisions compared where Monte-Carlo error cannot flip them
            assert (t.decided() == 1) == (p_lower < ALPHA), (case, t.lower, lo_t, p_lower)
            agree += 1
    assert agree >= 10


def _naive_lower(values: np.ndarray, buildings: np.ndarray, b: int, rng: np.random.Generator, a: float) -> float:
    """The a-quantile of a plain loop bootstrap: draw the buildings with replacement (keeping each drawn
    building's groups), draw the seeds with replacement, average over drawn seeds of the mean over drawn groups."""
    s, _ = values.shape
    labels = np.unique(buildings)
    reps = []
    for _ in range(b):
        drawn = rng.choice(labels, labels.size, replace=True)
        cols = np.concatenate([np.flatnonzero(buildings == lab) for lab in drawn])
        seeds = rng.choice(s, s, replace=True)
        reps.append(np.mean([values[i, cols].mean() for i in seeds]))
    return float(np.quantile(reps, a))


def test_building_level_bound_equals_a_naive_loop_bootstrap():
    rng = np.random.default_rng(1)
    buildings = np.repeat(np.arange(8), rng.integers(10, 30, 8))
    q = buildings.size
    effect = rng.normal(0, 0.04, 8)[buildings]  # a between-building effect on the gain
    base = (rng.random((3, q)) < 0.6).astype(float)
    hits = np.where(rng.random((3, q)) < 0.1 + effect, 1 - base, base)
    rs = Resample.draw(3, buildings, 4000, rng=2)
    t = noninferiority(hits, base, rs, MARGIN)
    naive = _naive_lower(hits - base, buildings, 4000, np.random.default_rng(3), rs.tail(one_sided=True))
    assert t.lower == pytest.approx(naive, abs=0.15 * t.estimate.se)
    assert t.clusters == 8 and rs.scheme == "buildings"
    # the one-sided bounds lie inside the two-sided interval
    assert t.estimate.ci95[0] < t.lower < t.estimate.value < t.upper < t.estimate.ci95[1]


def test_the_same_draws_through_a_loop_give_the_same_replicates():
    rng = np.random.default_rng(4)
    buildings = np.repeat(np.arange(6), 7)
    d = rng.integers(-1, 2, (2, buildings.size)).astype(float)
    rs = Resample.draw(2, buildings, 50, rng=5)
    fast = rs.mean(d)
    for r in range(rs.num_resamples):
        w = rs.cluster_draws[r][buildings]
        per = [(d[s] * w).sum() / w.sum() for s in range(2)]
        assert fast[r] == pytest.approx(np.average(per, weights=rs.seed_weights[r]), abs=1e-6)


def test_false_non_inferiority_at_the_margin_stays_near_five_percent():
    """True gain exactly -margin (the null of the test): the share of simulated studies declared
    non-inferior stays near 5% (building effect, 12 buildings, 2 seeds)."""
    rng = np.random.default_rng(6)
    declared = 0
    studies = 300
    buildings = np.repeat(np.arange(12), 20)
    for i in range(studies):
        shift = rng.normal(0, 0.03, 12)[buildings]  # each building's own gain, mean 0
        u = rng.random((2, buildings.size))
        p_up, p_down = 0.10 + shift, 0.10 + MARGIN - shift  # expected difference: exactly -margin
        diff = np.where(u < p_up, 1.0, np.where(u > 1 - p_down, -1.0, 0.0))
        t = noninferiority(diff, np.zeros_like(diff), Resample.draw(2, buildings, 1000, rng=i), MARGIN)
        declared += t.decided() == 1
    assert 0.01 <= declared / studies <= 0.09


def test_decisions_verdicts_and_the_margin_detectable_at_80_percent_power():
    rng = np.random.default_rng(7)
    buildings = np.repeat(np.arange(12), 40)
    hits, base = _pair(rng, buildings.size, 0.6, 0.04, seeds=3)
    rs = Resample.draw(3, buildings, 4000, rng=8)
    good = noninferiority(hits, base, rs, MARGIN)
    assert good.decided() == 1 and noninferiority_verdict(good) == "reproduced"
    bad = noninferiority(base, hits, rs, MARGIN)  # the other way round: a loss of 4 points
    assert bad.decided() == -1
    assert noninferiority_verdict(bad, trained_to_plateau=False) == "not reproduced at this budget"
    assert noninferiority_verdict(bad) == "contradicted"
    tiny = noninferiority(hits[:, :5], base[:, :5], Resample.draw(3, buildings[:5], 400, rng=1), MARGIN)
    assert tiny.decided() == 0  # under MIN_GROUPS groups: nothing decided
    z = norm.ppf(0.8)
    assert good.detectable_margin() == pytest.approx((critical_value(12, True) + z) * good.estimate.se)
    d = good.to_dict()
    assert d["decided"] == 1 and d["margin"] == MARGIN and d["lower_one_sided"] == pytest.approx(good.lower, abs=1e-6)
    assert isinstance(good, NonInferiority)
    with pytest.raises(ValueError, match="margin"):
        noninferiority(hits, base, rs, 1.5)


def test_a_pooled_test_over_bins_detects_what_no_single_bin_can():
    """The review's case: a small loss in every far bin, none decided after Holm ("SRF loses nothing
    decided in any bin"), while the pooled non-inferiority test does not let "no loss" through."""
    from covpr.evaluation.stats import adjust, gain_estimate

    rng = np.random.default_rng(9)
    bins = np.tile(np.repeat(np.arange(6), 25), 10)  # 6 far bins, 25 groups per bin per building
    buildings = np.repeat(np.arange(10), 150)
    base = (rng.random((3, bins.size)) < 0.6).astype(float)
    hits = np.where((base == 1) & (rng.random((3, bins.size)) < 0.015), 0.0, base)  # about -0.9 points
    rs = Resample.draw(3, buildings, 2000, rng=10)
    cells = [gain_estimate(hits, base, rs, bins == b) for b in range(6)]
    adjusted = adjust([c.p_value for c in cells], "holm")
    pooled = noninferiority(hits, base, rs, MARGIN)
    assert not any(p < ALPHA and c.ci95[1] < 0 for c, p in zip(cells, adjusted, strict=True))
    assert pooled.decided() != 1 and pooled.upper < 0 and noninferiority_verdict(pooled) != "reproduced"


def test_study_claims_of_absence_are_declared_noninferiority_endpoints(tmp_path):
    """On a synthetic study (SRF's gain a known step: +0.25 near, exactly 0 from 3 m on): "no loss from 3 m
    on" is reproduced by its non-inferiority endpoint, a method losing 5 points far away is not, the distance
    claim says which half it reproduces, and the control and sweep tables carry the query-time methods."""
    from synthetic_study import write_study

    from covpr.study.analysis import build_results
    from covpr.study.per_query import Study
    from covpr.study.preset import DEFAULT_ENDPOINTS, Endpoint

    run = write_study(tmp_path / "run")
    study = Study.load(run / "per_query", (1, 5, 10))
    loses = Endpoint("reorder_no_loss_far", "re-ordering loses nothing far away", "noninferiority",
                     dataset="sweep", method="none:reorder", baseline="none:single", threshold=MARGIN, far_m=3.0)
    doc = build_results(study, ("single", "avg", "reorder", "srf"), 200, endpoints=(*DEFAULT_ENDPOINTS, loses))
    claims = {c["name"]: c for c in doc["claims"]}
    far = claims["srf_no_loss_far"]
    assert far["verdict"] == "reproduced" and far["noninferiority"]["decided"] == 1
    assert far["groups"] == 9 * 20 and far["noninferiority"]["margin"] == MARGIN  # bins 3, 5, 8, 12 m
    assert claims["query_time_srf_no_loss_far"]["verdict"] == "reproduced"
    bad = claims["reorder_no_loss_far"]
    assert bad["verdict"] == "not reproduced at this budget" and bad["noninferiority"]["upper_one_sided"] < -MARGIN
    assert "confidence_not_below_srf" not in claims  # the study did not evaluate srf-confidence
    halves = claims["gain_shrinks_with_distance"]["halves"]
    assert halves == {"shrinks": "reproduced", "stays_positive_far": "not decided at this size"}
    from covpr.study.report import claims_table

    row = next(ln for ln in claims_table(doc).splitlines() if "shrinks with inter-robot" in ln)
    assert row.endswith("| reproduced (the half 'the gain shrinks'; the half 'it stays positive far away': not decided "
                        "at this size) |")  # the verdict column says both halves; the measured column numbers only
    assert "reproduced" not in claims["gain_shrinks_with_distance"]["measured"]
    control = doc["positive_control"]["gain"]
    assert {"srf", "avg", "reorder", "srf (query time)"} <= set(control)
    assert doc["positive_control"]["trained"]["srf (query time)"] == "none"
    assert "srf (query time)" in doc["distance_sweep"]["gain"]
    ni = doc["statistics"]["noninferiority"]
    assert "one-sided 95%" in ni and "Holm" in ni
