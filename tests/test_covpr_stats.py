"""The statistics behind every reported number: the exact query-level test against brute force and scipy,
the hierarchical bootstrap's coverage with a known building effect, Holm / BH against reference
definitions, Monte-Carlo stability, and p-values never stored as 0."""

import itertools
import math

import numpy as np
import pytest
from scipy.stats import binomtest, false_discovery_control, permutation_test

from covpr.evaluation.stats import (
    MIN_BUILDINGS,
    P_FLOOR,
    Estimate,
    Resample,
    adjust,
    detectable_gain,
    format_p,
    gain_estimate,
    recall_estimate,
    sign_flip_p,
    slope_estimate,
    verdict,
)


def _brute_sign_flip(diff: np.ndarray) -> float:
    d = diff.mean(axis=0)
    t_obs = abs(d.sum())
    hits = total = 0
    for signs in itertools.product((-1, 1), repeat=d.size):
        total += 1
        hits += abs((np.array(signs) * d).sum()) >= t_obs - 1e-12
    return hits / total


@pytest.mark.parametrize("seed", range(6))
def test_sign_flip_equals_brute_force_permutation(seed):
    rng = np.random.default_rng(seed)
    s, q = (1, 2, 3, 3, 5, 2)[seed], 11
    h = (rng.random((s, q)) < 0.6).astype(float)
    b = (rng.random((s, q)) < 0.45).astype(float)
    assert sign_flip_p(h - b) == pytest.approx(_brute_sign_flip(h - b), abs=1e-12)


def test_sign_flip_equals_scipy_paired_permutation_test():
    rng = np.random.default_rng(3)
    h = (rng.random((3, 12)) < 0.7).astype(float)
    b = (rng.random((3, 12)) < 0.5).astype(float)
    ref = permutation_test((h.mean(0), b.mean(0)), lambda x, y: np.mean(x - y), permutation_type="samples",
                           alternative="two-sided", n_resamples=np.inf)
    assert sign_flip_p(h - b) == pytest.approx(ref.pvalue, rel=1e-9)


@pytest.mark.parametrize("wins,losses,ties", [(0, 0, 10), (3, 9, 40), (17, 8, 100), (12, 12, 3), (1, 0, 0)])
def test_one_seed_sign_flip_is_the_exact_mcnemar_test(wins, losses, ties):
    h = np.array([1] * wins + [0] * losses + [1] * ties, float)
    b = np.array([0] * wins + [1] * losses + [1] * ties, float)
    want = 1.0 if wins + losses == 0 else binomtest(wins, wins + losses, 0.5).pvalue
    assert sign_flip_p((h - b)[None]) == pytest.approx(want, rel=1e-9)


def test_pooling_seeds_would_overstate_significance():
    """Three seeds that agree on every query: the query-level test sees Q queries, not 3 Q pairs."""
    rng = np.random.default_rng(0)
    one = (rng.random(60) < 0.3).astype(float) - (rng.random(60) < 0.2).astype(float)
    d = np.stack([one] * 3)
    assert sign_flip_p(d) == pytest.approx(sign_flip_p(one[None]), rel=1e-9)
    wins, losses = int((d > 0).sum()), int((d < 0).sum())
    assert binomtest(wins, wins + losses).pvalue < sign_flip_p(d) / 2   # the pooled McNemar p-value


def test_p_values_are_never_zero():
    d = np.ones((3, 4000))                       # 4,000 wins on every seed: p about 2^-3999
    p = sign_flip_p(d)
    assert p == P_FLOOR and p > 0
    e = gain_estimate(np.ones((3, 4000)), np.zeros((3, 4000)), Resample.draw(3, 4000, 200))
    assert e.to_dict()["p_value"] > 0 and format_p(e.p_value) == "p < 1e-6"
    assert format_p(0.0123) == "p=0.012"


def _holm_reference(p):
    m = len(p)
    order = sorted(range(m), key=lambda i: p[i])
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


@pytest.mark.parametrize("seed", range(5))
def test_holm_and_bh_match_reference_implementations(seed):
    rng = np.random.default_rng(seed)
    p = list(rng.random(17) ** 3)
    assert adjust(p, "holm") == pytest.approx(_holm_reference(p), rel=1e-12)
    assert adjust(p, "bh") == pytest.approx(list(false_discovery_control(p, method="bh")), rel=1e-12)
    with_none = [None, *p[:4], None]
    assert adjust(with_none, "holm")[0] is None and adjust(with_none, "holm")[1:5] == pytest.approx(
        _holm_reference(p[:4]))


def _study_with_building_effect(rng, buildings=12, seeds=3, sigma_b=0.12):
    """Paired 0/1 outcomes (hits, base), each (S, Q), of Q groups in J buildings whose true gains differ (a
    building effect), plus a per-query propensity shared by the seeds; the population gain is 0 by symmetry.
    A miss of the baseline turns into a hit with probability 0.3 + g, a hit into a miss with 0.3 - g."""
    n = rng.integers(15, 41, buildings)
    scene = np.repeat(np.arange(buildings), n)
    g = np.clip(rng.normal(0, sigma_b, buildings)[scene] + rng.normal(0, 0.08, scene.size), -0.3, 0.3)
    base = (rng.random((seeds, scene.size)) < 0.5).astype(float)
    u = rng.random((seeds, scene.size))
    hits = np.where(base == 0, u < 0.3 + g, u >= 0.3 - g).astype(float)
    return hits, base, scene


@pytest.mark.slow  # long: runs in `make test-scale` (CI runs it too), keeping `make test` short
def test_hierarchical_bootstrap_covers_95_percent_with_a_building_effect():
    """1,000 simulated studies with a between-building effect: the building-level interval covers the true
    gain (0) in 95% +- 3% of them, while resampling groups as if independent does not."""
    rng = np.random.default_rng(7)
    reps, inside, inside_flat = 1000, 0, 0
    for i in range(reps):
        h, b, scene = _study_with_building_effect(rng)
        rs = Resample.draw(3, scene, 1000, rng=i)
        assert rs.scheme == "buildings"
        lo, hi = gain_estimate(h, b, rs).ci95
        inside += lo <= 0 <= hi
        if i < 300:
            lo, hi = gain_estimate(h, b, Resample.draw(3, scene.size, 1000, rng=i)).ci95
            inside_flat += lo <= 0 <= hi
    assert 0.92 <= inside / reps <= 0.98, inside / reps
    assert inside_flat / 300 < 0.90, inside_flat / 300


def test_few_buildings_fall_back_to_groups_and_say_so():
    scene = np.repeat(np.arange(MIN_BUILDINGS - 1), 20)
    assert Resample.draw(1, scene, 100).scheme == "groups"
    assert Resample.draw(1, np.repeat(np.arange(MIN_BUILDINGS), 20), 100).scheme == "buildings"


def test_paired_gain_interval_is_narrower_than_unpaired():
    rng = np.random.default_rng(2)
    q = 300
    base = (rng.random((1, q)) < 0.5).astype(np.float32)
    hits = base.copy()
    flip = rng.random((1, q)) < 0.1
    hits[flip] = 1 - hits[flip]
    rs = Resample.draw(1, q, 2000, rng=0)
    paired = gain_estimate(hits, base, rs)
    w = (paired.ci95[1] - paired.ci95[0])
    r1, r0 = recall_estimate(hits, rs), recall_estimate(base, rs)
    unpaired = math.hypot((r1.ci95[1] - r1.ci95[0]), (r0.ci95[1] - r0.ci95[0]))
    assert w < unpaired / 2


def test_slope_recovers_a_known_trend():
    rng = np.random.default_rng(4)
    x = np.repeat(np.arange(1, 16), 200).astype(float)
    scene = np.tile(np.arange(20), x.size // 20)
    p_gain = np.clip(0.3 - 0.02 * x, 0, 1)
    base = np.zeros((2, x.size))
    hits = (rng.random((2, x.size)) < p_gain).astype(float)
    e = slope_estimate(hits, base, x, Resample.draw(2, scene, 1000, rng=1))
    assert e.ci95[0] < -0.02 < e.ci95[1] and e.ci95[1] < 0 and e.buildings == 20


def test_detectable_gain_follows_the_expanded_interval_rule():
    """The gain detected with 80% power is (c + z_0.8) SE, c the expanded interval's reach in SE: 1 + z_0.8 /
    c half-widths (1.37 for 12 buildings, 1.38 for 16), not the normal rule's 2.80 SE (1.22 half-widths for
    12 buildings); a cell of a Holm family needs more."""
    from scipy.stats import norm

    from covpr.evaluation.stats import critical_value

    rng = np.random.default_rng(5)
    h = (rng.random((3, 400)) < 0.5).astype(float)
    b = (rng.random((3, 400)) < 0.5).astype(float)
    e = gain_estimate(h, b, Resample.draw(3, np.repeat(np.arange(16), 25), 4000, rng=2))
    half = (e.ci95[1] - e.ci95[0]) / 2
    c = critical_value(16)
    assert half / e.se == pytest.approx(c, rel=0.06)
    assert detectable_gain(e, 16) / half == pytest.approx(1 + norm.ppf(0.8) / c, rel=0.06)
    assert detectable_gain(e) == detectable_gain(e, e.buildings)
    assert critical_value(12) == pytest.approx(2.299, abs=1e-3)
    assert (critical_value(12) + norm.ppf(0.8)) / (norm.ppf(0.975) + norm.ppf(0.8)) == pytest.approx(7.4 / 6.6, rel=0.01)
    assert detectable_gain(e, 16, family=45) == pytest.approx((norm.ppf(1 - 0.025 / 45) + norm.ppf(0.8)) * e.se)


def test_interval_ends_are_stable_across_bootstrap_seeds():
    """The Monte-Carlo error the report states bounds the spread of the ends over 20 bootstrap seeds, and
    a gain near the edge of significance keeps its verdict (it is refined)."""
    rng = np.random.default_rng(6)
    scene = np.repeat(np.arange(12), 30)
    base = (rng.random((3, scene.size)) < 0.5).astype(float)
    hits = base.copy()
    flip = rng.random(base.shape) < 0.12
    hits[flip] = 1 - hits[flip]
    hits[:, :24] = 1
    ests = [gain_estimate(hits, base, Resample.draw(3, scene, 4000, rng=s)) for s in range(20)]
    los = np.array([e.ci95[0] for e in ests])
    assert los.std() < 4 * max(e.mc_error for e in ests)
    assert len({verdict(e, +1) for e in ests}) == 1
    assert len({e.decided() for e in ests}) == 1


def test_decided_needs_the_test_and_the_interval_to_agree():
    e = Estimate(0.1, (0.01, 0.2), 50, (0.1,), p_value=0.08)
    assert e.excludes_zero() == 1 and e.decided() == 0
    assert Estimate(0.1, (0.01, 0.2), 50, (0.1,), p_value=0.01).decided() == 1
    assert Estimate(0.1, (0.01, 0.2), 50, (0.1,), p_value=0.01, p_adjusted=0.2).decided() == 0
    assert Estimate(0.1, (0.01, 0.2), 5, (0.1,), p_value=0.001).decided() == 0   # too few groups


def test_verdict_wording_names_the_budget():
    e = Estimate(-0.1, (-0.2, -0.01), 50, (-0.1,))
    assert verdict(e, +1) == "contradicted"
    assert verdict(e, +1, trained_to_plateau=False) == "not reproduced at this budget"
    assert verdict(e, -1) == "reproduced"
    assert verdict(Estimate(0.0, (-0.1, 0.1), 50, (0.0,)), +1) == "not decided at this size"


def test_regime_gives_steps_per_seed_and_the_pretraining_it_started_from():
    from covpr.study.analysis import Regime

    r = Regime("covpr-indoor", 128, 95.0, False, (71, 100, 114), None)
    text = r.describe(0.638)
    assert "71, 100, 114 optimizer steps per seed (single-agent)" in text and "mean" not in text
    assert "after pretraining steps not recorded here" in text and "not trained to a plateau" in text
    assert "after 1,234 optimizer steps of pretraining" in Regime("covpr-indoor", 128, 95.0, True, (95,), 1234).describe(None)
    assert "pretraining" not in Regime("none", 64, 10.0, True, (10,)).describe(None)
    assert "10 optimizer steps (single-agent, mean over seeds)" in Regime("none", 64, 10.0, True).describe(None)
