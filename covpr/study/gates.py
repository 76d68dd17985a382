"""The gated fusions' targets, from the per-query files: does a gate keep SRF's gain where the view is
shared and lose nothing where it is not? (``results.json`` key ``gated``, built by :func:`covpr.study.analysis.build_results`; the gates are
:mod:`covpr.evaluation.gates`, evaluated on the single-agent model, :data:`~covpr.study.preset.GATE_MODEL`).

For each gated method ``g``, at the first K (R@1 by default), with the study's intervals and tests:

Every contrast with SRF compares the same model: ``g`` and SRF both at query time on :data:`GATE_MODEL`
(a gate on the single-agent model against SRF on the SRF-trained model would mix the gate with the
training). A claim of absence is a non-inferiority test (:func:`covpr.evaluation.stats.noninferiority`,
margin :data:`MARGIN`, one-sided 5%, building level), never "no bin was decided":

- ``losses``: per dataset (sweep distance bins, heading bins, team sizes), the bins where ``g`` minus single is
  *decided* negative after the multiplicity correction over the bins ("is there any loss"; target: none);
- ``far_gain`` / ``far_noninferior``: ``g`` minus single over the sweep groups from :data:`FAR_M` on, pooled
  over their bins (target ``far_within_margin``: non-inferior with margin :data:`MARGIN`;
  ``far_equivalent`` when the whole two-sided interval lies within the margin);
- ``near_vs_srf`` / ``near_noninferior_to_srf``: ``g`` minus SRF over the sweep's nearest bin (target
  ``near_not_below_srf``: non-inferior); ``shared_vs_srf``: over its groups with view overlap above
  :data:`SHARED_OVERLAP` (target: the interval includes 0 or favours ``g``);
- ``gibson_vs_srf`` / ``gibson_noninferior_to_srf``: ``g`` minus SRF on ``gibson_like`` (target
  ``gibson_not_below_srf``: non-inferior);
- ``fused``: how often ``g`` fuses, per sweep distance bin and per overlap bin (from the ``fused:<g>``
  per-query values), with intervals; ``sent`` for ``srf-range`` (decided before a descriptor is sent).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..config import GATED_METHODS
from ..evaluation.stats import Resample, gain_estimate, noninferiority, ratio_interval, recall_estimate
from .estimates import clean, est, overlap_bin
from .per_query import Study
from .preset import GATE_MODEL

RULES = ("srf-confidence", "avg-range", "avg-range-margin")
"""The fusion rules beyond the paper (:mod:`covpr.evaluation.gates`): their targets are :func:`fusion_targets`."""
CONTROL_SHARE = 0.8
"""Target: the rule keeps at least this share of average pooling's positive-control gain."""
NEAR_MARGIN = 0.02
"""Target: in the sweep's nearest bin the rule is within this much (recall fraction) of SRF's recall."""
TRADE_OFF = ("avg", "reorder", "srf", "srf-cluster", "srf-tau", "srf-range", "srf-consistent", "srf-learned-gate",
             *RULES)
"""The query-time methods whose trade-offs :func:`fusion_targets` tabulates, each on :data:`GATE_MODEL`."""
FAR_M = 3.0
"""Sweep bins from this distance on (metres) are where the collaborator rarely shares the ego's view."""
MARGIN = 0.01
"""The "never hurts" margin on the far sweep bins: one recall point."""
SHARED_OVERLAP = 0.3
"""Groups whose collaborator sees more than this share of the ego's view count as sharing it."""
DECIDE_BEFORE_SENDING = ("srf-range", "avg-range", "avg-range-margin")
"""Gates decided before the collaborator sends its descriptor (a closed gate saves the message)."""


def _masks(values: np.ndarray) -> tuple[list[Any], list[np.ndarray]]:
    vals = sorted({v for v in values if v is not None}, key=lambda v: (str(type(v)), v))
    return vals, [np.array([v is not None and v == x for v in values]) for x in vals]


def _fused(study: Study, d: str, g: str, rs: Resample, col: np.ndarray) -> dict[str, Any] | None:
    v = (study.values.get(d) or {}).get((GATE_MODEL, f"fused:{g}"))
    if v is None:
        return None
    ok = np.isfinite(v).all(axis=0)
    vals, masks = _masks(col)
    return {"values": [clean(x) for x in vals],
            "rate": [est(recall_estimate(np.nan_to_num(v), rs, m & ok)) for m in masks],
            "overall": est(recall_estimate(np.nan_to_num(v), rs, ok))}


def _losses(table: Mapping[str, Any], label: str) -> dict[str, Any]:
    cells = next(iter(table["gain"][label].values()))
    return {"bins": len(cells), "decided_losses": [table["values"][i] for i, c in enumerate(cells)
                                                   if c.get("decided") == -1],
            "decided_gains": [table["values"][i] for i, c in enumerate(cells) if c.get("decided") == 1]}


def gated_results(study: Study, rss: Mapping[str, Resample], methods: Sequence[str], adjustment: str,
                  tables: Mapping[str, Mapping[str, Any]]) -> dict[str, Any] | None:
    """The ``gated`` section; ``tables``: the study's binned tables (``distance_sweep``, ``heading``,
    ``team_size``) whose gain cells (with their family's adjusted p-values) give the decided losses."""
    gates = [m for m in methods if m in GATED_METHODS]
    if not gates:
        return None
    k = study.ks[0]

    srf = GATE_MODEL  # SRF on the gates' own model: every gate-vs-SRF contrast compares the same model
    out: dict[str, Any] = {"k": k, "model": GATE_MODEL, "srf_model": srf, "far_m": FAR_M, "margin": MARGIN,
                           "shared_overlap": SHARED_OVERLAP, "methods": {}}
    for g in gates:
        r: dict[str, Any] = {"losses": {}}
        for name, table in tables.items():
            if table and g in table.get("gain", {}):
                r["losses"][name] = _losses(table, g)
        if "sweep" in rss and study.has("sweep", GATE_MODEL, g):
            rs, single = rss["sweep"], study.get("sweep", "none", "single", k)
            h = study.get("sweep", GATE_MODEL, g, k)
            dist = np.array([np.nan if b is None else float(b) for b in study.column("sweep", "distance_bin_m")])
            far = dist >= FAR_M
            ni = noninferiority(h, single, rs, MARGIN, far)
            e = ni.estimate
            r["far_gain"] = est(e)
            r["far_noninferior"] = ni.to_dict()
            r["far_equivalent"] = bool(-MARGIN <= e.ci95[0] and e.ci95[1] <= MARGIN)
            overlap = np.array([overlap_bin(v) for v in study.column("sweep", "overlap")], dtype=object)
            shared = np.array([v is not None and v > SHARED_OVERLAP for v in study.column("sweep", "overlap")])
            if study.has("sweep", srf, "srf") and np.isfinite(dist).any():
                hs = study.get("sweep", srf, "srf", k)
                near = dist == np.nanmin(dist)
                r["near_bin_m"] = float(np.nanmin(dist))
                r["near_vs_srf"] = est(gain_estimate(h, hs, rs, near))
                r["near_noninferior_to_srf"] = noninferiority(h, hs, rs, MARGIN, near).to_dict()
                r["shared_vs_srf"] = est(gain_estimate(h, hs, rs, shared)) if shared.any() else None
            r["fused_by_distance"] = _fused(study, "sweep", g, rs, study.column("sweep", "distance_bin_m"))
            r["fused_by_overlap"] = _fused(study, "sweep", g, rs, overlap)
        if "gibson_like" in rss and study.has("gibson_like", GATE_MODEL, g) and study.has("gibson_like", srf, "srf"):
            rs = rss["gibson_like"]
            hg, hs = study.get("gibson_like", GATE_MODEL, g, k), study.get("gibson_like", srf, "srf", k)
            r["gibson_vs_srf"] = est(gain_estimate(hg, hs, rs))
            r["gibson_noninferior_to_srf"] = noninferiority(hg, hs, rs, MARGIN).to_dict()
            r["gibson_gain"] = est(gain_estimate(study.get("gibson_like", GATE_MODEL, g, k),
                                                  study.get("gibson_like", "none", "single", k), rs))
        r["targets"] = _targets(r)
        out["methods"][g] = r
    return out


def _targets(r: Mapping[str, Any]) -> dict[str, bool | None]:
    """Each target of the gated fusion met (True), missed (False) or not measured (None). A claim of absence
    is met only when its non-inferiority test decides it, never merely because no loss was decided:
    ``far_within_margin`` (far from :data:`FAR_M` on, against single), ``near_not_below_srf`` (the nearest bin)
    and ``gibson_not_below_srf`` (``gibson_like``), both against SRF on the same model."""
    def not_worse(e):
        return None if not e or e.get("ci95") is None or e["ci95"][1] is None else bool(e["ci95"][1] >= 0)

    def noninferior(t):
        return None if not t or t.get("lower_one_sided") is None else bool(t["decided"] == 1)

    losses = [v for name, v in r.get("losses", {}).items() if name in ("distance_sweep", "heading")]
    return {"no_decided_loss": None if not losses else not any(v["decided_losses"] for v in losses),
            "far_within_margin": noninferior(r.get("far_noninferior")),
            "near_not_below_srf": noninferior(r.get("near_noninferior_to_srf")),
            "shared_not_below_srf": not_worse(r.get("shared_vs_srf")),
            "gibson_not_below_srf": noninferior(r.get("gibson_noninferior_to_srf"))}


def fusion_targets(study: Study, rss: Mapping[str, Resample]) -> dict[str, Any] | None:
    """The fusion rules' targets, and the same four numbers for every query-time method of
    :data:`TRADE_OFF` on :data:`GATE_MODEL` (``results.json`` key ``fusion_targets``), at the first K:

    - ``control_share``: the method's positive-control gain (ego degraded) over average pooling's, with its
      bootstrap interval (target: at least :data:`CONTROL_SHARE`; ``decided`` when the interval's lower end is);
    - ``far``: non-inferior to single-agent from :data:`FAR_M` on, pooled over the bins (margin :data:`MARGIN`);
    - ``gibson_vs_srf``: non-inferior to SRF on ``gibson_like`` (margin :data:`MARGIN`);
    - ``near_vs_srf``: non-inferior to SRF in the sweep's nearest bin (margin :data:`NEAR_MARGIN`).

    SRF is SRF at query time on the same model. A target is met (True) only when decided, missed (False)
    otherwise, None when not measured. None when the study evaluated no method of :data:`TRADE_OFF`."""
    k = study.ks[0]
    m0 = GATE_MODEL
    out: dict[str, Any] = {"k": k, "model": m0, "rules": list(RULES), "control_share": CONTROL_SHARE, "margin": MARGIN,
                           "near_margin": NEAR_MARGIN, "far_m": FAR_M, "methods": {}}
    for m in TRADE_OFF:
        if not any(study.has(d, m0, m) for d in ("control", "sweep", "gibson_like")):
            continue
        r: dict[str, Any] = {}
        if "control" in rss and study.has("control", m0, m) and study.has("control", m0, "avg"):
            rs = rss["control"]
            deg = np.array([bool(v) for v in study.column("control", "ego_degraded")])
            if deg.any():
                s0 = study.get("control", m0, "single", k)[:, deg]
                hm, ha = study.get("control", m0, m, k)[:, deg], study.get("control", m0, "avg", k)[:, deg]
                sub = Resample.draw(len(study.seeds), np.asarray(study.buildings("control"))[deg],
                                    rs.num_resamples, rng=rs.seed)
                share, ci = ratio_interval(hm - s0, ha - s0, sub)
                r["control_gain"] = est(gain_estimate(hm, s0, sub))
                r["control_avg_gain"] = est(gain_estimate(ha, s0, sub))
                r["control_share"] = {"mean": _r(share), "ci95": [_r(ci[0]), _r(ci[1])],
                                      "decided": bool(np.isfinite(ci[0]) and ci[0] >= CONTROL_SHARE)}
        if "sweep" in rss and study.has("sweep", m0, m) and study.has("sweep", m0, "srf"):
            rs = rss["sweep"]
            dist = np.array([np.nan if b is None else float(b) for b in study.column("sweep", "distance_bin_m")])
            single, h = study.get("sweep", m0, "single", k), study.get("sweep", m0, m, k)
            if np.isfinite(dist).any():
                r["far"] = noninferiority(h, single, rs, MARGIN, dist >= FAR_M).to_dict()
                near = dist == np.nanmin(dist)
                r["near_bin_m"] = float(np.nanmin(dist))
                r["near_vs_srf"] = noninferiority(h, study.get("sweep", m0, "srf", k), rs, NEAR_MARGIN, near).to_dict()
        if "gibson_like" in rss and study.has("gibson_like", m0, m) and study.has("gibson_like", m0, "srf"):
            r["gibson_vs_srf"] = noninferiority(study.get("gibson_like", m0, m, k),
                                                study.get("gibson_like", m0, "srf", k), rss["gibson_like"],
                                                MARGIN).to_dict()
        share = r.get("control_share")
        r["targets"] = {"control_share": None if share is None or share["mean"] is None else
                        bool(share["mean"] >= CONTROL_SHARE and share["decided"]),
                        **{key: None if key not in r else r[key]["decided"] == 1
                           for key in ("far", "gibson_vs_srf", "near_vs_srf")}}
        out["methods"][m] = r
    return out if out["methods"] else None


def _r(v: float) -> float | None:
    return None if v is None or not np.isfinite(v) else round(float(v), 6)
