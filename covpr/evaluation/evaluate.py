"""Evaluate every method on one split and write ``metrics.json``, ``metrics.md`` and ``per_query.jsonl``.

:func:`evaluate_descriptors` works from :class:`~covpr.evaluation.descriptors.Descriptors`, so analyses
(distance sweep, team-size sweep, conditions) re-use one embedding; :func:`group_recall` groups the
per-query records by any key, e.g. ``lambda r: r.condition.get("distance_bin_m")``.
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from covpr_sim.records import dumps, write_atomic

from ..data.reader import DatasetSplit
from ..data.torch_data import SplitImages
from ..errors import UsageError
from ..models.fusion import GATED, GateParams
from .descriptors import Descriptors, compute_descriptors
from .gates import GateCalibration, check_calibration, fused_fraction, keep_mask
from .recall import hits_at_k
from .retrieval import rank_method

METRICS_JSON = "metrics.json"
METRICS_MD = "metrics.md"
PER_QUERY_JSONL = "per_query.jsonl"


@dataclass(frozen=True)
class QueryResult:
    """One query under one method.

    hits         : one bool per K of ``EvalResult.ks``: a correct item within the top K.
    distance_m   : (N,) ego-to-collaborator distances, metres (from the dataset).
    top1_error_m : distance of the top-1 item to the ego position, metres (inf if another scene).
    fused        : a gated method's share of the group's collaborators it fused (None for other methods).
    """

    query_id: str
    scene_id: str
    method: str
    num_agents: int
    distance_m: tuple[float, ...]
    condition: Mapping[str, Any]
    hits: tuple[bool, ...]
    top1_index: int
    top1_error_m: float
    fused: float | None = None

    def to_dict(self, ks: Sequence[int]) -> dict[str, Any]:
        extra = {} if self.fused is None else {"fused": self.fused}
        return {"query_id": self.query_id, "scene_id": self.scene_id, "method": self.method,
                "num_agents": self.num_agents, "distance_m": list(self.distance_m),
                "condition": dict(self.condition), "hits": {f"@{k}": h for k, h in zip(ks, self.hits, strict=True)},
                "top1_index": self.top1_index,
                "top1_error_m": None if not np.isfinite(self.top1_error_m) else self.top1_error_m, **extra}


@dataclass(frozen=True)
class EvalResult:
    """recall : method -> {K: recall in [0, 1]}; per_query : one record per (query, method)."""

    ks: tuple[int, ...]
    threshold_m: float
    num_queries: int
    recall: Mapping[str, Mapping[int, float]]
    per_query: tuple[QueryResult, ...] = field(repr=False)
    calibration: GateCalibration | None = None
    """The gates' parameters when a gated method was evaluated."""
    keep: Mapping[str, np.ndarray] = field(default_factory=dict, repr=False)
    """Gated method -> its (Q, N) bool gate (True = collaborator n fused)."""

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(self.recall)


def evaluate_descriptors(desc: Descriptors, split: DatasetSplit, methods: Sequence[str],
                         ks: Sequence[int] = (1, 5, 10), threshold_m: float = 1.5,
                         num_clusters: int | None = None, reorder_depth: int = 25,
                         gate: GateParams | None = None, calibration: GateCalibration | None = None) -> EvalResult:
    """Rank, score and record every query of ``split`` under every method (descriptors already computed).
    num_clusters: NetVLAD's K (srf-cluster); gate: srf-learned's (``PlaceNet.gate_params()``); calibration:
    the gated methods' parameters (:mod:`covpr.evaluation.gates`, required when one is evaluated).

    A collaborator whose descriptor is not finite is dropped (treated as padding) for every method, so a gate
    that never opens still equals ``single``; a non-finite database or ego descriptor is a UsageError (no
    ranking of NaN is a result)."""
    check_calibration(calibration, methods)
    desc = desc.without_nonfinite_collaborators()
    problem = desc.nonfinite_problem()
    if problem is not None:
        raise UsageError(f"descriptors: {problem}; no recall can be computed from them (diverged or broken weights?)")
    ks = tuple(int(k) for k in ks)
    kmax = max(ks)
    recall: dict[str, dict[int, float]] = {}
    records: list[QueryResult] = []
    keeps: dict[str, np.ndarray] = {}
    for method in methods:
        keep = keep_mask(method, desc, split, calibration, threshold_m) if method in GATED else None
        if keep is not None:
            keeps[method] = keep
        fused = None if keep is None else fused_fraction(keep, desc.valid[:, 1:])
        ranked = rank_method(desc, method, kmax, num_clusters, reorder_depth, gate, keep)
        hits = hits_at_k(ranked, split.query_position, split.db_position, ks, threshold_m,
                         split.query_scene, split.db_scene)
        recall[method] = {k: float(hits[:, j].mean()) if len(hits) else 0.0 for j, k in enumerate(ks)}
        top = ranked[:, 0]
        for i, g in enumerate(split.queries):
            t = int(top[i])
            same = t >= 0 and split.db_scene[t] == split.query_scene[i]
            err = float(np.linalg.norm(split.db_position[t] - split.query_position[i])) if same else float("inf")
            f = None if fused is None or not np.isfinite(fused[i]) else round(float(fused[i]), 6)
            records.append(QueryResult(g.query_id, g.scene_id, method, len(g.agents), tuple(g.distance_m),
                                       dict(g.condition), tuple(bool(h) for h in hits[i]), t, err, f))
    return EvalResult(ks, float(threshold_m), len(split.queries), recall, tuple(records),
                      calibration if keeps else None, keeps)


def evaluate_model(model: torch.nn.Module, split: DatasetSplit, methods: Sequence[str], image_size: int,
                   ks: Sequence[int] = (1, 5, 10), threshold_m: float = 1.5, batch_size: int = 32,
                   reorder_depth: int = 25, images: SplitImages | None = None,
                   calibration: GateCalibration | None = None) -> tuple[EvalResult, Descriptors]:
    """Embed ``split`` with ``model`` (collaborators only when a method needs them) and evaluate."""
    ego_only = all(m == "single" for m in methods)
    desc = compute_descriptors(model, split, image_size, batch_size, images, ego_only=ego_only)
    res = evaluate_descriptors(desc, split, methods, ks, threshold_m, model.num_clusters, reorder_depth,
                               gate=model.gate_params(), calibration=calibration)
    return res, desc


def group_recall(per_query: Sequence[QueryResult], key: Callable[[QueryResult], Hashable],
                 ks: Sequence[int]) -> dict[tuple[str, Hashable], dict[int, float]]:
    """(method, key(record)) -> {K: recall} over the records of that group."""
    groups: dict[tuple[str, Hashable], list[tuple[bool, ...]]] = defaultdict(list)
    for r in per_query:
        groups[(r.method, key(r))].append(r.hits)
    return {g: {k: float(np.mean([h[j] for h in hs])) for j, k in enumerate(ks)} for g, hs in groups.items()}


def hits_matrix(result: EvalResult, method: str) -> np.ndarray:
    """(Q, len_K) bool hits of one method, in the split's query order."""
    rows = [r.hits for r in result.per_query if r.method == method]
    return np.array(rows, bool).reshape(len(rows), len(result.ks))


def interval_records(result: EvalResult, baseline: str = "single",
                     num_resamples: int | None = None) -> dict[str, dict[str, Any]]:
    """method -> {"ci95": {"recall@K": [lo, hi]}, "n", "gain@K": {"mean", "ci95", "p_value", "n"}} (gains vs
    ``baseline`` when it was evaluated): paired bootstrap over the queries of this one model."""
    from .stats import NUM_RESAMPLES, Resample, gain_estimate, recall_estimate

    rs = Resample.draw(1, result.num_queries, num_resamples or NUM_RESAMPLES, rng=0)
    hits = {m: hits_matrix(result, m).T[:, None, :] for m in result.methods}   # (len_K, 1, Q)
    out = {}
    for m, h in hits.items():
        rec: dict[str, Any] = {"n": result.num_queries,
                               "ci95": {f"recall@{k}": list(recall_estimate(h[j], rs).to_dict()["ci95"])
                                        for j, k in enumerate(result.ks)}}
        if baseline in hits and m != baseline:
            for j, k in enumerate(result.ks):
                rec[f"gain@{k}"] = gain_estimate(h[j], hits[baseline][j], rs).to_dict()
        out[m] = rec
    return out


def metrics_dict(result: EvalResult, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``metrics.json`` content: ``{"methods": {m: {"recall@K": ..., "error@K": ..., "ci95": {"recall@K":
    [lo, hi]}, "n": Q, "gain@K": {"mean", "ci95", "p_value", "n"}}}, "threshold_m", "num_queries", "ks",
    ...extra}``: 95% paired-bootstrap intervals over the queries, gains against ``single`` (when evaluated)
    with the exact sign-flip p-value, which for one model is the exact McNemar test (see
    :mod:`covpr.evaluation.stats`)."""
    ci = interval_records(result) if result.num_queries else {}
    methods = {m: {**{f"recall@{k}": v for k, v in r.items()}, **{f"error@{k}": 1.0 - v for k, v in r.items()},
                   **ci.get(m, {})} for m, r in result.recall.items()}
    out = {"methods": methods, "threshold_m": result.threshold_m, "num_queries": result.num_queries,
           "ks": list(result.ks), "per_query": PER_QUERY_JSONL}
    out.update(extra or {})
    return out


def markdown_table(result: EvalResult, title: str = "") -> str:
    k1 = result.ks[0]
    ci = interval_records(result) if result.num_queries else {}
    head = "| method | " + " | ".join(f"R@{k}" for k in result.ks) + f" | R@{k1} 95% interval | gain@{k1} vs single | " + \
        " | ".join(f"err@{k}" for k in result.ks) + " |"
    lines = [title, ""] if title else []
    lines += [head, "|" + "---|" * (3 + 2 * len(result.ks))]
    for m, r in result.recall.items():
        c = ci.get(m, {})
        lo, hi = c.get("ci95", {}).get(f"recall@{k1}", (math.nan, math.nan))
        g = c.get(f"gain@{k1}")
        gain = "" if not g or g["mean"] is None else \
            f"{g['mean']:+.3f} [{g['ci95'][0]:+.2f}, {g['ci95'][1]:+.2f}] p={g['p_value']:.2g}"
        lines.append(f"| {m} | " + " | ".join(f"{r[k]:.3f}" for k in result.ks) + f" | [{_n(lo)}, {_n(hi)}] | {gain} | "
                     + " | ".join(f"{1 - r[k]:.3f}" for k in result.ks) + " |")
    lines.append("")
    lines.append(f"{result.num_queries} queries; correct = a top-K item within {result.threshold_m} m of the ego; "
                 "intervals: 95% bootstrap over the queries, gains paired with an exact McNemar p-value "
                 "(the sign-flip test of one model).")
    return "\n".join(lines) + "\n"


def _n(v: float | None) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.2f}"


def write_results(out_dir: str | os.PathLike, result: EvalResult, extra: Mapping[str, Any] | None = None,
                  title: str = "") -> Path:
    """Write per_query.jsonl, metrics.md, then metrics.json (last, atomically). Returns metrics.json."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = "".join(dumps(r.to_dict(result.ks)) + "\n" for r in result.per_query)
    write_atomic(out / PER_QUERY_JSONL, lines)
    write_atomic(out / METRICS_MD, markdown_table(result, title))
    write_atomic(out / METRICS_JSON, json.dumps(metrics_dict(result, extra), indent=2, sort_keys=False) + "\n")
    return out / METRICS_JSON


def read_per_query(path: str | os.PathLike) -> list[dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def evaluate_checkpoint(checkpoint: str | os.PathLike, data_root: str | os.PathLike, methods: Sequence[str],
                        out_dir: str | os.PathLike, split: str = "test", threshold_m: float | None = None,
                        batch_size: int | None = None, device: str = "cpu",
                        share: str | None = None, calibrate_on: str | os.PathLike | None = None
                        ) -> tuple[EvalResult, Path]:
    """Load a checkpoint (its stored config builds the model), evaluate ``methods`` on ``split`` and write
    the results. Any method works with any checkpoint (cross-evaluation); ``train_fusion`` is recorded.

    share: a :mod:`covpr.evaluation.compression` spec (e.g. "pca256-int8"): collaborators' descriptors are
    encoded and decoded before fusion, with the codec fit on the train split's database of ``data_root``.
    calibrate_on: the dataset whose val split (else train split) calibrates the gated methods (default
    ``data_root``; :mod:`covpr.evaluation.gates`), never the evaluated split."""
    from ..data.reader import open_split
    from ..errors import CheckpointError
    from ..models.checkpoint import load_checkpoint, load_model_state
    from ..models.placenet import model_from_config, resolve_device
    from .compression import compress_collaborators, fit_share_codec, parse_share

    if threshold_m is not None and not threshold_m > 0:
        raise UsageError(f"--threshold-m: must be > 0, got {threshold_m}")
    if batch_size is not None and batch_size <= 0:
        raise UsageError(f"--batch-size: must be > 0, got {batch_size}")
    spec = parse_share(share) if share is not None else None
    ck = load_checkpoint(checkpoint)
    cfg = ck.config
    if cfg.model.aggregator != "netvlad" and "srf-cluster" in methods:
        raise UsageError(f"--methods: srf-cluster needs NetVLAD cluster blocks, but {checkpoint} has "
                         f"model.aggregator = {cfg.model.aggregator}; leave srf-cluster out")
    model = model_from_config(cfg)
    load_model_state(model, ck)
    model.to(resolve_device(device))
    data = open_split(data_root, split)
    e = cfg.eval
    thr = e.threshold_m if threshold_m is None else float(threshold_m)
    bs = batch_size or e.batch_size
    codec = fit_share_codec(spec, model, data_root, cfg.data.image_size, bs) if spec is not None else None
    ego_only = all(m == "single" for m in methods) and not (codec is not None and codec.spec.ego)
    raw = compute_descriptors(model, data, cfg.data.image_size, bs, ego_only=ego_only)
    problem = raw.nonfinite_problem(collaborators=True)
    if problem is not None:  # weights that overflow: every recall would be a silent 0
        raise CheckpointError(f"{checkpoint}: its weights give non-finite descriptors on {split!r} ({problem}); "
                              "evaluate an earlier epoch's checkpoint")
    desc = compress_collaborators(raw, codec)
    cal = None
    if any(m in GATED for m in methods):
        from covpr_sim.records import read_manifest

        from .gates import calibrate_model, calibration_split

        cal_root = calibrate_on or data_root
        cal_manifest = read_manifest(cal_root)
        cal_split = calibration_split(cal_manifest)
        if not (cal_manifest.counts.get(cal_split) or {}).get("queries"):
            raise UsageError(f"--calibrate-on: {cal_root} has no val or train query groups to calibrate the gates "
                             "on; pass a dataset that has (e.g. the one the model was trained on)")
        if (cal_split == split and Path(cal_root).resolve() == Path(data_root).resolve()) or cal_split == "test":
            raise UsageError(f"--methods: the gates would be calibrated on the evaluated {split!r} split; "
                             "evaluate another split or pass --calibrate-on DATASET")
        cal = calibrate_model(model, cal_root, cal_split, cfg.data.image_size, bs, thr, e.range_noise_m)
    res = evaluate_descriptors(desc, data, methods, e.ks, thr, model.num_clusters, e.reorder_depth,
                               gate=model.gate_params(), calibration=cal)
    extra = {"split": split, "train_fusion": cfg.train.fusion, "checkpoint": str(checkpoint),
             "checkpoint_epoch": ck.epoch, "dataset": data.manifest.name,
             "model": {"layer": cfg.model.layer, "aggregator": cfg.model.aggregator,
                       "num_clusters": cfg.model.num_clusters, "descriptor_dim": model.output_dim,
                       "image_size": cfg.data.image_size}}
    if spec is not None:
        extra["share"] = {"spec": spec.text, "bytes_per_message": codec.bytes_per_message if codec else 4 * model.output_dim,
                          "full_bytes": 4 * model.output_dim, "values": codec.values if codec else model.output_dim,
                          "code": spec.code, "ego": "compressed" if spec.ego else "full",
                          "fit_on": "train database of the same dataset" if spec.needs_fit else "nothing (no fit)"}
    if cal is not None:
        extra["gates"] = cal.to_dict()
    if "srf-learned" in methods:  # the gate it ran with: trained, or srf's initial one (cross-evaluation)
        g = model.gate_params()
        extra["srf_learned_gate"] = {"a": g.a, "b": g.b, "trained": model.fusion_gate is not None}
    title = f"{split} split, trained with fusion = {cfg.train.fusion}"
    if spec is not None:
        title += f", collaborators share {spec.text} ({extra['share']['bytes_per_message']} bytes per message)"
    path = write_results(out_dir, res, extra, title=title)
    return res, path
