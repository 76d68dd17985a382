"""Analyses over per-query results: recall per inter-robot distance bin, per team size, per query-time
condition, and the gain of each fused method over the single-agent baseline.

Everything here works from :class:`~covpr.evaluation.evaluate.QueryResult` records (or the
``per_query.jsonl`` lines :func:`~covpr.evaluation.evaluate.write_results` writes), so one embedding serves
every analysis. The one exception is :func:`collaborator_subsets`, which re-ranks the same descriptors with
only the first ``n`` collaborators of each group (a controlled team-size curve on identical queries).

Grouping keys (docs/architecture.md section 4, ``QueryGroup.condition``):

- distance: ``condition["distance_bin_m"]`` (sweep datasets label every group); without it, the largest
  ego-to-collaborator distance rounded to the nearest metre.
- team size: ``condition["team_size"]`` (robots, ego included), else the number of agents; reported as
  collaborators = team size - 1.
- conditions: boolean keys ``occluder``, ``light_changed``, ``moved`` (with / without).

:func:`sweep_checkpoint` is what ``covpr sweep`` runs: one checkpoint, one dataset, recall@K per distance bin
for single vs fused, the gain per bin, ``sweep.json`` and a gain heatmap (distance x K).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from covpr_sim.records import write_atomic

from ..models.fusion import GateParams
from .descriptors import Descriptors
from .evaluate import EvalResult, QueryResult, group_recall
from .recall import hits_at_k
from .retrieval import rank_method

SWEEP_JSON = "sweep.json"
SWEEP_MD = "sweep.md"
CONDITION_KEYS = ("occluder", "light_changed", "moved")
"""Boolean query-time conditions the report splits on (with / without)."""


# --- grouping keys ------------------------------------------------------------------------------------
def _clean(v: Any) -> Any:
    """JSON-stable group value: integral floats become ints (bins 1.0 and 1 are the same bin)."""
    if isinstance(v, bool) or v is None:
        return v
    if isinstance(v, (int, float, np.integer, np.floating)):
        f = float(v)
        return int(f) if f.is_integer() else round(f, 6)
    return v


def _get(r: QueryResult | Mapping[str, Any], name: str) -> Any:
    return r[name] if isinstance(r, Mapping) else getattr(r, name)


def distance_bin(r: QueryResult | Mapping[str, Any]) -> Any:
    """The group's distance bin in metres, or None for a group without collaborators."""
    cond = _get(r, "condition")
    if "distance_bin_m" in cond:
        return _clean(cond["distance_bin_m"])
    d = _get(r, "distance_m")
    return int(round(max(d))) if len(d) else None


def team_size(r: QueryResult | Mapping[str, Any]) -> int:
    """Robots in the group, ego included."""
    cond = _get(r, "condition")
    return int(cond.get("team_size", _get(r, "num_agents")))


def condition_flag(name: str) -> Callable[[QueryResult | Mapping[str, Any]], bool | None]:
    """A key function for a boolean condition; None where the dataset does not record it."""

    def key(r: QueryResult | Mapping[str, Any]) -> bool | None:
        v = _get(r, "condition").get(name)
        return None if v is None else bool(v)

    return key


# --- grouped recall -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class GroupedRecall:
    """Recall@K of every method per value of one grouping key (one evaluation, one seed).

    key     : what was grouped on, e.g. "distance_bin_m".
    ks      : (len_K,) the K of recall@K.
    values  : (G,) sorted group values (e.g. bins in metres), JSON-clean.
    counts  : (G,) queries per group.
    recall  : method -> (G, len_K) float64 recall in [0, 1].
    """

    key: str
    ks: tuple[int, ...]
    values: tuple[Any, ...]
    counts: tuple[int, ...]
    recall: Mapping[str, np.ndarray] = field(repr=False)

    def gain(self, baseline: str = "single") -> dict[str, np.ndarray]:
        """method -> (G, len_K) recall minus the baseline's recall, in recall points (fraction)."""
        base = self.recall[baseline]
        return {m: r - base for m, r in self.recall.items() if m != baseline}

    def to_dict(self, baseline: str | None = "single") -> dict[str, Any]:
        out: dict[str, Any] = {"key": self.key, "ks": list(self.ks), "values": list(self.values),
                               "counts": list(self.counts),
                               "recall": {m: _by_k(r, self.ks) for m, r in self.recall.items()}}
        if baseline is not None and baseline in self.recall:
            out["gain"] = {m: _by_k(g, self.ks) for m, g in self.gain(baseline).items()}
        return out


def _by_k(a: np.ndarray, ks: Sequence[int]) -> dict[str, list[float]]:
    """(G, len_K) -> {"recall@K": [per group]} for JSON."""
    return {f"@{k}": [float(x) for x in a[:, j]] for j, k in enumerate(ks)}


def group_by(per_query: Sequence[QueryResult], key_name: str, key: Callable[[QueryResult], Hashable],
             ks: Sequence[int], methods: Sequence[str] | None = None) -> GroupedRecall:
    """Group per-query records by ``key`` (records whose key is None are left out)."""
    ks = tuple(int(k) for k in ks)
    recs = [r for r in per_query if key(r) is not None]
    rec = group_recall(recs, key, ks)
    methods = tuple(methods) if methods is not None else tuple(dict.fromkeys(r.method for r in recs))
    values = sorted({_clean(key(r)) for r in recs}, key=lambda v: (str(type(v)), v))
    first = methods[0] if methods else None
    counts = tuple(sum(1 for r in recs if r.method == first and _clean(key(r)) == v) for v in values)
    table = {m: np.array([[rec.get((m, v), {}).get(k, math.nan) for k in ks] for v in values], np.float64)
             .reshape(len(values), len(ks)) for m in methods}
    return GroupedRecall(key_name, ks, tuple(values), counts, table)


def distance_sweep(result: EvalResult) -> GroupedRecall:
    return group_by(result.per_query, "distance_bin_m", distance_bin, result.ks, result.methods)


def team_sweep(result: EvalResult) -> GroupedRecall:
    """Grouped by collaborators (team size - 1)."""
    return group_by(result.per_query, "collaborators", lambda r: team_size(r) - 1, result.ks, result.methods)


def condition_sweeps(result: EvalResult, keys: Sequence[str] = CONDITION_KEYS) -> dict[str, GroupedRecall]:
    """key -> recall with (True) and without (False) that condition; keys the dataset never varies are
    left out (a split with one value has no contrast to show)."""
    out = {}
    for name in keys:
        g = group_by(result.per_query, name, condition_flag(name), result.ks, result.methods)
        if len(g.values) >= 1 and any(v is not None for v in g.values):
            out[name] = g
    return out


def collaborator_subsets(desc: Descriptors, query_position: np.ndarray, db_position: np.ndarray,
                         query_scene: np.ndarray, db_scene: np.ndarray, methods: Sequence[str],
                         ks: Sequence[int] = (1, 5, 10), threshold_m: float = 1.5,
                         num_clusters: int | None = None, reorder_depth: int = 25,
                         gate: GateParams | None = None) -> GroupedRecall:
    """Recall when only the first n collaborators of each group are used, n = 0..N_max, on the groups that
    have all N_max collaborators (identical queries for every n, so only the team size changes).

    desc : descriptors of the whole split; the arrays are the split's (DatasetSplit field names).
    """
    ks = tuple(int(k) for k in ks)
    n_max = desc.valid.shape[1] - 1
    full = np.flatnonzero(desc.valid.all(axis=1))
    sub = desc.take_queries(full)
    table = {m: np.zeros((n_max + 1, len(ks))) for m in methods}
    for n in range(n_max + 1):
        valid = sub.valid.copy()
        valid[:, n + 1:] = False
        d = replace(sub, valid=valid)
        for m in methods:
            ranked = rank_method(d, m, max(ks), num_clusters, reorder_depth, gate)
            hits = hits_at_k(ranked, query_position[full], db_position, ks, threshold_m, query_scene[full], db_scene)
            table[m][n] = hits.mean(axis=0) if len(hits) else math.nan
    return GroupedRecall("collaborators_used", ks, tuple(range(n_max + 1)), tuple([len(full)] * (n_max + 1)), table)


# --- records from per_query.jsonl ---------------------------------------------------------------------
def result_from_per_query(lines: Sequence[Mapping[str, Any]], ks: Sequence[int], threshold_m: float) -> EvalResult:
    """Rebuild an :class:`EvalResult` from ``per_query.jsonl`` lines (no re-embedding)."""
    ks = tuple(int(k) for k in ks)
    recs = []
    for d in lines:
        err = d.get("top1_error_m")
        recs.append(QueryResult(d["query_id"], d["scene_id"], d["method"], int(d["num_agents"]),
                                tuple(d["distance_m"]), dict(d["condition"]),
                                tuple(bool(d["hits"][f"@{k}"]) for k in ks), int(d["top1_index"]),
                                math.inf if err is None else float(err)))
    methods = tuple(dict.fromkeys(r.method for r in recs))
    recall = {m: {k: float(np.mean([r.hits[j] for r in recs if r.method == m])) for j, k in enumerate(ks)}
              for m in methods}
    nq = len({r.query_id for r in recs})
    return EvalResult(ks, float(threshold_m), nq, recall, tuple(recs))


def distance_intervals(result: EvalResult, split, baseline: str = "single") -> dict[str, Any]:
    """Recall and gain per distance bin with 95% paired-bootstrap intervals, ``n`` per bin, and the slope of
    each method's per-query gain against distance (one model: the groups are resampled)."""
    from ..study.analysis import Series, grouped, resample_for
    from ..study.per_query import GroupInfo, Study
    from .evaluate import hits_matrix
    from .stats import slope_estimate

    groups = tuple(GroupInfo.from_query_group(q) for q in split.queries)
    hits = {("model", m): hits_matrix(result, m)[None] for m in result.methods}
    study = Study(result.ks, (0,), {"sweep": groups}, {"sweep": hits})
    rs = resample_for(study, "sweep")
    col = np.array([g.distance_bin_m if g.distance_bin_m is not None else
                    (None if g.distance_m is None else int(round(g.distance_m))) for g in groups], dtype=object)
    series = [Series(m, "model", m) for m in result.methods]
    base = Series(baseline, "model", baseline)
    out = grouped(study, rs, "sweep", col, series, base)
    x = np.array([np.nan if v is None else float(v) for v in col])
    ok = np.isfinite(x)
    out["slope"] = {f"@{k}": {m: slope_estimate(study.get("sweep", "model", m, k),
                                                 study.get("sweep", "model", baseline, k), x, rs, ok).to_dict()
                              for m in result.methods if m != baseline} for k in result.ks}
    out["slope_units"] = "gain (recall fraction) per metre of inter-robot distance"
    return out


# --- covpr sweep ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepResult:
    """What ``covpr sweep`` computes: overall recall and recall / gain per distance bin."""

    result: EvalResult
    distance: GroupedRecall
    baseline: str


def sweep_markdown(s: SweepResult, title: str = "") -> str:
    g = s.distance
    lines = [f"# {title}" if title else "# Distance sweep", ""]
    fused = [m for m in g.recall if m != s.baseline]
    for j, k in enumerate(g.ks):
        lines += [f"## recall@{k} per inter-robot distance bin", "",
                  "| bin (m) | queries | " + " | ".join(g.recall) + " | " +
                  " | ".join(f"gain {m}" for m in fused) + " |",
                  "|" + "---|" * (2 + len(g.recall) + len(fused))]
        gains = g.gain(s.baseline) if s.baseline in g.recall else {}
        for i, v in enumerate(g.values):
            lines.append(f"| {v} | {g.counts[i]} | " + " | ".join(f"{g.recall[m][i, j]:.3f}" for m in g.recall)
                         + " | " + " | ".join(f"{gains[m][i, j]:+.3f}" for m in fused if m in gains) + " |")
        lines.append("")
    lines.append(f"Correct = a top-K database image within {s.result.threshold_m} m of the ego; gain = recall "
                 f"of the method minus recall of `{s.baseline}` on the same queries.")
    return "\n".join(lines) + "\n"


def sweep_checkpoint(checkpoint: str | os.PathLike, data_root: str | os.PathLike, methods: Sequence[str],
                     out_dir: str | os.PathLike, split: str = "test", threshold_m: float | None = None,
                     batch_size: int | None = None, baseline: str = "single",
                     device: str = "cpu", calibrate_on: str | os.PathLike | None = None) -> tuple[SweepResult, Path]:
    """Evaluate ``methods`` of one checkpoint on ``split`` and group by distance bin. Writes
    ``metrics.json`` / ``per_query.jsonl`` (the eval format), ``sweep.md``, ``gain_heatmap.png``,
    ``recall_vs_distance.png`` and, last and atomically, ``sweep.json``. Returns (result, sweep.json)."""
    from .. import plots
    from ..data.reader import open_split
    from ..errors import UsageError
    from .evaluate import evaluate_checkpoint, interval_records

    methods = tuple(methods)
    if baseline not in methods:
        methods = (baseline, *methods)
    out = Path(out_dir)
    res, _ = evaluate_checkpoint(checkpoint, data_root, methods, out, split=split, threshold_m=threshold_m,
                                 batch_size=batch_size, device=device, calibrate_on=calibrate_on)
    dist = distance_sweep(res)
    if not dist.values:
        raise UsageError(f"--data: {data_root} split {split!r} has no query group with collaborators; "
                         "a distance sweep needs collaborators (e.g. datasets/sweep.toml)")
    s = SweepResult(res, dist, baseline)
    write_atomic(out / SWEEP_MD, sweep_markdown(s, f"Distance sweep: {Path(str(checkpoint)).name} on {split}"))
    intervals = distance_intervals(res, open_split(data_root, split), baseline)
    gains = dist.gain(baseline)

    def trio(table):
        out_ = {}
        for m, byk in table.items():
            cols = [[(r["mean"], r["ci95"][0], r["ci95"][1]) for r in byk[f"@{k}"]] for k in res.ks]
            a = np.array(cols, dtype=float)          # (len_K, G, 3), None -> nan
            out_[m] = tuple(a[:, :, i].T for i in range(3))
        return out_

    if gains:
        plots.gain_heatmap(trio(intervals["gain"]), dist.values, dist.ks, out / "gain_heatmap.png")
    plots.recall_vs_distance(trio(intervals["recall"]), dist.values, dist.ks, out / "recall_vs_distance.png")
    doc = {"checkpoint": str(checkpoint), "data": str(data_root), "split": split, "baseline": baseline,
           "threshold_m": res.threshold_m, "num_queries": res.num_queries, "ks": list(res.ks),
           "overall": {m: {f"recall@{k}": v for k, v in r.items()} for m, r in res.recall.items()},
           "overall_intervals": interval_records(res, baseline),
           "distance": intervals,
           "plots": {"gain_heatmap": "gain_heatmap.png" if gains else None,
                     "recall_vs_distance": "recall_vs_distance.png"}}
    write_atomic(out / SWEEP_JSON, json.dumps(doc, indent=2) + "\n")
    return s, out / SWEEP_JSON
