"""Every number of the study, from the per-query files alone: ``results.json``.

:func:`build_results` turns a :class:`~covpr.study.per_query.Study` (the files of one or more seeds) into the
results document. Every recall and gain is an :class:`~covpr.evaluation.stats.Estimate`: the mean over seeds,
a ``ci95`` from the hierarchical bootstrap (buildings, seeds; see :mod:`covpr.evaluation.stats`), ``n``
groups and ``buildings``; gains add the exact query-level sign-flip ``p_value``, and cells of a declared
family (bins x K of one series) add ``p_adjusted`` (Holm or Benjamini-Hochberg) and ``decided`` (+1 / -1 /
0: the adjusted test and the interval agree). The claims are the preset's declared endpoints
(:class:`~covpr.study.preset.Endpoint`), each with its verdict, the rule it applied and the regime it was
measured in. A single run, ``covpr bench merge`` and ``covpr bench rebuild`` all go through this code.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..evaluation.stats import (
    ALPHA,
    MIN_BUILDINGS,
    NUM_RESAMPLES,
    POWER,
    Estimate,
    Resample,
    adjust,
    contrast_estimate,
    detectable_gain,
    format_p,
    gain_estimate,
    linear_estimate,
    noninferiority,
    noninferiority_verdict,
    ratio_interval,
    recall_estimate,
    slope_estimate,
    verdict,
)
from .estimates import clean, est, overlap_bin
from .gates import fusion_targets, gated_results
from .layout import CURVE_TRAINED
from .per_query import Study
from .preset import DEFAULT_ENDPOINTS, HEADLINE_MODEL, Endpoint

NEAR_WALL_M = 1.0
"""An ego view whose median depth is under this faces a near wall (an uninformative view)."""
BOOTSTRAP_SEED = 20241
"""Root seed of every bootstrap draw (each dataset derives its own from it and its name)."""
EQUAL_TRAINING = "none-ft"
"""The control trained as long as the fusion models, without fusion: gains are quoted against it too."""


@dataclass(frozen=True)
class Regime:
    """What the models of a study were: initialisation, image size, the single-agent model's optimizer steps
    (mean over seeds; None when the runs predate their recording), whether every run stopped on a plateau
    of its validation recall, the single-agent model's steps of each seed (``steps_per_seed``, in seed
    order; empty when not recorded) and the optimizer steps that made its initial weights
    (``pretraining_steps``: the shipped backbone's pretraining; None when not recorded, 0 from random)."""

    weights: str
    image_size: int
    steps: float | None
    plateau: bool
    steps_per_seed: tuple[int, ...] = ()
    pretraining_steps: int | None = None

    def describe(self, single_r1: float | None) -> str:
        if self.steps_per_seed and not any(self.steps_per_seed):
            steps = "no optimizer steps in the study (single-agent: the initial weights as they are)"
        elif self.steps_per_seed:
            each = ", ".join(f"{s:,}" for s in self.steps_per_seed)
            steps = f"{each} optimizer steps per seed (single-agent)"
        elif self.steps is None:
            steps = "optimizer steps not recorded (single-agent)"
        else:
            steps = f"{self.steps:.0f} optimizer steps (single-agent, mean over seeds)"
        if self.weights != "none":
            steps += (", after pretraining steps not recorded here" if self.pretraining_steps is None else
                      f", after {self.pretraining_steps:,} optimizer steps of pretraining")
        init = "random initialisation" if self.weights == "none" else f"{self.weights} weights"
        r1 = "" if single_r1 is None else f", single-agent R@1 {single_r1:.3f}"
        trained = "trained to a plateau" if self.plateau else "not trained to a plateau"
        return f"{init}, {self.image_size} px, {steps}, {trained}{r1}"


def resample_for(study: Study, dataset: str, num_resamples: int = NUM_RESAMPLES,
                 seed: int = BOOTSTRAP_SEED) -> Resample:
    """The bootstrap draw of one dataset (its buildings as clusters), seeded from ``seed`` and its name."""
    s = int.from_bytes(hashlib.sha256(f"{seed}:{dataset}".encode()).digest()[:8], "little") % (2 ** 63)
    return Resample.draw(len(study.seeds), study.buildings(dataset), num_resamples, rng=s)


@dataclass(frozen=True)
class Series:
    """One curve of a table: ``label`` shown, evaluated ``method`` of the ``trained`` model."""

    label: str
    trained: str
    method: str


BASE = Series("single", "none", "single")


def headline_series(study: Study, dataset: str, methods: Sequence[str]) -> list[Series]:
    """Each method with the model trained for it (:data:`HEADLINE_MODEL`). A method whose model the study
    did not train at all is shown with the single-agent model (fusion at query time only); one whose model
    was trained but not evaluated on ``dataset`` is left out rather than shown with another model."""
    trained = {t for series in study.hits.values() for (t, _) in series}
    out = []
    for m in methods:
        t = HEADLINE_MODEL.get(m, "none")
        if t not in trained:
            t = "none"
        if study.has(dataset, t, m):
            out.append(Series(m, t, m))
    return out


QUERY_TIME = ("collab", "avg", "reorder", "srf")
"""The methods every control and sweep table shows on the table's own model (query time): the
collaborator's descriptor alone, averaging, re-ordering and SRF, so a fusion rule is read against what the
same descriptors give without it."""
QUERY_TIME_LABEL = {"collab": "collaborator alone"}


def with_query_time(study: Study, dataset: str, series: Sequence[Series], trained: str = "none",
                    suffix: str = " (query time)") -> list[Series]:
    """``series`` plus each of :data:`QUERY_TIME` evaluated on the ``trained`` model at query time, unless
    that (model, method) is already shown; labelled ``<method> (query time)`` (the collaborator alone:
    ``collaborator alone``)."""
    out = list(series)
    have = {(s.trained, s.method) for s in out}
    for m in QUERY_TIME:
        if (trained, m) in have or not study.has(dataset, trained, m):
            continue
        label = QUERY_TIME_LABEL.get(m, m)
        label = label if m in QUERY_TIME_LABEL and trained == "none" else label + suffix
        out.append(Series(label, trained, m))
    return out


def grouped(study: Study, rs: Resample, dataset: str, values: np.ndarray, series: Sequence[Series],
            baseline: Series, order: Sequence[Any] | None = None, ks: Sequence[int] | None = None,
            adjustment: str = "holm") -> dict[str, Any]:
    """Recall and gain (vs ``baseline``) per value of ``values`` ((Q,) group labels, None = left out). The
    gain cells of one series (values x K) are one family: their p-values are adjusted together."""
    ks = tuple(ks or study.ks)
    present = [v for v in values if v is not None]
    vals = list(order) if order is not None else sorted(set(present), key=lambda v: (str(type(v)), v))
    masks = [np.array([v is not None and v == x for v in values]) for x in vals]
    out: dict[str, Any] = {"values": [clean(v) for v in vals], "n": [int(m.sum()) for m in masks],
                           "buildings": [rs.buildings_in(m) for m in masks], "baseline": baseline.label,
                           "trained": {s.label: s.trained for s in [baseline, *series]}, "recall": {}, "gain": {},
                           "family": {"size": len(vals) * len(ks), "adjustment": adjustment,
                                      "cells": "values x K of one series"}}
    for s in [baseline, *[x for x in series if x != baseline]]:
        out["recall"][s.label] = {f"@{k}": [est(recall_estimate(study.get(dataset, s.trained, s.method, k), rs, m))
                                            for m in masks] for k in ks}
        if s != baseline:
            cells = {k: [gain_estimate(study.get(dataset, s.trained, s.method, k),
                                       study.get(dataset, baseline.trained, baseline.method, k), rs, m)
                         for m in masks] for k in ks}
            out["gain"][s.label] = {f"@{k}": [est(e) for e in es] for k, es in _adjusted(cells, adjustment).items()}
    return out


def _adjusted(cells: Mapping[Any, Sequence[Estimate]], adjustment: str) -> dict[Any, list[Estimate]]:
    """The estimates of one family with their adjusted p-values."""
    flat = [(key, i, e) for key, es in cells.items() for i, e in enumerate(es)]
    adj = adjust([e.p_value for _, _, e in flat], adjustment)
    out: dict[Any, list[Estimate]] = {key: list(es) for key, es in cells.items()}
    for (key, i, e), p in zip(flat, adj, strict=True):
        out[key][i] = replace(e, p_adjusted=p)
    return out


def _frac(values: np.ndarray, fn: Callable[[Any], bool]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.mean([fn(v) for v in known])) if known else None


def _distance(study: Study, d: str) -> np.ndarray:
    """(Q,) float distance of each group (its bin where the dataset labels bins), nan when unknown."""
    return np.array([np.nan if (b if b is not None else m) is None else float(b if b is not None else m)
                     for b, m in zip(study.column(d, "distance_bin_m"), study.column(d, "distance_m"), strict=True)])


def build_results(study: Study, methods: Sequence[str], num_resamples: int = NUM_RESAMPLES, *,
                  adjustment: str = "holm", endpoints: Sequence[Endpoint] = DEFAULT_ENDPOINTS,
                  regime: Regime | None = None, bootstrap_seed: int = BOOTSTRAP_SEED) -> dict[str, Any]:
    """Every analysis of the report from the per-query files (see the module docstring)."""
    ks = study.ks
    k1 = ks[0]
    base = BASE
    rss = {d: resample_for(study, d, num_resamples, bootstrap_seed) for d in study.groups}
    doc: dict[str, Any] = {"seeds": list(study.seeds), "ks": list(ks), "statistics": {
        "interval": "95% expanded-percentile bootstrap, paired and hierarchical: each replicate draws the "
                    "buildings with replacement (keeping each drawn building's groups) and the training seeds "
                    "with replacement, one draw shared by every method; datasets with fewer than "
                    f"{MIN_BUILDINGS} buildings resample their groups as if independent (scheme 'groups')",
        "resamples": num_resamples, "bootstrap_seed": bootstrap_seed,
        "test": "exact two-sided sign-flip test of the seed-averaged per-query difference (the query is the "
                "unit the seeds share)",
        "multiplicity": {"holm": "Holm (family-wise error)", "bh": "Benjamini-Hochberg (false discovery rate)"}[
            adjustment],
        "decided": f"a cell is decided when its (adjusted) p-value is under {ALPHA} and its interval excludes 0 "
                   "on the same side",
        "detectable": f"gain detectable with {POWER:.0%} power by the rule applied (the 95% expanded interval "
                      "excludes 0): (c + z_0.8) x bootstrap SE, c = sqrt(J / (J - 1)) t_{J-1, 0.975} for J "
                      "resampled buildings (2.30 for J = 12)",
        "noninferiority": "a claim of absence is a non-inferiority test: the one-sided 95% building-level lower "
                          "bound of the paired gain above -margin (margin 1 point unless declared otherwise), "
                          "pooled over the bins it covers; Holm per bin stays for 'is there any loss'",
        "verdict": "reproduced when the endpoint's interval excludes 0 in the claimed direction; the other way, "
                   "contradicted for models trained to a plateau, not reproduced at this budget otherwise; "
                   "else not decided at this size"}}
    doc["datasets"] = {}
    for d in study.groups:
        if not study.has(d, "none", "single"):
            continue
        rs = rss[d]
        hs = headline_series(study, d, methods)
        fused = next((s for s in hs if s.label == "srf"), next((s for s in hs if s.label != "single"), None))
        depth = study.column(d, "ego_view_depth_m")
        info = {"n": len(study.groups[d]), "buildings": rs.buildings_in(), "seeds": len(study.seeds),
                "scheme": rs.scheme,
                "single_recall": {f"@{k}": est(recall_estimate(study.get(d, "none", "single", k), rs)) for k in ks},
                "near_wall_frac": _frac(depth, lambda v: v < NEAR_WALL_M),
                "mean_overlap": _frac(study.column(d, "overlap"), float),
                "same_room_frac": _frac(study.column(d, "same_room"), bool),
                "ego_sees_frac": _frac(study.column(d, "ego_sees"), bool),
                "occluder_frac": _frac(study.column(d, "occluder"), bool),
                "light_changed_frac": _frac(study.column(d, "light_changed"), bool),
                "moved_frac": _frac(study.column(d, "moved"), bool)}
        if fused is not None:
            info["detectable_gain"] = {"method": fused.label, "power": POWER, **{
                f"@{k}": _f(detectable_gain(gain_estimate(study.get(d, fused.trained, fused.method, k),
                                                          study.get(d, "none", "single", k), rs), rs.clusters_in()))
                for k in ks}}
        doc["datasets"][d] = info

    main = "gibson_like"
    if main in doc["datasets"]:
        rs = rss[main]
        hs = headline_series(study, main, methods)
        doc["methods"] = {}
        for s in hs:
            r: dict[str, Any] = {"trained_with": s.trained}
            for k in ks:
                h = study.get(main, s.trained, s.method, k)
                r[f"recall@{k}"] = est(recall_estimate(h, rs))
                if s.label != "single":
                    r[f"gain@{k}"] = est(gain_estimate(h, study.get(main, "none", "single", k), rs))
                    if study.has(main, s.trained, "single"):
                        r[f"gain_vs_same_model_alone@{k}"] = est(
                            gain_estimate(h, study.get(main, s.trained, "single", k), rs))
                    if study.has(main, EQUAL_TRAINING, "single") and s.trained != "none":
                        r[f"gain_vs_equal_training@{k}"] = est(
                            gain_estimate(h, study.get(main, EQUAL_TRAINING, "single", k), rs))
            doc["methods"][s.label] = r
        doc["cross_evaluation"] = {}
        trained = sorted({t for (t, m) in study.hits[main] if "|" not in m and "@" not in m},
                         key=lambda t: (t != "none", t))
        for t in trained:
            doc["cross_evaluation"][t] = {m: {f"recall@{k}": est(recall_estimate(study.get(main, t, m, k), rs))
                                              for k in ks}
                                          for m in methods if study.has(main, t, m)}
        doc["conditions"] = _conditions(study, rs, main, hs, base, adjustment)
        doc["explain"] = {"gibson_like": _explain(study, rs, main, hs, base, adjustment=adjustment)}
        doc["compression"] = _compression(study, rs, main, methods, base, adjustment)
        doc["gem"] = _gem(study, rs, main)
    doc["controls"] = _controls(study, rss, methods, adjustment)
    if "sweep" in doc["datasets"]:
        doc["distance_sweep"] = _sweep(study, rss["sweep"], methods, base, adjustment)
        doc["explain"] = {**doc.get("explain", {}),
                          "sweep": _explain(study, rss["sweep"], "sweep", headline_series(study, "sweep", methods),
                                            base, visibility=True, adjustment=adjustment)}
    if "heading" in doc["datasets"]:
        hs = headline_series(study, "heading", methods)
        doc["heading"] = grouped(study, rss["heading"], "heading", study.column("heading", "heading_bin_deg"), hs,
                                 base, ks=(k1,), adjustment=adjustment)
    if "team" in doc["datasets"]:
        doc["team_size"] = _team(study, rss["team"], methods, base, adjustment)
    gated = gated_results(study, rss, methods, adjustment, {t: doc.get(t) for t in ("distance_sweep", "heading",
                                                                                     "team_size")})
    if gated:
        doc["gated"] = gated
    targets = fusion_targets(study, rss)
    if targets:
        doc["fusion_targets"] = targets
    why = {d: _why(study, rss[d], d, adjustment) for d in ("gibson_like", "sweep") if d in doc["datasets"]}
    why = {d: w for d, w in why.items() if w}
    if why:
        doc["why"] = why
    curve = _quality_curve(study, rss, adjustment)
    if curve:
        doc["quality_curve"] = curve
    if "control" in doc["datasets"]:
        col = study.column("control", "ego_degraded")
        doc["positive_control"] = grouped(study, rss["control"], "control", col, with_query_time(
            study, "control", headline_series(study, "control", methods)), base,
            order=[v for v in (False, True) if v in set(col)], ks=(k1,), adjustment=adjustment)
    single_r1 = doc["datasets"].get(main, {}).get("single_recall", {}).get(f"@{k1}", {}).get("mean")
    doc["regime"] = None if regime is None else {
        "weights": regime.weights, "image_size": regime.image_size, "optimizer_steps": regime.steps,
        "optimizer_steps_per_seed": list(regime.steps_per_seed), "pretraining_steps": regime.pretraining_steps,
        "plateau": regime.plateau, "text": regime.describe(single_r1)}
    doc["claims"] = paper_claims(study, rss, endpoints, regime, single_r1)
    doc["statistics"]["largest_mc_error"] = _f(max((v for v in _walk(doc, "mc_error") if v is not None),
                                                   default=math.nan))
    doc["statistics"]["largest_mc_error_of_an_endpoint"] = _f(max(
        (c["estimate"]["mc_error"] for c in doc["claims"] if c["estimate"].get("mc_error") is not None),
        default=math.nan))
    doc["statistics"]["largest_resamples"] = max(_walk(doc, "resamples"), default=num_resamples)
    return doc


def _walk(node: Any, key: str) -> Iterator[Any]:
    """Every value stored under ``key`` anywhere in a results document."""
    if isinstance(node, Mapping):
        for k, v in node.items():
            if k == key:
                yield v
            else:
                yield from _walk(v, key)
    elif isinstance(node, list):
        for v in node:
            yield from _walk(v, key)


def _resolve(study: Study, dataset: str, series: tuple[str, str]) -> tuple[str, str] | None:
    """(trained, method) as evaluated: a headline model the study lacks falls back to ``none``."""
    t, m = series
    if not study.has(dataset, t, m) and study.has(dataset, "none", m):
        t = "none"
    return (t, m) if study.has(dataset, t, m) else None


def paper_claims(study: Study, rss: Mapping[str, Resample], endpoints: Sequence[Endpoint], regime: Regime | None,
                 single_r1: float | None) -> list[dict[str, Any]]:
    """Each declared endpoint decided by its interval (:func:`~covpr.evaluation.stats.verdict`), with the
    rule, the regime and, when not decided, the gain detectable with 80% power."""
    out: list[dict[str, Any]] = []
    plateau = regime.plateau if regime is not None else False
    where = regime.describe(single_r1) if regime is not None else "regime not recorded"
    for ep in endpoints:
        d = ep.dataset
        if d not in study.groups:
            continue
        sm, sb = _resolve(study, d, ep.series("method")), _resolve(study, d, ep.series("baseline"))
        if sm is None or sb is None or ep.k not in study.ks:
            continue
        rs = rss[d]
        hm, hb = study.get(d, *sm, ep.k), study.get(d, *sb, ep.k)
        secondary: dict[str, Any] = {}
        extra: dict[str, Any] = {}
        rule = "reproduced when the 95% interval excludes 0 in the claimed direction"
        clusters = rs.clusters_in()
        if ep.statistic == "error_reduction":
            t = ep.threshold
            e = linear_estimate(hm - (1 - t) * hb - t, rs)
            red, ci = ratio_interval(hm - hb, 1.0 - hb, rs)
            measured = (f"error@{ep.k} reduction {100 * red:+.0f}% [{100 * ci[0]:+.0f}%, {100 * ci[1]:+.0f}%] "
                        f"(claimed: more than {100 * t:.0f}%)")
            how = f"statistic: mean of h_{sm[1]} - {1 - t:g} h_{sb[1]} - {t:g}, > 0 exactly when the reduction exceeds {t:.0%}"
            power_of = gain_estimate(hm, hb, rs)
        elif ep.statistic == "gain":
            g = gain_estimate(hm, hb, rs)
            e = replace(g, value=g.value - ep.threshold, ci95=(g.ci95[0] - ep.threshold, g.ci95[1] - ep.threshold))
            measured = f"R@{ep.k}: {sm[1]} - {sb[1]} {_fmt_gain(g)}"
            how = f"statistic: paired {sm[1]} - {sb[1]}" + (f" - {ep.threshold:g}" if ep.threshold else "")
            power_of = g
        elif ep.statistic == "noninferiority":
            x = _distance(study, d)
            mask = None if ep.far_m <= 0 else x >= ep.far_m
            ni = noninferiority(hm, hb, rs, ep.threshold, mask)
            e = ni.estimate
            pooled = "every group" if mask is None else f"the groups at >= {ep.far_m:g} m, pooled over their bins"
            measured = (f"R@{ep.k}: {sm[1]} - {sb[1]} {_fmt_gain(e)} over {pooled}; one-sided 95% lower bound "
                        f"{ni.lower:+.3f} against the margin -{ep.threshold:g}")
            how = (f"statistic: paired {sm[1]} - {sb[1]} over {pooled}, non-inferiority with margin "
                   f"{ep.threshold:g} ({100 * ep.threshold:g} points)")
            rule = ("reproduced (non-inferior) when the one-sided 95% building-level lower bound of the gain lies "
                    "above -margin; contradicted (or not reproduced at this budget) when the one-sided upper bound "
                    "lies below -margin")
            extra = {"noninferiority": ni.to_dict()}
            power_of = None
        else:
            x = _distance(study, d)
            diff = hm - hb
            near, far = x <= ep.near_m, x >= ep.far_m
            e = contrast_estimate(diff, rs, near, far)
            clusters = rs.clusters_in(near | far)
            ok = np.isfinite(x)
            lin = slope_estimate(hm, hb, x, rs, ok)
            logd = slope_estimate(hm, hb, np.log(np.where(ok, np.maximum(x, 1e-3), np.nan)), rs, ok)
            far_gain = gain_estimate(hm, hb, rs, far)
            secondary = {"linear_slope_per_m": est(lin), "slope_per_log_m": est(logd), "gain_far": est(far_gain)}
            shrinks = verdict(e, ep.direction, plateau)
            positive = verdict(far_gain, 1, plateau)
            extra = {"halves": {"shrinks": shrinks, "stays_positive_far": positive}}
            measured = (f"R@{ep.k} gain ({sm[1]} - {sb[1]}) at <= {ep.near_m:g} m minus at >= {ep.far_m:g} m: "
                        f"{e.value:+.3f} [{e.ci95[0]:+.3f}, {e.ci95[1]:+.3f}] ({int(near.sum())} and "
                        f"{int(far.sum())} groups); secondary: linear slope {100 * lin.value:+.2f} points/m "
                        f"[{100 * lin.ci95[0]:+.2f}, {100 * lin.ci95[1]:+.2f}]; gain at >= {ep.far_m:g} m "
                        f"{_fmt_gain(far_gain)}")
            how = f"statistic: gain(<= {ep.near_m:g} m) - gain(>= {ep.far_m:g} m), > 0 when the gain shrinks"
            power_of = e
        v = noninferiority_verdict(ni, plateau) if ep.statistic == "noninferiority" else verdict(e, ep.direction,
                                                                                                 plateau)
        rec = {"name": ep.name, "claim": ep.claim, "endpoint": {"dataset": d, "k": ep.k, "statistic": ep.statistic,
                                                               "method": "/".join(sm), "baseline": "/".join(sb),
                                                               "threshold": ep.threshold,
                                                               "direction": ep.direction},
               "measured": measured, "estimate": est(e), "direction": ep.direction, "verdict": v, "how": how,
               "rule": rule, "regime": where, "groups": e.n, "buildings": e.buildings, "seeds": len(study.seeds),
               **extra}
        if v == "not decided at this size":
            if power_of is None:
                rec["detectable_margin"] = _f(ni.detectable_margin())
                rec["measured"] += (f"; the smallest margin shown with {POWER:.0%} power at a true difference of 0: "
                                    f"{100 * ni.detectable_margin():.1f} points")
            else:
                rec["detectable"] = _f(detectable_gain(power_of, clusters))
        if rs.scheme == "groups":
            rec["caveat"] = (f"{rs.buildings_in()} buildings: groups resampled as if independent, so the "
                             "between-building variance is not in the interval")
        if secondary:
            rec["secondary"] = secondary
        out.append(rec)
    return out


def _fmt_gain(e: Estimate) -> str:
    p = format_p(e.p_value)
    return f"{e.value:+.3f} [{e.ci95[0]:+.3f}, {e.ci95[1]:+.3f}]" + (f", {p}" if p else "")


def _f(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 6)


def _controls(study: Study, rss: Mapping[str, Resample], methods: Sequence[str], adjustment: str) -> dict[str, Any]:
    """The equal-training control on every dataset where it was evaluated (fusion gains quoted against it,
    per bin where the dataset has bins), and the training-distance control on the sweep."""
    out: dict[str, Any] = {}
    eq = Series("single (equal training)", EQUAL_TRAINING, "single")
    per: dict[str, Any] = {}
    for d in study.groups:
        if not (study.has(d, EQUAL_TRAINING, "single") and study.has(d, "none", "single")):
            continue
        rs = rss[d]
        hs = [s for s in headline_series(study, d, methods) if s.trained not in ("none",)]
        r: dict[str, Any] = {}
        for k in study.ks:
            b = study.get(d, eq.trained, eq.method, k)
            r[f"recall@{k}"] = est(recall_estimate(b, rs))
            r[f"extra_training_gain@{k}"] = est(gain_estimate(b, study.get(d, "none", "single", k), rs))
            r[f"gain@{k}"] = {s.label: est(gain_estimate(study.get(d, s.trained, s.method, k), b, rs)) for s in hs}
        col = {"sweep": "distance_bin_m", "heading": "heading_bin_deg"}.get(d)
        if col and hs:
            r["per_bin"] = grouped(study, rs, d, study.column(d, col),
                                   with_query_time(study, d, hs, EQUAL_TRAINING, " (query time, equal training)"),
                                   eq, ks=(study.ks[0],), adjustment=adjustment)
        per[d] = r
    if per:
        out["equal_training"] = {"baseline": "single-agent model trained for as many epochs as the fusion models "
                                             "(single-agent schedule continued, no fusion)", "datasets": per}
    if "sweep" in study.groups and study.has("sweep", "srf-far", "srf") and study.has("sweep", "srf", "srf"):
        d = "sweep"
        rs = rss[d]
        x = _distance(study, d)
        ok = np.isfinite(x)
        k = study.ks[0]
        base = study.get(d, "none", "single", k)
        near, far = study.get(d, "srf", "srf", k), study.get(d, "srf-far", "srf", k)
        out["training_distance"] = {
            "what": "SRF trained with collaborators 0.5 to 8 m away (srf-far) against SRF trained at up to 1 m "
                    "(srf), both evaluated on the sweep",
            f"slope@{k}": {"srf": est(slope_estimate(near, base, x, rs, ok)),
                           "srf-far": est(slope_estimate(far, base, x, rs, ok)),
                           "difference": est(slope_estimate(far, near, x, rs, ok))},
            f"gain_far_minus_near@{k}": est(gain_estimate(far, near, rs, ok)),
            "per_bin": grouped(study, rs, d, study.column(d, "distance_bin_m"),
                               [Series("srf", "srf", "srf"), Series("srf-far", "srf-far", "srf")],
                               BASE, ks=(k,), adjustment=adjustment)}
        if study.has("gibson_like", "srf-far", "srf"):
            out["training_distance"][f"gibson_like_recall@{k}"] = est(
                recall_estimate(study.get("gibson_like", "srf-far", "srf", k), rss["gibson_like"]))
    return out


def _conditions(study: Study, rs: Resample, d: str, hs: Sequence[Series], base: Series,
                adjustment: str) -> dict[str, Any]:
    out = {}
    for name in ("occluder", "light_changed", "moved"):
        col = study.column(d, name)
        if len({v for v in col if v is not None}) == 2:
            out[name] = grouped(study, rs, d, col, hs, base, order=(False, True), ks=(study.ks[0],), adjustment=adjustment)
    depth = study.column(d, "ego_view_depth_m")
    if any(v is not None for v in depth):
        near = np.array([None if v is None else bool(v < NEAR_WALL_M) for v in depth], dtype=object)
        out["near_wall"] = grouped(study, rs, d, near, hs, base, order=(False, True), ks=(study.ks[0],), adjustment=adjustment)
    return out


def _explain(study: Study, rs: Resample, d: str, hs: Sequence[Series], base: Series,
             visibility: bool = False, adjustment: str = "holm") -> dict[str, Any]:
    k = (study.ks[0],)
    fused = [s for s in hs if s.label in ("avg", "srf", "srf-learned")]
    out = {"overlap": grouped(study, rs, d, np.array([overlap_bin(v) for v in study.column(d, "overlap")],
                                                     dtype=object), fused, base, ks=k, adjustment=adjustment)}
    room = study.column(d, "same_room")
    if len({v for v in room if v is not None}) == 2:
        out["same_room"] = grouped(study, rs, d, room, fused, base, order=(True, False), ks=k, adjustment=adjustment)
    if visibility:
        vis = study.column(d, "ego_sees")
        if len({v for v in vis if v is not None}) == 2:
            out["ego_sees_collaborator"] = grouped(study, rs, d, vis, fused, base, order=(True, False), ks=k, adjustment=adjustment)
            x = np.array([np.nan if v is None else float(v) for v in study.column(d, "distance_bin_m")])
            out["slope_by_visibility"] = {}
            for flag in (True, False):
                m = np.array([v is flag or v == flag for v in vis]) & np.isfinite(x)
                out["slope_by_visibility"][str(flag).lower()] = {
                    s.label: est(slope_estimate(study.get(d, s.trained, s.method, k[0]),
                                                 study.get(d, base.trained, base.method, k[0]), x, rs, m))
                    for s in fused}
    return out


def _why(study: Study, rs: Resample, d: str, adjustment: str) -> dict[str, Any] | None:
    """Why fusion helps or not on one dataset: recall of the first collaborator's descriptor alone (judged at
    the ego's pose) against single, and the mean similarity c1 = Y0 . Y1 that SRF weighs it by, per overlap
    bin and per distance bin, with intervals."""
    if not study.has(d, "none", "collab"):
        return None
    k = study.ks[0]
    collab = Series("collaborator alone", "none", "collab")
    out: dict[str, Any] = {}
    c1 = (study.values.get(d) or {}).get(("none", "c1"))
    for by, col in (("overlap", np.array([overlap_bin(v) for v in study.column(d, "overlap")], dtype=object)),
                    ("distance", study.column(d, "distance_bin_m") if any(
                        v is not None for v in study.column(d, "distance_bin_m")) else None)):
        if col is None:
            continue
        g = grouped(study, rs, d, col, [collab], BASE, ks=(k,), adjustment=adjustment)
        if c1 is not None:
            g["similarity_c1"] = [est(recall_estimate(np.nan_to_num(c1), rs, np.array(
                [v is not None and v == x for v in col]) & np.isfinite(c1).all(axis=0))) for x in g["values"]]
        out[by] = g
    if c1 is not None:
        ok = np.isfinite(c1).all(axis=0)
        out["similarity_c1"] = est(recall_estimate(np.nan_to_num(c1), rs, ok))
    return out


def _quality_curve(study: Study, rss: Mapping[str, Resample], adjustment: str) -> dict[str, Any]:
    """Per dataset: for every epoch checkpoint of the single-agent model (trained ``none@e<epoch>``), its
    single-agent R@1 and each query-time method's gain over it, with intervals; each method's cells over
    the epochs are one family."""
    out: dict[str, Any] = {}
    k = study.ks[0]
    for d in study.groups:
        epochs = sorted({int(t[len(CURVE_TRAINED):]) for (t, m) in study.hits.get(d, {}) if t.startswith(CURVE_TRAINED)})
        if not epochs:
            continue
        rs = rss[d]
        labels = [f"{CURVE_TRAINED}{e}" for e in epochs]
        methods = sorted({m for (t, m) in study.hits[d] if t == labels[0] and m != "single"})
        single = [recall_estimate(study.get(d, t, "single", k), rs) for t in labels]
        gains = {m: [gain_estimate(study.get(d, t, m, k), study.get(d, t, "single", k), rs) for t in labels]
                 for m in methods}
        out[d] = {"epochs": epochs, "k": k, "single_recall": [est(e) for e in single],
                  "gain": {m: [est(e) for e in _adjusted({0: es}, adjustment)[0]] for m, es in gains.items()},
                  "family": {"size": len(epochs), "adjustment": adjustment, "cells": "epochs of one method"}}
    return out


def _sweep(study: Study, rs: Resample, methods: Sequence[str], base: Series, adjustment: str) -> dict[str, Any]:
    d = "sweep"
    hs = with_query_time(study, d, headline_series(study, d, methods))
    if study.has(d, "srf-far", "srf"):
        hs.append(Series("srf-far", "srf-far", "srf"))
    out = grouped(study, rs, d, study.column(d, "distance_bin_m"), hs, base, adjustment=adjustment)
    x = _distance(study, d)
    ok = np.isfinite(x)
    out["slope"] = {f"@{k}": {s.label: est(slope_estimate(study.get(d, s.trained, s.method, k),
                                                            study.get(d, "none", "single", k), x, rs, ok))
                              for s in hs if s != base} for k in study.ks}
    out["slope_units"] = "gain (recall fraction) per metre of inter-robot distance"
    return out


def _team(study: Study, rs: Resample, methods: Sequence[str], base: Series, adjustment: str) -> dict[str, Any]:
    d = "team"
    hs = headline_series(study, d, methods)
    col = np.array([None if v is None else int(v) - 1 for v in study.column(d, "team_size")], dtype=object)
    out = grouped(study, rs, d, col, hs, base, ks=(study.ks[0],), adjustment=adjustment)
    out["key"] = "collaborators"
    nested: dict[str, Any] = {}
    k = study.ks[0]
    for s in hs:
        ns = sorted(int(m.split("@first")[1]) for (t, m) in study.hits[d] if t == s.trained
                    and m.startswith(s.method + "@first"))
        if not ns:
            continue
        rows = []
        most = max(g.agents for g in study.groups[d])
        full = np.array([g.agents == most for g in study.groups[d]])
        for n in ns:
            h = study.get(d, s.trained, f"{s.method}@first{n}", k)
            rows.append(est(recall_estimate(h, rs, full)))
        nested[s.label] = {"values": ns, "recall": {f"@{k}": rows}}
    if nested:
        out["nested"] = nested
    return out


def _compression(study: Study, rs: Resample, d: str, methods: Sequence[str], base: Series,
                 adjustment: str) -> dict[str, Any] | None:
    codes = sorted({m.split("|", 1)[1] for (t, m) in study.hits[d] if "|" in m})
    if not codes:
        return None
    out: dict[str, Any] = {"codes": codes, "recall": {}, "gain": {}}
    k = study.ks[0]
    for s in headline_series(study, d, methods):
        if s.label == "single":
            continue
        have = [c for c in codes if study.has(d, s.trained, f"{s.method}|{c}")]
        if not have:
            continue
        out["recall"][s.label] = {c: est(recall_estimate(study.get(d, s.trained, f"{s.method}|{c}", k), rs))
                                  for c in have}
        cells = _adjusted({c: [gain_estimate(study.get(d, s.trained, f"{s.method}|{c}", k),
                                             study.get(d, base.trained, base.method, k), rs)] for c in have},
                          adjustment)
        out["gain"][s.label] = {c: est(es[0]) for c, es in cells.items()}
    out["family"] = {"cells": "share codes of one series", "adjustment": adjustment, "size": len(codes)}
    return out


def _gem(study: Study, rs: Resample, d: str) -> dict[str, Any] | None:
    runs = sorted({t for (t, _) in study.hits[d] if t.startswith("gem-")})
    if not study.has(d, "gem-none", "single"):
        return None
    out: dict[str, Any] = {"runs": runs, "methods": {}}
    k_all = study.ks
    gbase = Series("gem single", "gem-none", "single")
    rows = [gbase] + [Series(f"gem {t[4:]}", t, t[4:]) for t in runs if t != "gem-none" and study.has(d, t, t[4:])]
    rows += [Series(f"gem-none with {m}", "gem-none", m) for m in ("avg", "srf") if study.has(d, "gem-none", m)]
    for s in rows:
        r = {f"recall@{k}": est(recall_estimate(study.get(d, s.trained, s.method, k), rs)) for k in k_all}
        if s != gbase:
            r.update({f"gain@{k}": est(gain_estimate(study.get(d, s.trained, s.method, k),
                                                      study.get(d, "gem-none", "single", k), rs)) for k in k_all})
        out["methods"][s.label] = {"trained": s.trained, "method": s.method, **r}
    return out


__all__ = ["BOOTSTRAP_SEED", "EQUAL_TRAINING", "NEAR_WALL_M", "Regime", "Series", "build_results", "grouped",
           "headline_series", "resample_for"]
