"""Intervals and tests for every reported number: a paired hierarchical bootstrap (buildings, seeds), the
exact query-level sign-flip test, multiplicity adjustment, the slope of a per-query gain, and the gain a
dataset can detect with 80% power.

Data layout: a method's hits on one dataset are an array ``(S, Q)`` of 0/1 (S training seeds, Q query
groups in one fixed order shared by every method). Each group belongs to a *cluster* ``(Q,)``: its building
(scene), the unit of generalisation. A gain is a method's hits minus the baseline's hits on the same groups
and seeds.

**Interval (:class:`Resample`).** Each of B replicates draws the J buildings with replacement, keeping every
group of a drawn building (a building drawn twice counts twice), and, independently, the S seeds with
replacement; one draw is shared by every method, seed and subset, so gains stay paired. A replicate's
statistic is the seed-weighted mean over seeds of the group-weighted mean over the drawn groups. This is the
two-stage scheme of Davison & Hinkley (1997, section 3.8) with its second stage (groups within a building)
drawn *without* replacement: drawing groups again *with* replacement inside each drawn building counts the
within-building variance twice (a simulation in ``tests/test_covpr_stats.py`` shows 99-100% coverage for a
nominal 95% interval). With few buildings a percentile interval is too narrow (its variance is (J-1)/J of
the truth and its tails normal, not t), so the interval is Hesterberg's *expanded percentile* interval: the
``a`` and ``1 - a`` percentiles with ``a = Phi(-sqrt(J / (J - 1)) * t_{J-1, 0.975})`` (1.1% for J = 12, 2.4%
for J = 300). A dataset with fewer than :data:`MIN_BUILDINGS` buildings cannot estimate the
between-building variance: its groups are resampled as if independent (every group its own cluster), and
:attr:`Resample.scheme` says so, which the report states beside the table.

**Test (:func:`sign_flip_p`).** Seeds are evaluated on the same queries and their outcomes on one query
agree, so the unit of the test is the query: the seed-averaged per-query difference ``d_q``. Under the null
(method and baseline exchangeable on every query) each ``d_q`` is as likely to be ``-d_q``; the p-value is
the exact two-sided sign-flip (permutation) p-value of ``T = sum_q d_q``. ``S * d_q`` is an integer, so
the null distribution of T is an exact convolution of scaled binomials (no Monte Carlo); with one seed it is
the exact McNemar test. p-values are stored as floats, never rounded: one below the smallest normal double
is stored as that double (:data:`P_FLOOR`).

**Multiplicity (:func:`adjust`).** Holm (family-wise error) or Benjamini-Hochberg (false discovery rate)
over a declared family of cells (bins x K of one series). A cell is *decided* (bold in the report) only when
its adjusted p-value is under 0.05 **and** its interval excludes 0 on the same side: a test and an interval
that disagree decide nothing.

**Monte-Carlo error.** Every interval end carries its Monte-Carlo standard error from batch means (the
replicates cut into 20 batches). An end within 3 Monte-Carlo errors of 0 is recomputed from a draw 8 times
larger (:meth:`Resample.refined`), so a verdict does not move with the bootstrap seed.

**Non-inferiority (:func:`noninferiority`).** A claim of absence ("no loss from 3 m on", "not below SRF")
is tested as such: ``method - baseline`` is *non-inferior* with margin ``delta`` (a recall fraction, 0.01 =
one point) when the one-sided 95% lower bound of the paired gain lies above ``-delta``. The bound comes from
the same hierarchical bootstrap (buildings, seeds) and the same expanded percentile rule with its one-sided
tail, ``a = Phi(-sqrt(J / (J - 1)) * t_{J-1, 0.95})``; it is *inferior* when the one-sided upper bound lies
below ``-delta``, and undecided otherwise. Pooled over the bins a claim covers, it is one test, so no
multiplicity adjustment applies; "is there any loss in some bin" stays the Holm family of the bins.

**Power.** :func:`detectable_gain` is the gain the rule actually applied detects with 80% power: an
interval decides when it excludes 0, i.e. when the gain exceeds ``c * SE`` with ``c = sqrt(J / (J - 1)) *
t_{J-1, 0.975}`` (the expanded interval's half-width in standard errors: 2.30 for J = 12 buildings, 2.38 for
J = 10), and within a family of m cells Holm also asks for a p-value under ``0.05 / m`` (``c`` at least
``z_{1 - 0.025 / m}``); so the detectable gain is ``(c + z_0.8) * SE``, 1.37 times the half-width for J =
12 (the normal rule ``(z_0.975 + z_0.8) * SE`` is 1.22 times it, and understates what the study can detect
by 12%). :meth:`NonInferiority.detectable_margin` is the same for a non-inferiority test: the smallest margin
it shows with 80% power when the true difference is 0, ``(c_one_sided + z_0.8) * SE``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

NUM_RESAMPLES = 4000
"""Bootstrap replicates of every interval (the report states it); borderline ends get 8 times more."""
LEVEL = 0.95
ALPHA = 0.05
POWER = 0.80
MIN_GROUPS = 10
"""Fewer query groups than this never decide anything."""
MIN_BUILDINGS = 5
"""With fewer buildings the between-building variance cannot be estimated: groups are resampled instead."""
P_FLOOR = float(np.finfo(np.float64).tiny)
"""The smallest p-value stored (2.2e-308): an exact p-value below it is stored as it, never as 0."""
MC_BATCHES = 20
REFINE_FACTOR = 8
REFINE_WITHIN_MC = 3.0
MAX_DRAW_CELLS = 60_000_000
"""A refined draw holds at most this many (replicate, cluster) counts (240 MB of float32)."""
ADJUSTMENTS = ("holm", "bh")


def _rng(rng: np.random.Generator | int) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


@dataclass(frozen=True)
class Resample:
    """B bootstrap replicates of S seeds and Q query groups in J clusters.

    clusters      : (Q,) int64 cluster index of each group, 0..J-1 (buildings; or 0..Q-1 for scheme "groups").
    cluster_draws : (B, J) float32 times each cluster is drawn (each row sums to J; exact in float32).
    seed_weights  : (B, S) float32 times each seed is drawn (each row sums to S).
    scheme        : "buildings" or "groups".
    seed          : the root seed of the draw (a refined draw derives its own from it).
    buildings     : (Q,) int64 building index of each group (what the counts report, whatever the scheme).
    """

    clusters: np.ndarray = field(repr=False)
    cluster_draws: np.ndarray = field(repr=False)
    seed_weights: np.ndarray = field(repr=False)
    scheme: str = "buildings"
    seed: int = 0
    buildings: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def draw(cls, num_seeds: int, groups: int | Sequence[Any] | np.ndarray,
             num_resamples: int = NUM_RESAMPLES, rng: int = 0) -> Resample:
        """``groups``: the building label of every group ((Q,) any hashable values), or a group count (each
        group its own cluster). Fewer than :data:`MIN_BUILDINGS` distinct buildings: scheme "groups"."""
        if isinstance(groups, (int, np.integer)):
            labels = buildings = np.arange(int(groups))
            scheme = "groups"
        else:
            _, buildings = np.unique(np.asarray([str(g) for g in groups], dtype=str), return_inverse=True)
            labels = buildings = buildings.reshape(-1)
            scheme = "buildings"
            if len(np.unique(labels)) < MIN_BUILDINGS:
                labels, scheme = np.arange(labels.size), "groups"
        return cls._draw(labels.astype(np.int64), num_seeds, num_resamples, scheme, int(rng),
                         buildings.astype(np.int64))

    @classmethod
    def _draw(cls, labels: np.ndarray, num_seeds: int, num_resamples: int, scheme: str, seed: int,
              buildings: np.ndarray) -> Resample:
        g = np.random.default_rng(seed)
        j = max(int(labels.max()) + 1 if labels.size else 1, 1)
        cd = g.multinomial(j, np.full(j, 1.0 / j), size=num_resamples).astype(np.float32)
        s = max(int(num_seeds), 1)
        sw = g.multinomial(s, np.full(s, 1.0 / s), size=num_resamples).astype(np.float32)
        return cls(labels, cd, sw, scheme, seed, buildings)

    @property
    def num_resamples(self) -> int:
        return int(self.cluster_draws.shape[0])

    @property
    def num_clusters(self) -> int:
        return int(self.cluster_draws.shape[1])

    @cached_property
    def _refined(self) -> Resample:
        b = max(self.num_resamples, min(self.num_resamples * REFINE_FACTOR, MAX_DRAW_CELLS // self.num_clusters))
        return Resample._draw(self.clusters, self.seed_weights.shape[1], b, self.scheme,
                              (self.seed * 7919 + 1) % (2 ** 63), self.buildings)

    def refined(self) -> Resample:
        """The same scheme with :data:`REFINE_FACTOR` times the replicates (drawn once, then cached)."""
        return self._refined

    def clusters_in(self, mask: np.ndarray | None = None) -> int:
        """How many clusters hold at least one of the (masked) groups."""
        c = self.clusters if mask is None else self.clusters[mask]
        return int(np.unique(c).size)

    def buildings_in(self, mask: np.ndarray | None = None) -> int:
        """How many buildings hold at least one of the (masked) groups (whatever the scheme)."""
        c = self.buildings if mask is None else self.buildings[mask]
        return int(np.unique(c).size)

    def per_seed(self, values: np.ndarray, mask: np.ndarray | None = None, precise: bool = False) -> np.ndarray:
        """values (S, Q) -> (B, S): each seed's weighted mean over the drawn (masked) groups, per replicate.
        float32 (exact for sums of 0/1 values), float64 with ``precise`` (moments of real values)."""
        v = np.asarray(values, np.float64)
        c = self.clusters
        if mask is not None:
            v, c = v[:, mask], c[mask]
        j = self.num_clusters
        dt = np.float64 if precise else np.float32
        sums = np.stack([np.bincount(c, weights=row, minlength=j) for row in v]).astype(dt)  # (S, J)
        counts = np.bincount(c, minlength=j).astype(dt)                                      # (J,)
        draws = self.cluster_draws.astype(dt, copy=False)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (draws @ sums.T) / (draws @ counts)[:, None]

    def combine(self, per_seed: np.ndarray) -> np.ndarray:
        """(B, S) per-seed replicate statistics -> (B,) with the seeds resampled."""
        s = self.seed_weights
        return (per_seed * s).sum(axis=1) / s.sum(axis=1)

    def mean(self, values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """(S, Q) -> (B,) replicate means over seeds and (masked) groups."""
        return self.combine(self.per_seed(values, mask))

    def tail(self, mask: np.ndarray | None = None, one_sided: bool = False) -> float:
        """The lower percentile (fraction) of the expanded percentile interval for the clusters in ``mask``
        (``one_sided``: of the one-sided (1 - ALPHA) bound)."""
        from scipy.stats import norm

        return float(norm.cdf(-critical_value(self.clusters_in(mask), one_sided)))


def critical_value(clusters: int, one_sided: bool = False) -> float:
    """How many bootstrap standard errors the expanded percentile interval reaches from the estimate with
    ``clusters`` resampled clusters: ``sqrt(J / (J - 1)) * t_{J-1, 1 - ALPHA / 2}`` (``one_sided``: ``t_{J-1,
    1 - ALPHA}``); the normal quantile with fewer than 2 clusters."""
    from scipy.stats import norm, t

    q = 1 - ALPHA if one_sided else 1 - ALPHA / 2
    m = int(clusters)
    if m < 2:
        return float(norm.ppf(q))
    return float(math.sqrt(m / (m - 1)) * t.ppf(q, m - 1))


@dataclass(frozen=True)
class Estimate:
    """A number with its interval.

    value     : mean over seeds of the mean over groups.
    ci95      : (lo, hi), the expanded-percentile bootstrap interval (see the module docstring).
    n         : query groups; ``buildings``: clusters they come from (groups when the scheme is "groups").
    per_seed  : the value of each seed.
    p_value   : gains only: the exact query-level sign-flip p-value (two-sided).
    se        : bootstrap standard error; ``mc_error``: the larger Monte-Carlo error of the two interval ends.
    resamples : replicates behind the interval.
    """

    value: float
    ci95: tuple[float, float]
    n: int
    per_seed: tuple[float, ...]
    p_value: float | None = None
    buildings: int = 0
    se: float = math.nan
    mc_error: float = math.nan
    resamples: int = 0
    p_adjusted: float | None = None

    def excludes_zero(self) -> int:
        """+1 if the interval lies above 0, -1 if below, 0 if it holds 0 or rests on fewer than
        :data:`MIN_GROUPS` groups (not decided)."""
        lo, hi = self.ci95
        if self.n < MIN_GROUPS or not (math.isfinite(lo) and math.isfinite(hi)):
            return 0
        return 1 if lo > 0 else (-1 if hi < 0 else 0)

    def decided(self) -> int:
        """+1 / -1 when the interval excludes 0 on that side and the (adjusted, when set) p-value agrees
        (under :data:`ALPHA`); 0 otherwise. Estimates without a test (recall, slopes) use the interval."""
        side = self.excludes_zero()
        p = self.p_adjusted if self.p_adjusted is not None else self.p_value
        if side and p is not None and not p < ALPHA:
            return 0
        return side

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"mean": _f(self.value), "ci95": [_f(self.ci95[0]), _f(self.ci95[1])], "n": self.n,
                             "buildings": self.buildings, "per_seed": [_f(v) for v in self.per_seed],
                             "se": _f(self.se), "mc_error": _f(self.mc_error), "resamples": self.resamples}
        if self.p_value is not None:
            d["p_value"] = float(self.p_value)
        if self.p_adjusted is not None:
            d["p_adjusted"] = float(self.p_adjusted)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Estimate:
        nan = float("nan")

        def f(v):
            return nan if v is None else float(v)

        lo, hi = (f(v) for v in d["ci95"])
        return cls(f(d["mean"]), (lo, hi), int(d["n"]), tuple(f(v) for v in d.get("per_seed", ())),
                   d.get("p_value"), int(d.get("buildings", 0)), f(d.get("se")), f(d.get("mc_error")),
                   int(d.get("resamples", 0)), d.get("p_adjusted"))


def _f(v: float | None) -> float | None:
    """A point statistic for JSON: None when missing or not finite, else rounded to 6 decimals (p-values
    are never passed through here)."""
    if v is None:
        return None
    v = float(v)
    return None if not math.isfinite(v) else round(v, 6)


def format_p(p: float | None) -> str:
    """``p=0.034``, ``p=2.1e-05``, ``p < 1e-6`` below that; "" without a test."""
    if p is None:
        return ""
    return "p < 1e-6" if p < 1e-6 else f"p={p:.2g}"


def _interval(replicates: np.ndarray, a: float) -> tuple[tuple[float, float], float, float]:
    """(lo, hi), bootstrap SE and the larger Monte-Carlo error of the two ends (batch means)."""
    r = replicates[np.isfinite(replicates)].astype(np.float64)
    if r.size < 2 * MC_BATCHES:
        return (math.nan, math.nan), math.nan, math.nan
    lo, hi = np.quantile(r, [a, 1 - a])
    per = r.size // MC_BATCHES
    batches = np.quantile(r[: per * MC_BATCHES].reshape(MC_BATCHES, per), [a, 1 - a], axis=1)   # (2, 20)
    mc = float(batches.std(axis=1, ddof=1).max() / math.sqrt(MC_BATCHES))
    return (float(lo), float(hi)), float(r.std(ddof=1)), mc


def _bootstrap(stat, rs: Resample, mask: np.ndarray | None, one_sided: bool = False, ref: float = 0.0
               ) -> tuple[tuple[float, float], float, float, int]:
    """Interval of ``stat(rs) -> (B,)``, refined once when an end lies within 3 Monte-Carlo errors of ``ref``
    (the value a decision compares it with: 0, or ``-margin``). ``one_sided``: the two one-sided (1 - ALPHA)
    bounds instead of the two-sided interval."""
    a = rs.tail(mask, one_sided)
    ci, se, mc = _interval(stat(rs), a)
    if math.isfinite(mc) and min(abs(ci[0] - ref), abs(ci[1] - ref)) < REFINE_WITHIN_MC * mc:
        fine = rs.refined()
        ci, se, mc = _interval(stat(fine), a)
        return ci, se, mc, fine.num_resamples
    return ci, se, mc, rs.num_resamples


def _point(values: np.ndarray, mask: np.ndarray | None) -> tuple[float, tuple[float, ...], int]:
    v = np.asarray(values, np.float64)
    if mask is not None:
        v = v[:, mask]
    n = int(v.shape[1])
    if n == 0:
        return math.nan, tuple(math.nan for _ in range(v.shape[0])), 0
    per = v.mean(axis=1)
    return float(per.mean()), tuple(float(x) for x in per), n


def _estimate(values: np.ndarray, rs: Resample, mask: np.ndarray | None, p_value: float | None) -> Estimate:
    value, per, n = _point(values, mask)
    if n == 0:
        return Estimate(math.nan, (math.nan, math.nan), 0, per, None)
    ci, se, mc, b = _bootstrap(lambda r: r.mean(values, mask), rs, mask)
    return Estimate(value, ci, n, per, p_value, rs.buildings_in(mask), se, mc, b)


def recall_estimate(hits: np.ndarray, rs: Resample, mask: np.ndarray | None = None) -> Estimate:
    """hits (S, Q) 0/1 -> recall with its bootstrap interval (over the masked groups)."""
    return _estimate(hits, rs, mask, None)


def gain_estimate(hits: np.ndarray, base: np.ndarray, rs: Resample, mask: np.ndarray | None = None) -> Estimate:
    """Paired gain ``hits - base`` (both (S, Q), the same groups and seeds) with its interval and the exact
    query-level sign-flip p-value."""
    d = np.asarray(hits, np.float64) - np.asarray(base, np.float64)
    dm = d if mask is None else d[:, mask]
    return _estimate(d, rs, mask, sign_flip_p(dm) if dm.shape[1] else None)


def linear_estimate(values: np.ndarray, rs: Resample, mask: np.ndarray | None = None) -> Estimate:
    """The mean of any per-(seed, query) statistic (S, Q), e.g. a claim's ``h_m - h_s / 2 - 1 / 2``, with its
    interval (no test: its null is not a symmetric one)."""
    return _estimate(values, rs, mask, None)


def contrast_estimate(diff: np.ndarray, rs: Resample, first: np.ndarray, second: np.ndarray) -> Estimate:
    """The mean of ``diff`` (S, Q) over the ``first`` groups minus its mean over the ``second`` (disjoint
    masks), e.g. the gain near minus the gain far; both from the same replicate draw. ``n`` counts both."""
    d = np.asarray(diff, np.float64)
    n = int(first.sum() + second.sum())
    if not first.any() or not second.any():
        return Estimate(math.nan, (math.nan, math.nan), n, (), None)
    per = tuple(float(a - b) for a, b in zip(d[:, first].mean(1), d[:, second].mean(1), strict=True))
    both = first | second
    ci, se, mc, b = _bootstrap(lambda r: r.mean(d, first) - r.mean(d, second), rs, both)
    return Estimate(float(np.mean(per)), ci, n, per, None, rs.buildings_in(both), se, mc, b)


def ratio_interval(num: np.ndarray, den: np.ndarray, rs: Resample) -> tuple[float, tuple[float, float]]:
    """mean(num) / mean(den) over seeds and groups (both (S, Q)) with its bootstrap interval, e.g. the
    relative error reduction ``(h_m - h_s) / (1 - h_s)``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        value = float(np.mean(num) / np.mean(den)) if np.mean(den) else math.nan
        ci, _, _ = _interval(rs.mean(num) / rs.mean(den), rs.tail())
    return value, ci


def sign_flip_p(diff: np.ndarray) -> float:
    """Exact two-sided sign-flip p-value of the seed-averaged per-query differences (module docstring).

    diff : (S, Q) per-seed, per-query differences of 0/1 outcomes (values -1, 0, +1).
    """
    tot = np.asarray(diff, np.float64).sum(axis=0)                   # (Q,) S * d_q, integers
    if not np.allclose(tot, np.rint(tot), atol=1e-9):
        raise ValueError("sign_flip_p: expects differences of 0/1 outcomes")
    a = np.abs(np.rint(tot)).astype(np.int64)
    t_obs = abs(int(np.rint(tot).sum()))
    a = a[a > 0]
    if a.size == 0:
        return 1.0
    from scipy.stats import binom

    # U = sum of a_q over the queries whose sign is kept; T = 2 U - sum(a) under the null. The values a_q
    # repeat (they are 1..S), so U is a sum of scaled binomials: an exact convolution.
    pmf = np.ones(1)
    for v, m in zip(*np.unique(a, return_counts=True), strict=True):
        spread = np.zeros(int(v) * int(m) + 1)
        spread[:: int(v)] = binom.pmf(np.arange(m + 1), m, 0.5)
        pmf = np.convolve(pmf, spread)
    t = np.abs(2 * np.arange(pmf.size) - int(a.sum()))
    p = float(pmf[t >= t_obs].sum())
    return float(min(1.0, max(p, P_FLOOR)))


def adjust(p_values: Sequence[float | None], method: str = "holm") -> list[float | None]:
    """Holm (step-down, family-wise) or Benjamini-Hochberg (step-up, false discovery rate) adjusted p-values
    of one family; None entries (no test) stay None and do not count in the family."""
    if method not in ADJUSTMENTS:
        raise ValueError(f"adjust: method {method!r}, expected one of {', '.join(ADJUSTMENTS)}")
    idx = [i for i, p in enumerate(p_values) if p is not None and math.isfinite(p)]
    out: list[float | None] = [None] * len(p_values)
    m = len(idx)
    if m == 0:
        return out
    p = np.array([p_values[i] for i in idx], np.float64)
    order = np.argsort(p, kind="stable")
    ps = p[order]
    if method == "holm":
        adj = np.maximum.accumulate(np.minimum(1.0, (m - np.arange(m)) * ps))
    else:
        adj = np.minimum.accumulate((m * ps / np.arange(1, m + 1))[::-1])[::-1]
        adj = np.minimum(1.0, adj)
    res = np.empty(m)
    res[order] = adj
    for i, v in zip(idx, res, strict=True):
        out[i] = float(max(v, P_FLOOR))
    return out


def slope_estimate(hits: np.ndarray, base: np.ndarray, x: np.ndarray, rs: Resample,
                   mask: np.ndarray | None = None) -> Estimate:
    """Least-squares slope of the per-query gain ``hits - base`` against ``x`` (Q,) (e.g. distance, metres,
    or its logarithm), in gain per unit of x, over all (masked) groups; interval from the same bootstrap."""
    d = np.asarray(hits, np.float64) - np.asarray(base, np.float64)
    x = np.asarray(x, np.float64)
    if mask is None:
        mask = np.ones(x.size, bool)
    xm = x[mask]
    n = int(xm.size)
    if n < 2 or np.ptp(xm) == 0:
        return Estimate(math.nan, (math.nan, math.nan), n, (), None)
    per = tuple(float(np.polyfit(xm, row, 1)[0]) for row in d[:, mask])

    def stat(r: Resample) -> np.ndarray:
        # weighted sums of 1, x, x^2, d and x d over the drawn groups: the slope per replicate and seed
        one = np.ones((1, x.size))
        s1, sx, sxx = (r.per_seed(v, mask, precise=True)[:, 0] for v in (one, x[None], (x * x)[None]))
        sd, sxd = r.per_seed(d, mask, precise=True), r.per_seed(x[None] * d, mask, precise=True)  # (B, S)
        with np.errstate(invalid="ignore", divide="ignore"):
            slopes = (s1[:, None] * sxd - sx[:, None] * sd) / (s1 * sxx - sx * sx)[:, None]
        return r.combine(slopes)

    ci, se, mc, b = _bootstrap(stat, rs, mask)
    return Estimate(float(np.mean(per)), ci, n, per, None, rs.buildings_in(mask), se, mc, b)


def detectable_gain(e: Estimate, clusters: int | None = None, family: int = 1) -> float:
    """The gain the study's decision rule detects with :data:`POWER` at this estimate's standard error:
    ``(c + z_0.8) * SE``, ``c`` = :func:`critical_value` of the ``clusters`` its interval resampled (default
    ``e.buildings``), at least ``z_{1 - ALPHA / (2 family)}`` for a cell of a Holm family of ``family`` cells
    (module docstring)."""
    from scipy.stats import norm

    if not math.isfinite(e.se):
        return math.nan
    c = critical_value(e.buildings if clusters is None else clusters)
    if family > 1:
        c = max(c, float(norm.ppf(1 - ALPHA / (2 * family))))
    return float((c + norm.ppf(POWER)) * e.se)


@dataclass(frozen=True)
class NonInferiority:
    """A non-inferiority test of a paired gain (module docstring).

    estimate : the paired gain ``method - baseline`` (recall fraction) with its two-sided interval and test.
    margin   : delta > 0, recall fraction (0.01 = one point): non-inferior means the gain is above -delta.
    lower    : one-sided (1 - ALPHA) lower bound of the gain (expanded percentile, building level).
    upper    : one-sided (1 - ALPHA) upper bound.
    clusters : clusters the bounds resampled (buildings, or groups under scheme "groups").
    mc_error : the larger Monte-Carlo error of the two bounds; ``resamples``: replicates behind them.
    """

    estimate: Estimate
    margin: float
    lower: float
    upper: float
    clusters: int
    mc_error: float = math.nan
    resamples: int = 0

    def decided(self) -> int:
        """+1 non-inferior (lower bound above -margin), -1 inferior (upper bound below -margin), 0 not
        decided (or fewer than :data:`MIN_GROUPS` groups)."""
        if self.estimate.n < MIN_GROUPS or not (math.isfinite(self.lower) and math.isfinite(self.upper)):
            return 0
        return 1 if self.lower > -self.margin else (-1 if self.upper < -self.margin else 0)

    def detectable_margin(self) -> float:
        """The smallest margin this test shows with :data:`POWER` when the true difference is 0:
        ``(c_one_sided + z_0.8) * SE``."""
        from scipy.stats import norm

        se = self.estimate.se
        return float((critical_value(self.clusters, True) + norm.ppf(POWER)) * se) if math.isfinite(se) else math.nan

    def to_dict(self) -> dict[str, Any]:
        return {"gain": self.estimate.to_dict(), "margin": _f(self.margin),
                "lower_one_sided": _f(self.lower), "upper_one_sided": _f(self.upper),
                "level_one_sided": 1 - ALPHA, "clusters": self.clusters, "mc_error": _f(self.mc_error),
                "resamples": self.resamples, "decided": self.decided(),
                "detectable_margin": _f(self.detectable_margin())}


def noninferiority(hits: np.ndarray, base: np.ndarray, rs: Resample, margin: float,
                   mask: np.ndarray | None = None) -> NonInferiority:
    """Is ``hits`` (S, Q) 0/1 non-inferior to ``base`` (S, Q), the same groups and seeds, with ``margin``
    (recall fraction > 0), over the (masked) groups? The decision: the one-sided (1 - ALPHA) lower bound of
    the paired gain from the hierarchical bootstrap lies above ``-margin``."""
    if not 0 < margin < 1:
        raise ValueError(f"noninferiority: margin is a recall fraction in (0, 1), got {margin}")
    d = np.asarray(hits, np.float64) - np.asarray(base, np.float64)
    e = gain_estimate(hits, base, rs, mask)
    if e.n == 0:
        return NonInferiority(e, float(margin), math.nan, math.nan, 0)
    (lo, hi), _, mc, b = _bootstrap(lambda r: r.mean(d, mask), rs, mask, one_sided=True, ref=-float(margin))
    return NonInferiority(e, float(margin), lo, hi, rs.clusters_in(mask), mc, b)


def noninferiority_verdict(t: NonInferiority | None, trained_to_plateau: bool = True) -> str | None:
    """The verdict of a claim of absence: "reproduced" when non-inferior; "contradicted" (models trained to
    a plateau) or "not reproduced at this budget" when decidedly inferior; else "not decided at this size"."""
    if t is None or not math.isfinite(t.estimate.value):
        return None
    side = t.decided()
    if side == 0:
        return "not decided at this size"
    if side == 1:
        return "reproduced"
    return "contradicted" if trained_to_plateau else "not reproduced at this budget"


def verdict(e: Estimate | None, direction: int, trained_to_plateau: bool = True) -> str | None:
    """The rule every claim applies: "reproduced" when the interval excludes 0 in the claimed direction
    (+1 gain, -1 loss); the other way, "contradicted" for models trained to a plateau and "not reproduced at
    this budget" otherwise; else (or with fewer than :data:`MIN_GROUPS` groups) "not decided at this size"
    (None: no data)."""
    if e is None or not math.isfinite(e.value):
        return None
    side = e.excludes_zero()
    if side == 0:
        return "not decided at this size"
    if side == direction:
        return "reproduced"
    return "contradicted" if trained_to_plateau else "not reproduced at this budget"


__all__ = ["ADJUSTMENTS", "ALPHA", "LEVEL", "MIN_BUILDINGS", "MIN_GROUPS", "NUM_RESAMPLES", "P_FLOOR", "POWER",
           "Estimate", "NonInferiority", "Resample", "adjust", "contrast_estimate", "critical_value",
           "detectable_gain", "format_p", "gain_estimate", "linear_estimate", "noninferiority",
           "noninferiority_verdict", "ratio_interval", "recall_estimate", "sign_flip_p", "slope_estimate",
           "verdict"]
