"""The study's portable per-query files and every analysis of the benchmark report, built from them alone.

Two kinds of files, gzipped JSON lines written byte-reproducibly (gzip mtime 0, sorted keys):

- ``groups_<dataset>.jsonl.gz``: one :class:`GroupInfo` per test query group (its id and what the analyses
  split on: distance and heading bins, team size, view overlap, same room, visibility, the ego view's median
  depth, query-time conditions). The same for every seed of a study.
- ``hits_s<seed>.jsonl.gz``: one line per (dataset, group, trained model, evaluated method) with hit@1/5/10
  (0/1). ``trained`` names the model by its role in the study (``none`` = single-agent, ``avg``, ``srf``,
  ``none-ft`` = single-agent trained as long as the fusion models, ``srf-far`` = SRF trained with distant
  collaborators, ``gem-none`` ...); ``method`` is the evaluation method, optionally with a suffix:
  ``srf@first2`` (only the first 2 collaborators used), ``srf|pca256-int8`` (collaborators' descriptors
  compressed as shared).

:func:`build_results` turns a :class:`Study` (the files of one or more seeds) into the ``results.json``
document: every recall and gain an :class:`~covpr.evaluation.stats.Estimate` (mean over seeds, paired
bootstrap ``ci95``, ``n`` groups; gains an exact ``p_value``). A single run and ``covpr bench merge`` go
through this same code, so any table can be recomputed from the committed files.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .stats import (
    NUM_RESAMPLES,
    Estimate,
    Resample,
    gain_estimate,
    min_detectable_gain,
    recall_estimate,
    slope_estimate,
)

NEAR_WALL_M = 1.0
"""An ego view whose median depth is under this faces a near wall (an uninformative view)."""
OVERLAP_BINS = (0.0, 0.1, 0.3, 0.5, 1.0001)
"""Edges of the view-overlap bins (fraction of the ego's view the collaborator also sees)."""
BOOTSTRAP_SEED = 20241
"""Root seed of every bootstrap draw (each dataset derives its own from it and its name)."""

HEADLINE_MODEL = {"single": "none", "reorder": "none", "avg": "avg", "srf": "srf", "srf-cluster": "srf",
                  "srf-learned": "srf-learned"}
"""The trained model that represents each method in the headline numbers (falls back to ``none``)."""


# --- files -----------------------------------------------------------------------------------------------
def write_jsonl_gz(path: str | Path, rows: Iterable[Mapping[str, Any]]) -> None:
    """Rows as sorted-key JSON lines, gzipped with mtime 0 (the same rows give the same bytes); atomic."""
    from covpr_sim.records import write_atomic

    raw = "".join(json.dumps(r, sort_keys=True, separators=(",", ":")) + "\n" for r in rows).encode()
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0, compresslevel=9) as f:
        f.write(raw)
    write_atomic(Path(path), buf.getvalue())


def read_jsonl_gz(path: str | Path) -> list[dict[str, Any]]:
    with gzip.open(path, "rt", encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def sha256_file(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass(frozen=True)
class GroupInfo:
    """What the analyses know of one test query group (None: not recorded by the dataset).

    distance_m: largest ego-to-collaborator distance, metres; overlap: mean over collaborators of the
    fraction of the ego's view each also sees; ego_sees: the ego sees every collaborator's body;
    ego_view_depth_m: median depth of the ego view, metres.
    """

    group: str
    scene: str
    agents: int
    distance_m: float | None = None
    distance_bin_m: float | None = None
    heading_bin_deg: float | None = None
    team_size: int | None = None
    overlap: float | None = None
    same_room: bool | None = None
    ego_sees: bool | None = None
    ego_view_depth_m: float | None = None
    occluder: bool | None = None
    light_changed: bool | None = None
    moved: bool | None = None

    @classmethod
    def from_query_group(cls, q) -> GroupInfo:
        c = q.condition
        n = len(q.agents)

        def flag(k):
            return None if k not in c else bool(c[k])

        return cls(q.query_id, q.scene_id, n, max(q.distance_m) if q.distance_m else None,
                   c.get("distance_bin_m"), c.get("heading_bin_deg"), int(c.get("team_size", n)),
                   float(np.mean(q.overlap)) if q.overlap else None, flag("same_room"),
                   bool(all(q.sees[0][1:])) if n > 1 else None, c.get("ego_view_depth_m"),
                   flag("occluder"), flag("light_changed"), flag("moved"))


def hit_rows(dataset: str, seed: int, trained: str, method: str, group_ids: Sequence[str], hits: np.ndarray,
             ks: Sequence[int]) -> list[dict[str, Any]]:
    """(Q, len_K) hits -> the lines of ``hits_s<seed>.jsonl.gz``."""
    return [{"dataset": dataset, "seed": int(seed), "trained": trained, "method": method, "group": g,
             **{f"hit@{k}": int(bool(h[j])) for j, k in enumerate(ks)}} for g, h in zip(group_ids, hits, strict=True)]


# --- the study in memory -----------------------------------------------------------------------------------
@dataclass
class Study:
    """Per-query hits of several seeds. ``groups[dataset]`` fixes each dataset's group order; ``hits[dataset]
    [(trained, method)]`` is (S, Q, len_K) bool over ``seeds`` (only series present for every seed)."""

    ks: tuple[int, ...]
    seeds: tuple[int, ...]
    groups: dict[str, tuple[GroupInfo, ...]]
    hits: dict[str, dict[tuple[str, str], np.ndarray]] = field(default_factory=dict)

    @classmethod
    def load(cls, folder: str | Path, ks: Sequence[int]) -> Study:
        """Read every ``groups_*.jsonl.gz`` and ``hits_s*.jsonl.gz`` of ``folder``."""
        folder = Path(folder)
        ks = tuple(int(k) for k in ks)
        groups = {}
        for p in sorted(folder.glob("groups_*.jsonl.gz")):
            name = p.name[len("groups_"):-len(".jsonl.gz")]
            groups[name] = tuple(GroupInfo(**r) for r in read_jsonl_gz(p))
        per_seed: dict[int, list[dict[str, Any]]] = {}
        for p in sorted(folder.glob("hits_s*.jsonl.gz")):
            m = re.fullmatch(r"hits_s(\d+)\.jsonl\.gz", p.name)
            if m:
                per_seed[int(m.group(1))] = read_jsonl_gz(p)
        seeds = tuple(sorted(per_seed))
        index = {d: {g.group: i for i, g in enumerate(gs)} for d, gs in groups.items()}
        acc: dict[str, dict[tuple[str, str], dict[int, np.ndarray]]] = {d: {} for d in groups}
        for s, rows in per_seed.items():
            for r in rows:
                d = r["dataset"]
                if d not in index:
                    raise ValueError(f"hits_s{s}.jsonl.gz: dataset {d!r} has no groups_{d}.jsonl.gz")
                arr = acc[d].setdefault((r["trained"], r["method"]), {}).setdefault(
                    s, np.zeros((len(groups[d]), len(ks)), bool))
                arr[index[d][r["group"]]] = [bool(r[f"hit@{k}"]) for k in ks]
        hits = {d: {key: np.stack([by[s] for s in seeds]) for key, by in series.items() if set(by) == set(seeds)}
                for d, series in acc.items()}
        return cls(ks, seeds, groups, hits)

    def has(self, dataset: str, trained: str, method: str) -> bool:
        return (trained, method) in self.hits.get(dataset, {})

    def get(self, dataset: str, trained: str, method: str, k: int) -> np.ndarray:
        """(S, Q) 0/1 hits at K."""
        return self.hits[dataset][(trained, method)][:, :, self.ks.index(k)].astype(np.float32)

    def column(self, dataset: str, name: str) -> np.ndarray:
        """(Q,) object array of one GroupInfo field."""
        return np.array([getattr(g, name) for g in self.groups[dataset]], dtype=object)


def resample_for(study: Study, dataset: str, num_resamples: int = NUM_RESAMPLES) -> Resample:
    """The bootstrap draw of one dataset: seeded from :data:`BOOTSTRAP_SEED` and the dataset's name."""
    seed = int.from_bytes(hashlib.sha256(f"{BOOTSTRAP_SEED}:{dataset}".encode()).digest()[:8], "little")
    return Resample.draw(len(study.seeds), len(study.groups[dataset]), num_resamples, rng=seed)


# --- analyses ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Series:
    """One curve of a table: ``label`` shown, evaluated ``method`` of the ``trained`` model."""

    label: str
    trained: str
    method: str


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


def _est(e: Estimate) -> dict[str, Any]:
    return e.to_dict()


def grouped(study: Study, rs: Resample, dataset: str, values: np.ndarray, series: Sequence[Series],
            baseline: Series, order: Sequence[Any] | None = None, ks: Sequence[int] | None = None) -> dict[str, Any]:
    """Recall and gain (vs ``baseline``) per value of ``values`` ((Q,) group labels, None = left out)."""
    ks = tuple(ks or study.ks)
    present = [v for v in values if v is not None]
    vals = list(order) if order is not None else sorted(set(present), key=lambda v: (str(type(v)), v))
    masks = [np.array([v is not None and v == x for v in values]) for x in vals]
    out: dict[str, Any] = {"values": [_clean(v) for v in vals], "n": [int(m.sum()) for m in masks],
                           "trained": {s.label: s.trained for s in [baseline, *series]}, "recall": {}, "gain": {}}
    for s in [baseline, *[x for x in series if x != baseline]]:
        out["recall"][s.label] = {f"@{k}": [_est(recall_estimate(study.get(dataset, s.trained, s.method, k), rs, m))
                                            for m in masks] for k in ks}
        if s != baseline:
            out["gain"][s.label] = {
                f"@{k}": [_est(gain_estimate(study.get(dataset, s.trained, s.method, k),
                                             study.get(dataset, baseline.trained, baseline.method, k), rs, m))
                          for m in masks] for k in ks}
    return out


def _clean(v: Any) -> Any:
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    f = float(v)
    return int(f) if f.is_integer() else round(f, 6)


def _frac(values: np.ndarray, fn: Callable[[Any], bool]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.mean([fn(v) for v in known])) if known else None


def _overlap_bin(v: float | None) -> str | None:
    if v is None:
        return None
    for lo, hi in zip(OVERLAP_BINS[:-1], OVERLAP_BINS[1:], strict=True):
        if lo <= v < hi:
            return f"{lo:.1f}-{min(hi, 1.0):.1f}"
    return None


def build_results(study: Study, methods: Sequence[str], num_resamples: int = NUM_RESAMPLES) -> dict[str, Any]:
    """Every analysis of the report from the per-query files (see the module docstring)."""
    ks = study.ks
    k1 = ks[0]
    base = Series("single", "none", "single")
    doc: dict[str, Any] = {"seeds": list(study.seeds), "ks": list(ks),
                           "statistics": {
                               "interval": "95% percentile bootstrap, paired: each replicate resamples the query "
                                           "groups (one draw shared by every method) and the training seeds, "
                                           "both with replacement",
                               "resamples": num_resamples, "bootstrap_seed": BOOTSTRAP_SEED,
                               "test": "exact McNemar test (two-sided binomial on the discordant pairs), seeds pooled, "
                                       "which equals the test stratified by seed under the null",
                               "verdict": "reproduced when the interval excludes 0 in the claimed direction, "
                                          "contradicted when it excludes 0 the other way, else not decided at "
                                          "this size"}}
    rss = {d: resample_for(study, d, num_resamples) for d in study.groups}
    doc["datasets"] = {}
    for d in study.groups:
        if not study.has(d, "none", "single"):
            continue
        rs = rss[d]
        hs = headline_series(study, d, methods)
        fused = next((s for s in hs if s.label == "srf"), next((s for s in hs if s.label != "single"), None))
        depth = study.column(d, "ego_view_depth_m")
        info = {"n": len(study.groups[d]),
                "single_recall": {f"@{k}": _est(recall_estimate(study.get(d, "none", "single", k), rs)) for k in ks},
                "near_wall_frac": _frac(depth, lambda v: v < NEAR_WALL_M),
                "mean_overlap": _frac(study.column(d, "overlap"), float),
                "same_room_frac": _frac(study.column(d, "same_room"), bool),
                "ego_sees_frac": _frac(study.column(d, "ego_sees"), bool),
                "occluder_frac": _frac(study.column(d, "occluder"), bool),
                "light_changed_frac": _frac(study.column(d, "light_changed"), bool),
                "moved_frac": _frac(study.column(d, "moved"), bool)}
        if fused is not None:
            info["min_detectable_gain"] = {
                "method": fused.label,
                **{f"@{k}": _f(min_detectable_gain(study.get(d, fused.trained, fused.method, k),
                                                   study.get(d, "none", "single", k), rs)) for k in ks}}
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
                r[f"recall@{k}"] = _est(recall_estimate(h, rs))
                if s.label != "single":
                    r[f"gain@{k}"] = _est(gain_estimate(h, study.get(main, "none", "single", k), rs))
                    if study.has(main, s.trained, "single"):
                        r[f"gain_vs_same_model_alone@{k}"] = _est(
                            gain_estimate(h, study.get(main, s.trained, "single", k), rs))
            doc["methods"][s.label] = r
        doc["cross_evaluation"] = {}
        trained = sorted({t for (t, m) in study.hits[main] if "|" not in m and "@" not in m},
                         key=lambda t: (t != "none", t))
        for t in trained:
            doc["cross_evaluation"][t] = {m: {f"recall@{k}": _est(recall_estimate(study.get(main, t, m, k), rs))
                                              for k in ks}
                                          for m in methods if study.has(main, t, m)}
        doc["controls"] = _controls(study, rss, hs)
        doc["conditions"] = _conditions(study, rs, main, hs, base)
        doc["explain"] = {"gibson_like": _explain(study, rs, main, hs, base)}
        doc["compression"] = _compression(study, rs, main, methods, base)
        doc["gem"] = _gem(study, rs, main)
    if "sweep" in doc["datasets"]:
        doc["distance_sweep"] = _sweep(study, rss["sweep"], methods, base)
        doc["explain"] = {**doc.get("explain", {}),
                          "sweep": _explain(study, rss["sweep"], "sweep", headline_series(study, "sweep", methods),
                                            base, visibility=True)}
    if "heading" in doc["datasets"]:
        hs = headline_series(study, "heading", methods)
        doc["heading"] = grouped(study, rss["heading"], "heading", study.column("heading", "heading_bin_deg"), hs,
                                 base, ks=(k1,))
    if "team" in doc["datasets"]:
        doc["team_size"] = _team(study, rss["team"], methods, base)
    doc["claims"] = paper_claims(study, rss, doc)
    return doc


def paper_claims(study: Study, rss: Mapping[str, Resample], doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's four indoor claims, each decided by an interval (:func:`~covpr.evaluation.stats.verdict`):
    ``estimate`` is the statistic whose interval decides, ``direction`` the sign the claim predicts."""
    main = "gibson_like"
    k = study.ks[0]
    out: list[dict[str, Any]] = []
    if main not in study.groups or not study.has(main, "none", "single"):
        return out
    rs = rss[main]
    single = study.get(main, "none", "single", k)
    srf = study.get(main, "srf", "srf", k) if study.has(main, "srf", "srf") else None
    if srf is not None:
        # error reduction > 50%  <=>  mean(h_srf - 0.5 h_single - 0.5) > 0
        v = srf - 0.5 * single - 0.5
        e = Estimate(float(v.mean(axis=1).mean()), _ci(rs.mean(v)), v.shape[1], tuple(v.mean(axis=1)))
        with np.errstate(divide="ignore", invalid="ignore"):  # a replicate of only correct groups: no error
            red_reps = rs.mean(srf - single) / rs.mean(1.0 - single)
        red = float((srf - single).mean() / max(1e-9, (1.0 - single).mean()))
        out.append(_claim("collaboration (SRF) reduces the error by more than 50% (Gibson)",
                          f"error@{k} reduction {100 * red:+.0f}% [{100 * _ci(red_reps)[0]:+.0f}%, "
                          f"{100 * _ci(red_reps)[1]:+.0f}%]", e, +1,
                          "statistic: mean of h_srf - h_single/2 - 1/2, > 0 exactly when the reduction exceeds 50%"))
    if srf is not None and study.has(main, "avg", "avg"):
        avg = study.get(main, "avg", "avg", k)
        e = gain_estimate(srf, avg, rs)
        out.append(_claim("average pooling helps less than similarity-regularized fusion",
                          f"R@{k}: srf - avg {_fmt_gain(e)}", e, +1, "statistic: paired srf - avg"))
    if study.has(main, "none", "reorder"):
        e = gain_estimate(study.get(main, "none", "reorder", k), single, rs)
        out.append(_claim("re-ordering (summed similarity ranking) can hurt",
                          f"R@{k}: reorder - single {_fmt_gain(e)}", e, -1, "statistic: paired reorder - single"))
    sl = (((doc.get("distance_sweep") or {}).get("slope") or {}).get(f"@{k}") or {}).get("srf")
    if sl is not None:
        e = Estimate.from_dict(sl)
        out.append(_claim("the gain of collaboration shrinks with inter-robot distance",
                          f"slope of the srf - single R@{k} gain: {100 * e.value:+.2f} points/m "
                          f"[{100 * e.ci95[0]:+.2f}, {100 * e.ci95[1]:+.2f}] over {e.n} groups", e, -1,
                          "statistic: least-squares slope of the per-query gain against distance"))
    return out


def _ci(reps: np.ndarray) -> tuple[float, float]:
    r = reps[np.isfinite(reps)]
    if not r.size:
        return (math.nan, math.nan)
    lo, hi = np.percentile(r.astype(np.float64), [2.5, 97.5])
    return (float(lo), float(hi))


def _fmt_gain(e: Estimate) -> str:
    return f"{e.value:+.3f} [{e.ci95[0]:+.3f}, {e.ci95[1]:+.3f}], p = {e.p_value:.2g}" if e.p_value is not None \
        else f"{e.value:+.3f} [{e.ci95[0]:+.3f}, {e.ci95[1]:+.3f}]"


def _claim(claim: str, measured: str, e: Estimate, direction: int, how: str) -> dict[str, Any]:
    from .stats import verdict

    return {"claim": claim, "measured": measured, "estimate": e.to_dict(), "direction": direction,
            "verdict": verdict(e, direction), "how": how}


def _f(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 6)


def _controls(study: Study, rss: Mapping[str, Resample], hs: Sequence[Series]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    main = "gibson_like"
    rs = rss[main]
    if study.has(main, "none-ft", "single"):
        eq = Series("single (equal training)", "none-ft", "single")
        r: dict[str, Any] = {"baseline": "single-agent model trained for as many epochs as the fusion models "
                                         "(single-agent schedule continued, no fusion)"}
        for k in study.ks:
            b = study.get(main, eq.trained, eq.method, k)
            r[f"recall@{k}"] = _est(recall_estimate(b, rs))
            r[f"extra_training_gain@{k}"] = _est(gain_estimate(b, study.get(main, "none", "single", k), rs))
            r[f"gain@{k}"] = {s.label: _est(gain_estimate(study.get(main, s.trained, s.method, k), b, rs))
                              for s in hs if s.label not in ("single", "reorder")}
        out["equal_training"] = r
    if "sweep" in study.groups and study.has("sweep", "srf-far", "srf") and study.has("sweep", "srf", "srf"):
        d = "sweep"
        rs = rss[d]
        x = np.array([np.nan if v is None else float(v) for v in study.column(d, "distance_bin_m")])
        ok = np.isfinite(x)
        k = study.ks[0]
        base = study.get(d, "none", "single", k)
        near, far = study.get(d, "srf", "srf", k), study.get(d, "srf-far", "srf", k)
        out["training_distance"] = {
            "what": "SRF trained with collaborators 0.5 to 8 m away (srf-far) against SRF trained at up to 1 m "
                    "(srf), both evaluated on the sweep",
            f"slope@{k}": {"srf": _est(slope_estimate(near, base, x, rs, ok)),
                           "srf-far": _est(slope_estimate(far, base, x, rs, ok)),
                           "difference": _est(slope_estimate(far, near, x, rs, ok))},
            f"gain_far_minus_near@{k}": _est(gain_estimate(far, near, rs, ok)),
            "per_bin": grouped(study, rs, d, study.column(d, "distance_bin_m"),
                               [Series("srf", "srf", "srf"), Series("srf-far", "srf-far", "srf")],
                               Series("single", "none", "single"), ks=(k,))}
        if study.has(main, "srf-far", "srf"):
            out["training_distance"][f"gibson_like_recall@{k}"] = _est(
                recall_estimate(study.get(main, "srf-far", "srf", k), rss[main]))
    return out


def _conditions(study: Study, rs: Resample, d: str, hs: Sequence[Series], base: Series) -> dict[str, Any]:
    out = {}
    for name in ("occluder", "light_changed", "moved"):
        col = study.column(d, name)
        if len({v for v in col if v is not None}) == 2:
            out[name] = grouped(study, rs, d, col, hs, base, order=(False, True), ks=(study.ks[0],))
    depth = study.column(d, "ego_view_depth_m")
    if any(v is not None for v in depth):
        near = np.array([None if v is None else bool(v < NEAR_WALL_M) for v in depth], dtype=object)
        out["near_wall"] = grouped(study, rs, d, near, hs, base, order=(False, True), ks=(study.ks[0],))
    return out


def _explain(study: Study, rs: Resample, d: str, hs: Sequence[Series], base: Series,
             visibility: bool = False) -> dict[str, Any]:
    k = (study.ks[0],)
    fused = [s for s in hs if s.label in ("avg", "srf", "srf-learned")]
    out = {"overlap": grouped(study, rs, d, np.array([_overlap_bin(v) for v in study.column(d, "overlap")],
                                                     dtype=object), fused, base, ks=k)}
    room = study.column(d, "same_room")
    if len({v for v in room if v is not None}) == 2:
        out["same_room"] = grouped(study, rs, d, room, fused, base, order=(True, False), ks=k)
    if visibility:
        vis = study.column(d, "ego_sees")
        if len({v for v in vis if v is not None}) == 2:
            out["ego_sees_collaborator"] = grouped(study, rs, d, vis, fused, base, order=(True, False), ks=k)
            x = np.array([np.nan if v is None else float(v) for v in study.column(d, "distance_bin_m")])
            out["slope_by_visibility"] = {}
            for flag in (True, False):
                m = np.array([v is flag or v == flag for v in vis]) & np.isfinite(x)
                out["slope_by_visibility"][str(flag).lower()] = {
                    s.label: _est(slope_estimate(study.get(d, s.trained, s.method, k[0]),
                                                 study.get(d, base.trained, base.method, k[0]), x, rs, m))
                    for s in fused}
    return out


def _sweep(study: Study, rs: Resample, methods: Sequence[str], base: Series) -> dict[str, Any]:
    d = "sweep"
    hs = headline_series(study, d, methods)
    if study.has(d, "srf-far", "srf"):
        hs.append(Series("srf-far", "srf-far", "srf"))
    out = grouped(study, rs, d, study.column(d, "distance_bin_m"), hs, base)
    x = np.array([np.nan if v is None else float(v) for v in study.column(d, "distance_bin_m")])
    ok = np.isfinite(x)
    out["slope"] = {f"@{k}": {s.label: _est(slope_estimate(study.get(d, s.trained, s.method, k),
                                                            study.get(d, "none", "single", k), x, rs, ok))
                              for s in hs if s != base} for k in study.ks}
    out["slope_units"] = "gain (recall fraction) per metre of inter-robot distance"
    return out


def _team(study: Study, rs: Resample, methods: Sequence[str], base: Series) -> dict[str, Any]:
    d = "team"
    hs = headline_series(study, d, methods)
    col = np.array([None if v is None else int(v) - 1 for v in study.column(d, "team_size")], dtype=object)
    out = grouped(study, rs, d, col, hs, base, ks=(study.ks[0],))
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
            rows.append(_est(recall_estimate(h, rs, full)))
        nested[s.label] = {"values": ns, "recall": {f"@{k}": rows}}
    if nested:
        out["nested"] = nested
    return out


def _compression(study: Study, rs: Resample, d: str, methods: Sequence[str], base: Series) -> dict[str, Any] | None:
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
        out["recall"][s.label] = {c: _est(recall_estimate(study.get(d, s.trained, f"{s.method}|{c}", k), rs))
                                  for c in have}
        out["gain"][s.label] = {c: _est(gain_estimate(study.get(d, s.trained, f"{s.method}|{c}", k),
                                                      study.get(d, base.trained, base.method, k), rs)) for c in have}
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
        r = {f"recall@{k}": _est(recall_estimate(study.get(d, s.trained, s.method, k), rs)) for k in k_all}
        if s != gbase:
            r.update({f"gain@{k}": _est(gain_estimate(study.get(d, s.trained, s.method, k),
                                                      study.get(d, "gem-none", "single", k), rs)) for k in k_all})
        out["methods"][s.label] = {"trained": s.trained, "method": s.method, **r}
    return out


def groups_of_split(split) -> list[dict[str, Any]]:
    """The ``groups_<dataset>.jsonl.gz`` rows of a :class:`~covpr.data.reader.DatasetSplit`."""
    return [asdict(GroupInfo.from_query_group(q)) for q in split.queries]


__all__ = ["HEADLINE_MODEL", "NEAR_WALL_M", "GroupInfo", "Series", "Study", "build_results", "grouped",
           "groups_of_split", "hit_rows", "read_jsonl_gz", "resample_for", "write_jsonl_gz"]
