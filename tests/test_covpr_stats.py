"""The statistics behind every reported number: bootstrap coverage, the exact test, paired vs unpaired."""

import math

import numpy as np
import pytest
from scipy.stats import binomtest

from covpr.evaluation.stats import (
    Resample,
    gain_estimate,
    mcnemar_exact,
    min_detectable_gain,
    recall_estimate,
    slope_estimate,
    verdict,
)


def test_bootstrap_interval_covers_true_recall_95_percent():
    """1,000 simulated test sets of 200 queries with hit probability p: the interval covers p in 95% +- 3%."""
    rng = np.random.default_rng(0)
    p, q, reps = 0.6, 200, 1000
    rs = Resample.draw(1, q, 2000, rng=1)
    # one resample shared by every replicate (the scheme shares it by design); each test set is new data
    hits = (rng.random((reps, q)) < p).astype(np.float32)
    boots = rs.group_weights @ hits.T / q                     # (B, reps): each replicate's bootstrap means
    lo, hi = np.percentile(boots, [2.5, 97.5], axis=0)
    coverage = float(((lo <= p) & (p <= hi)).mean())
    assert 0.92 <= coverage <= 0.98, coverage
    # the library function gives the same interval as the vectorised computation above
    e = recall_estimate(hits[:1], rs)
    assert e.ci95 == pytest.approx((lo[0], hi[0]), abs=1e-6)
    assert e.n == q and e.value == pytest.approx(hits[0].mean())


@pytest.mark.parametrize("wins,losses,ties", [(0, 0, 10), (3, 9, 40), (17, 8, 100), (12, 12, 3), (1, 0, 0)])
def test_mcnemar_matches_binomtest(wins, losses, ties):
    h = np.array([1] * wins + [0] * losses + [1] * ties, bool)
    b = np.array([0] * wins + [1] * losses + [1] * ties, bool)
    p = mcnemar_exact(h, b)
    expect = 1.0 if wins + losses == 0 else binomtest(wins, wins + losses, 0.5).pvalue
    assert p == pytest.approx(expect, rel=1e-9)


def test_paired_gain_interval_is_narrower_than_unpaired():
    rng = np.random.default_rng(3)
    q = 400
    base = rng.random(q) < 0.5
    flip = rng.random(q) < 0.15                       # the method differs from the baseline on 15% of queries
    method = np.where(flip, rng.random(q) < 0.7, base)
    rs = Resample.draw(1, q, 2000, rng=4)
    paired = gain_estimate(method[None], base[None], rs)
    # unpaired: the two recalls resampled independently
    rs2 = Resample.draw(1, q, 2000, rng=5)
    unpaired = rs.mean(method[None].astype(np.float32)) - rs2.mean(base[None].astype(np.float32))
    ulo, uhi = np.percentile(unpaired, [2.5, 97.5])
    assert paired.ci95[1] - paired.ci95[0] < 0.6 * (uhi - ulo)
    assert paired.value == pytest.approx(method.mean() - base.mean())
    assert paired.p_value == pytest.approx(mcnemar_exact(method, base))


def test_seeds_widen_the_interval_and_mask_selects_groups():
    rng = np.random.default_rng(7)
    q = 300
    same = (rng.random((1, q)) < 0.5).repeat(3, axis=0).astype(np.float32)
    spread = same.copy()
    spread[1] = rng.random(q) < 0.2          # a seed that disagrees widely
    rs = Resample.draw(3, q, 2000, rng=8)
    w_same = np.subtract(*recall_estimate(same, rs).ci95[::-1])
    w_spread = np.subtract(*recall_estimate(spread, rs).ci95[::-1])
    assert w_spread > w_same
    mask = np.arange(q) < 100
    e = recall_estimate(same, rs, mask)
    assert e.n == 100 and e.value == pytest.approx(same[0, :100].mean())


def test_slope_recovers_a_known_trend():
    rng = np.random.default_rng(11)
    x = np.repeat(np.arange(1, 16), 200).astype(float)
    base = rng.random(x.size) < 0.5
    p_gain = np.clip(0.3 - 0.02 * x, 0, 1)          # gain shrinks by 2 points per metre
    method = base | (rng.random(x.size) < p_gain)
    rs = Resample.draw(1, x.size, 2000, rng=12)
    e = slope_estimate(method[None], base[None], x, rs)
    naive = np.polyfit(x, method.astype(float) - base, 1)[0]
    assert e.value == pytest.approx(naive)
    assert e.ci95[0] < e.value < e.ci95[1] < 0
    assert verdict(e, -1) == "reproduced" and verdict(e, +1) == "contradicted"


def test_zero_gain_is_not_decided_and_min_detectable_gain_scales_with_size():
    rng = np.random.default_rng(2)
    sizes = (100, 1600)
    mdg = []
    for q in sizes:
        base = rng.random(q) < 0.5
        method = np.where(rng.random(q) < 0.25, ~base, base)   # 25% discordant, no true gain
        rs = Resample.draw(1, q, 2000, rng=q)
        mdg.append(min_detectable_gain(method[None], base[None], rs))
    # half-width ~ 1.96 sqrt(0.25 / q): 16x the queries, a quarter of the width
    assert mdg[0] == pytest.approx(1.96 * math.sqrt(0.25 / sizes[0]), rel=0.25)
    assert mdg[1] == pytest.approx(mdg[0] / 4, rel=0.3)
    e = gain_estimate(np.zeros((1, 50)), np.zeros((1, 50)), Resample.draw(1, 50, 500))
    assert verdict(e, +1) == "not decided at this size" and e.p_value == 1.0
