"""The evaluation stages of ``covpr bench``: ``eval-<run>-<role>`` (:func:`evaluate_stage`: every method of a
model on a dataset role's test split, with the gated methods' calibration, the compressed-descriptor hits,
the collaborator-subset and "why" rows) and ``curve-none_s<seed>-<role>`` (:func:`curve_stage`: the
quality curve over the single-agent run's epoch checkpoints), each writing ``OUT/evals/<run>/<role>/``."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from covpr_sim.records import write_atomic

from ..config import GATED_METHODS as GATED
from ..errors import ConfigError
from .bench_folder import BenchFolder
from .layout import (
    CURVE_HITS,
    CURVE_METHODS,
    CURVE_TRAINED,
    EXTRA_HITS,
    GATES_JSON,
    RANKED_NPZ,
    VALUES,
    WHY_ROLES,
)
from .preset import COMPRESSED, GATE_MODEL, BenchPreset, RunSpec, gate_calibration_roles


# --- evaluation ---------------------------------------------------------------------------------------
def load_model(run_dir: Path):
    from ..models.checkpoint import load_checkpoint
    from ..models.placenet import resolve_device
    from ..training.trainer import CKPT_DIR

    ck = load_checkpoint(run_dir / CKPT_DIR / "best.pt")
    _pin_threads(ck.config)
    model = _model_from_checkpoint(ck)
    model.to(resolve_device(ck.config.train.device))  # the device the preset trains on (paper: auto)
    return model, ck.config


def methods_for(preset: BenchPreset, spec: RunSpec) -> tuple[str, ...]:
    methods = preset.methods
    if spec.label != GATE_MODEL:
        methods = tuple(m for m in methods if m not in GATED)
    if spec.label.startswith("gem-"):
        methods = tuple(m for m in methods if m != "srf-cluster")  # no cluster blocks in a GeM descriptor
    return methods


def evaluate_stage(folder: BenchFolder, spec: RunSpec, seed: int, role: str) -> dict[str, Any]:
    from ..data.reader import open_split
    from ..evaluation.evaluate import evaluate_model, write_results
    from ..evaluation.retrieval import rank_method
    from .per_query import write_jsonl_gz

    preset = folder.preset
    name = spec.name(seed)
    model, cfg = load_model(folder.run_dir(name))
    split = open_split(folder.data_dir(role), "test")
    e = cfg.eval
    methods = methods_for(preset, spec)
    cal = gate_calibration(folder, name, model, cfg) if any(m in GATED for m in methods) else None
    res, desc = evaluate_model(model, split, methods, cfg.data.image_size, e.ks, e.threshold_m, e.batch_size,
                               e.reorder_depth, calibration=cal)
    keeps = res.keep
    out = folder.eval_dir(name, role)
    out.mkdir(parents=True, exist_ok=True)
    extra: list[dict[str, Any]] = []
    if role == "team" and desc.valid.shape[1] > 1:
        extra += _subset_hits(desc, split, methods, e, model, role, seed, spec.label, keeps)
    if role == "gibson_like" and preset.bench.share and spec.label in COMPRESSED and spec.fusion in methods:
        extra += compressed_hits(folder, model, cfg, desc, split, spec, seed)
    values: list[dict[str, Any]] = []
    if spec.label == "none" and role in WHY_ROLES and desc.valid.shape[1] > 1:
        extra_, values = _why_rows(desc, split, e, role, seed, spec.label)
        extra += extra_
    values += [{"dataset": role, "seed": int(seed), "trained": spec.label, "group": r.query_id,
                "name": f"fused:{r.method}", "value": r.fused} for r in res.per_query if r.fused is not None]
    write_jsonl_gz(out / EXTRA_HITS, extra)
    write_jsonl_gz(out / VALUES, values)
    if role == "gibson_like":
        shown = max(preset.bench.shown, 1)
        ranked = {m: rank_method(desc, m, shown, model.num_clusters, e.reorder_depth, gate=model.gate_params(),
                                 keep=keeps.get(m)) for m in methods}
        tmp = out / (RANKED_NPZ + ".tmp.npz")
        np.savez(tmp, **{m.replace("-", "_"): r for m, r in ranked.items()})
        os.replace(tmp, out / RANKED_NPZ)
    write_results(out, res, {"split": "test", "train_fusion": cfg.train.fusion, "run": name, "role": role,
                             "dataset": split.manifest.name},
                  title=f"{role}: test split, model {name}")
    return {"num_queries": res.num_queries, "recall@1": {m: r[e.ks[0]] for m, r in res.recall.items()}}


def gate_calibration(folder: BenchFolder, run: str, model, cfg):
    """The gates' parameters of one model, chosen on the calibration role's val split once and kept in
    ``OUT/runs/<run>/gates.json`` (every evaluation of the model uses the same)."""
    from covpr_sim.records import read_manifest

    from ..evaluation.gates import GateCalibration, calibrate_model, calibration_split

    path = folder.run_dir(run) / GATES_JSON
    if path.is_file():
        return GateCalibration.from_dict(json.loads(path.read_text()))
    roles = gate_calibration_roles(folder.preset)
    roots = [folder.data_dir(r) for r in roles if calibration_split(read_manifest(folder.data_dir(r))) == "val"]
    if not roots:
        raise ConfigError(f"datasets.{' / '.join(roles)}: the gated methods are calibrated on their val splits, "
                          "and none has val query groups")
    e = cfg.eval
    cal = calibrate_model(model, roots, "val", cfg.data.image_size, e.batch_size, e.threshold_m, e.range_noise_m)
    write_atomic(path, json.dumps(cal.to_dict(), indent=2) + "\n")
    return cal


def curve_stage(folder: BenchFolder, seed: int, role: str) -> dict[str, Any]:
    """Query-time methods on every epoch checkpoint of the seed's single-agent run (``none@e<epoch>``).
    The best epoch is the ``none`` model itself: its hits are taken from that model's evaluation of the
    role (``eval-none``, the same weights and settings) instead of being computed a second time."""
    from ..data.reader import open_split
    from ..evaluation.evaluate import evaluate_model, hits_matrix
    from ..models.checkpoint import load_checkpoint
    from ..training.trainer import CKPT_DIR
    from .per_query import hit_rows, write_jsonl_gz

    run = folder.run_dir(f"none_s{seed}") / CKPT_DIR
    split = open_split(folder.data_dir(role), "test")
    ids = [q.query_id for q in split.queries]
    methods = tuple(m for m in CURVE_METHODS if m in folder.preset.methods)
    rows: list[dict[str, Any]] = []
    epochs = sorted(run.glob("epoch_*.pt"))
    best = load_checkpoint(run / "best.pt").epoch
    done = folder.eval_dir(f"none_s{seed}", role) / "per_query.jsonl"
    for path in epochs:
        ck = load_checkpoint(path)
        if ck.epoch == best and done.is_file():
            ks = ck.config.eval.ks
            rows += [r for r in eval_hit_rows(done, role, seed, f"{CURVE_TRAINED}{best}", ks) if r["method"] in methods]
            continue
        _pin_threads(ck.config)
        model = _model_from_checkpoint(ck)
        e = ck.config.eval
        res, _ = evaluate_model(model, split, methods, ck.config.data.image_size, e.ks, e.threshold_m,
                                e.batch_size, e.reorder_depth)
        for m in methods:
            rows += hit_rows(role, seed, f"{CURVE_TRAINED}{ck.epoch}", m, ids, hits_matrix(res, m), e.ks)
    out = folder.eval_dir(f"none_s{seed}", role)
    out.mkdir(parents=True, exist_ok=True)
    write_jsonl_gz(out / CURVE_HITS, rows)
    return {"epochs": len(epochs)}


def compressed_hits(folder: BenchFolder, model, cfg, desc, split, spec: RunSpec, seed: int) -> list[dict[str, Any]]:
    """Hits of the model's own fusion method when collaborators send compressed descriptors (PCA fit on
    the training database of the main dataset, embedded with the same model)."""
    from ..evaluation import compression
    from ..evaluation.recall import hits_at_k
    from ..evaluation.retrieval import rank_method
    from .per_query import hit_rows

    e = cfg.eval
    train_db = compression.train_database_descriptors(model, folder.data_dir("gibson_like"), cfg.data.image_size,
                                                      e.batch_size)
    ids = [q.query_id for q in split.queries]
    rows: list[dict[str, Any]] = []
    codes = feasible_share_codes(folder.preset.bench.share, *train_db.shape)
    codecs = compression.fit_codecs(codes, train_db)
    for code in codes:
        shared = compression.compress_collaborators(desc, codecs[code])
        ranked = rank_method(shared, spec.fusion, max(e.ks), model.num_clusters, e.reorder_depth,
                             gate=model.gate_params())
        hits = hits_at_k(ranked, split.query_position, split.db_position, e.ks, e.threshold_m,
                         split.query_scene, split.db_scene)
        rows += hit_rows("gibson_like", seed, spec.label, f"{spec.fusion}|{code}", ids, hits, e.ks)
    return rows


def feasible_share_codes(codes: Sequence[str], num_train: int, dim: int) -> list[str]:
    """The share codes whose PCA can be fit on ``num_train`` training descriptors of ``dim`` dimensions (at
    most ``min(num_train - 1, dim)`` components); the others are left out of the curve and listed as not
    evaluated in the report."""
    from ..evaluation.compression import parse_share

    limit = min(num_train - 1, dim)
    return [c for c in codes if (parse_share(c).pca_dim or 0) <= limit]


def _pin_threads(cfg) -> None:
    """Evaluate with the thread count the model trained with (``train.num_threads``), as the training stage
    of the same process would have left it: a run resumed at an evaluation stage gives the same bytes as
    one that never stopped (thread counts round differently, :func:`covpr.training.trainer.pin_threads`)."""
    import torch

    from ..training.trainer import pin_threads

    pin_threads(cfg.train.num_threads or torch.get_num_threads())


def eval_hit_rows(path: Path, role: str, seed: int, trained: str, ks: Sequence[int]) -> list[dict[str, Any]]:
    """An evaluation's ``per_query.jsonl`` -> the lines of ``hits_s<seed>.jsonl.gz`` (trained label ``trained``)."""
    from ..evaluation.evaluate import read_per_query

    return [{"dataset": role, "seed": seed, "trained": trained, "method": r["method"], "group": r["query_id"],
             **{f"hit@{k}": int(bool(r["hits"][f"@{k}"])) for k in ks}} for r in read_per_query(path)]


def _model_from_checkpoint(ck):
    """The PlaceNet a checkpoint's stored config describes, with its weights."""
    from ..models.checkpoint import load_model_state
    from ..models.placenet import model_from_config

    model = model_from_config(ck.config)
    load_model_state(model, ck)
    return model


def _subset_hits(desc, split, methods, e, model, role, seed, label, keeps=None) -> list[dict[str, Any]]:
    """Per-query hits of the largest groups with only their first n collaborators used (n = 0..N_max):
    method names ``<method>@first<n>``; only the full groups get rows. ``keeps``: the gated methods' (Q, N)
    gates on the whole split (a collaborator's gate does not depend on the others)."""
    from ..evaluation.recall import hits_at_k
    from ..evaluation.retrieval import rank_method
    from .per_query import hit_rows

    n_max = desc.valid.shape[1] - 1
    full = np.flatnonzero(desc.valid.all(axis=1))
    sub = desc.take_queries(full)
    ids = [split.queries[i].query_id for i in full]
    rows: list[dict[str, Any]] = []
    for n in range(n_max + 1):
        valid = sub.valid.copy()
        valid[:, n + 1:] = False
        d = replace(sub, valid=valid)
        for m in methods:
            if m == "single":
                continue
            keep = None if m not in (keeps or {}) else keeps[m][full] * valid[:, 1:]  # bool gate or weight
            ranked = rank_method(d, m, max(e.ks), model.num_clusters, e.reorder_depth, gate=model.gate_params(),
                                 keep=keep)
            hits = hits_at_k(ranked, split.query_position[full], split.db_position, e.ks, e.threshold_m,
                             split.query_scene[full], split.db_scene)
            rows += hit_rows(role, seed, label, f"{m}@first{n}", ids, hits, e.ks)
    return rows


def _why_rows(desc, split, e, role: str, seed: int, label: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Why fusion helps or not: hits of the first collaborator's descriptor alone, judged at the ego's pose
    (method ``collab``), and ``c1`` = Y0 . Y1, the similarity that SRF's gate weighs it by."""
    from ..evaluation.recall import hits_at_k
    from ..evaluation.retrieval import retrieve
    from .per_query import hit_rows

    ids = [q.query_id for q in split.queries]
    has = desc.valid[:, 1]
    collab = np.where(has[:, None], desc.agents[:, 1], desc.agents[:, 0])
    ranked = retrieve(desc.database, collab, max(e.ks))[1]
    hits = hits_at_k(ranked, split.query_position, split.db_position, e.ks, e.threshold_m, split.query_scene,
                     split.db_scene)
    keep = np.flatnonzero(has)
    rows = hit_rows(role, seed, label, "collab", [ids[i] for i in keep], hits[keep], e.ks)
    c1 = (desc.agents[:, 0] * desc.agents[:, 1]).sum(axis=1)
    values = [{"dataset": role, "seed": int(seed), "trained": label, "group": ids[i], "name": "c1",
               "value": round(float(c1[i]), 6)} for i in keep]
    return rows, values


__all__ = ["compressed_hits", "curve_stage", "eval_hit_rows", "evaluate_stage", "feasible_share_codes",
           "gate_calibration", "load_model", "methods_for"]
