"""Intervals and tests for every reported number: paired bootstrap over query groups and seeds, the exact
McNemar test, the least-squares slope of a per-query gain, and the smallest gain a dataset can detect.

Data layout: a method's hits on one dataset are an array ``(S, Q)`` of 0/1 (S training seeds, Q query
groups in one fixed order shared by every method). A gain is a method's hits minus the baseline's hits on
the same groups and seeds.

Resampling scheme (:class:`Resample`): each of the B replicates draws the Q query groups with replacement
(multinomial counts, **one draw shared by every method, seed and subset**, so gains stay paired and
subsets of the same replicate are consistent) and, independently, the S seeds with replacement. A
replicate's statistic is the seed-weighted mean over seeds of the group-weighted mean over groups, so the
interval holds both the test-set sampling and the spread over training seeds. The 95% interval is the
2.5 and 97.5 percentiles of the B replicates (percentile bootstrap). Replicates are drawn from a seeded
``numpy.random.Generator``, so a report is reproducible to the last digit.

The exact test (:func:`mcnemar_exact`) pools the discordant pairs over seeds. Taking seeds as strata gives
the same p-value: under the null each stratum's count of "method right, baseline wrong" among its n_s
discordant pairs is Binomial(n_s, 1/2), so their sum is Binomial(sum n_s, 1/2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

NUM_RESAMPLES = 2000
"""Bootstrap replicates of every interval (the report states it)."""
LEVEL = 0.95
MIN_GROUPS = 10
"""Fewer query groups than this never decide anything: a percentile bootstrap of 2 or 3 groups can give a
zero-width interval that excludes 0 by accident of the sample."""


@dataclass(frozen=True)
class Resample:
    """B bootstrap replicates for S seeds and Q query groups.

    group_weights : (B, Q) float32 multinomial counts (each row sums to Q).
    seed_weights  : (B, S) float32 multinomial counts (each row sums to S).
    """

    group_weights: np.ndarray = field(repr=False)
    seed_weights: np.ndarray = field(repr=False)

    @classmethod
    def draw(cls, num_seeds: int, num_groups: int, num_resamples: int = NUM_RESAMPLES,
             rng: np.random.Generator | int = 0) -> Resample:
        rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
        q = max(int(num_groups), 1)
        gw = rng.multinomial(q, np.full(q, 1.0 / q), size=num_resamples).astype(np.float32)
        s = max(int(num_seeds), 1)
        sw = rng.multinomial(s, np.full(s, 1.0 / s), size=num_resamples).astype(np.float32)
        return cls(gw[:, :num_groups], sw)

    @property
    def num_resamples(self) -> int:
        return int(self.group_weights.shape[0])

    def per_seed(self, values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """values (S, Q) -> (B, S): each seed's weighted mean over the (masked) groups, per replicate."""
        w = self.group_weights if mask is None else self.group_weights[:, mask]
        v = np.asarray(values, np.float32) if mask is None else np.asarray(values, np.float32)[:, mask]
        with np.errstate(invalid="ignore", divide="ignore"):
            return (w @ v.T) / w.sum(axis=1, keepdims=True)

    def combine(self, per_seed: np.ndarray) -> np.ndarray:
        """(B, S) per-seed replicate statistics -> (B,) with the seeds resampled."""
        s = self.seed_weights
        return (per_seed * s).sum(axis=1) / s.sum(axis=1)

    def mean(self, values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """(S, Q) -> (B,) replicate means over seeds and (masked) groups."""
        return self.combine(self.per_seed(values, mask))


@dataclass(frozen=True)
class Estimate:
    """A number with its interval: ``value`` (mean over seeds of the mean over groups), ``ci95`` (lo, hi),
    ``n`` query groups, ``per_seed`` values, and for gains the exact test's ``p_value``."""

    value: float
    ci95: tuple[float, float]
    n: int
    per_seed: tuple[float, ...]
    p_value: float | None = None

    def excludes_zero(self) -> int:
        """+1 if the interval lies above 0, -1 if below, 0 if it holds 0 or rests on fewer than
        :data:`MIN_GROUPS` groups (not decided)."""
        lo, hi = self.ci95
        if self.n < MIN_GROUPS:
            return 0
        return 1 if lo > 0 else (-1 if hi < 0 else 0)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"mean": _f(self.value), "ci95": [_f(self.ci95[0]), _f(self.ci95[1])], "n": self.n,
                             "per_seed": [_f(v) for v in self.per_seed]}
        if self.p_value is not None:
            d["p_value"] = _f(self.p_value)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Estimate:
        nan = float("nan")
        lo, hi = (nan if v is None else v for v in d["ci95"])
        return cls(nan if d["mean"] is None else d["mean"], (lo, hi), int(d["n"]),
                   tuple(nan if v is None else v for v in d.get("per_seed", ())), d.get("p_value"))


def _f(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return None if not math.isfinite(v) else round(v, 6)


def _interval(replicates: np.ndarray) -> tuple[float, float]:
    r = replicates[np.isfinite(replicates)]
    if r.size == 0:
        return (math.nan, math.nan)
    a = (1 - LEVEL) / 2
    lo, hi = np.percentile(r.astype(np.float64), [100 * a, 100 * (1 - a)])
    return (float(lo), float(hi))


def _point(values: np.ndarray, mask: np.ndarray | None) -> tuple[float, tuple[float, ...], int]:
    v = np.asarray(values, np.float64)
    if mask is not None:
        v = v[:, mask]
    n = int(v.shape[1])
    if n == 0:
        return math.nan, tuple(math.nan for _ in range(v.shape[0])), 0
    per = v.mean(axis=1)
    return float(per.mean()), tuple(float(x) for x in per), n


def recall_estimate(hits: np.ndarray, rs: Resample, mask: np.ndarray | None = None) -> Estimate:
    """hits (S, Q) 0/1 -> recall with its paired-bootstrap interval (over the masked groups)."""
    value, per, n = _point(hits, mask)
    return Estimate(value, _interval(rs.mean(hits, mask)) if n else (math.nan, math.nan), n, per)


def gain_estimate(hits: np.ndarray, base: np.ndarray, rs: Resample, mask: np.ndarray | None = None) -> Estimate:
    """Paired gain ``hits - base`` (both (S, Q), the same groups and seeds) with interval and exact p-value."""
    d = np.asarray(hits, np.float32) - np.asarray(base, np.float32)
    value, per, n = _point(d, mask)
    if n == 0:
        return Estimate(math.nan, (math.nan, math.nan), 0, per, None)
    h, b = (np.asarray(hits, bool), np.asarray(base, bool)) if mask is None else \
        (np.asarray(hits, bool)[:, mask], np.asarray(base, bool)[:, mask])
    return Estimate(value, _interval(rs.mean(d, mask)), n, per, mcnemar_exact(h, b))


def mcnemar_exact(hits: np.ndarray, base: np.ndarray) -> float:
    """Two-sided exact McNemar p-value on paired 0/1 outcomes (any shape; seeds pooled, see module doc):
    ``2 * P(X <= min(b, c))`` for X ~ Binomial(b + c, 1/2), capped at 1; 1 without discordant pairs."""
    from scipy.stats import binom

    h, b = np.asarray(hits, bool), np.asarray(base, bool)
    wins, losses = int((h & ~b).sum()), int((~h & b).sum())
    n = wins + losses
    if n == 0:
        return 1.0
    return float(min(1.0, 2.0 * binom.cdf(min(wins, losses), n, 0.5)))


def slope_estimate(hits: np.ndarray, base: np.ndarray, x: np.ndarray, rs: Resample,
                   mask: np.ndarray | None = None) -> Estimate:
    """Least-squares slope of the per-query gain ``hits - base`` against ``x`` (Q,) (e.g. distance, metres),
    in gain per unit of x, over all (masked) groups; interval from the same paired bootstrap."""
    d = np.asarray(hits, np.float64) - np.asarray(base, np.float64)
    x = np.asarray(x, np.float64)
    if mask is not None:
        d, x = d[:, mask], x[mask]
        w = rs.group_weights[:, mask].astype(np.float64)
    else:
        w = rs.group_weights.astype(np.float64)
    n = int(x.size)
    if n < 2 or np.ptp(x) == 0:
        return Estimate(math.nan, (math.nan, math.nan), n, (), None)
    per = tuple(float(np.polyfit(x, row, 1)[0]) for row in d)
    sw, sx, sxx = w.sum(1), w @ x, w @ (x * x)
    sd, sxd = w @ d.T, w @ (x[:, None] * d.T)          # (B, S)
    with np.errstate(invalid="ignore", divide="ignore"):
        slopes = (sw[:, None] * sxd - sx[:, None] * sd) / (sw * sxx - sx * sx)[:, None]
    reps = rs.combine(slopes)
    return Estimate(float(np.mean(per)), _interval(reps), n, per, None)


def min_detectable_gain(hits: np.ndarray, base: np.ndarray, rs: Resample, mask: np.ndarray | None = None) -> float:
    """Half-width of the interval a zero gain would get at this size and discordance: the bootstrap
    interval of the observed paired gain, centred on 0 (its width does not depend on the centre)."""
    e = gain_estimate(hits, base, rs, mask)
    lo, hi = e.ci95
    return float((hi - lo) / 2) if math.isfinite(lo) and math.isfinite(hi) else math.nan


def verdict(e: Estimate | None, direction: int) -> str | None:
    """"reproduced" when the interval excludes 0 in the claimed direction (+1 gain, -1 loss),
    "contradicted" when it excludes 0 the other way, else (or with fewer than :data:`MIN_GROUPS` groups)
    "not decided at this size" (None: no data)."""
    if e is None or not math.isfinite(e.value):
        return None
    side = e.excludes_zero()
    if side == 0:
        return "not decided at this size"
    return "reproduced" if side == direction else "contradicted"


__all__ = ["LEVEL", "MIN_GROUPS", "NUM_RESAMPLES", "Estimate", "Resample", "gain_estimate", "mcnemar_exact",
           "min_detectable_gain", "recall_estimate", "slope_estimate", "verdict"]
