"""The ``report`` stage of ``covpr bench`` (:func:`report_stage`): the portable per-query files
(:func:`write_per_query`) and ``study.json`` (:func:`study_meta`, with :func:`dataset_meta`,
:func:`chance_recall` and :func:`machine_info`) gathered from the stages' folders, then the analysis and
report on them (:func:`covpr.study.merge.finish_report`)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from covpr_sim.config_loader import to_mapping
from covpr_sim.records import write_atomic

from ..machine import machine_info as _machine_info
from .bench_eval import eval_hit_rows
from .bench_folder import BenchFolder
from .layout import (
    CURVE_HITS,
    EXTRA_HITS,
    FORMAT,
    GATES_JSON,
    GROUPS_FILE,
    HITS_FILE,
    PER_QUERY_DIR,
    REPORT_MD,
    STUDY_JSON,
    VALUES,
    VALUES_FILE,
    VERSION,
)
from .preset import BenchPreset, RunSpec, training_config


# --- machine ------------------------------------------------------------------------------------------
def machine_info() -> str:
    return _machine_info(with_torch=True)


def report_stage(folder: BenchFolder, stage_names: Sequence[str], ran: Mapping[str, bool]) -> dict[str, Any]:
    """``stage_names``: every stage of the benchmark; ``ran``: stage -> ran on this call (for study.json)."""
    from .merge import finish_report
    from .per_query import RECORD_KEY, per_query_sha256

    write_per_query(folder)
    meta = study_meta(folder, stage_names, ran)
    meta[RECORD_KEY] = per_query_sha256(folder.out / PER_QUERY_DIR)  # what merge and rebuild check on read
    write_atomic(folder.out / STUDY_JSON, json.dumps(meta, indent=2, sort_keys=True) + "\n")
    finish_report(folder.out, [meta])
    return {"report": REPORT_MD}


def write_per_query(folder: BenchFolder) -> None:
    """``OUT/per_query/``: the groups of every evaluated dataset and each seed's hits (every evaluation's
    ``per_query.jsonl`` plus its extra hits), in the portable form of :mod:`covpr.study.per_query`."""
    from ..data.reader import open_split
    from .per_query import groups_of_split, read_jsonl_gz, write_jsonl_gz

    preset = folder.preset
    pq = folder.out / PER_QUERY_DIR
    pq.mkdir(exist_ok=True)
    ks = study_ks(preset)
    for role in preset.roles(test_only=True):
        write_jsonl_gz(pq / GROUPS_FILE.format(role=role), groups_of_split(open_split(folder.data_dir(role), "test")))
    for seed in preset.bench.seeds:
        rows: list[dict[str, Any]] = []
        values: list[dict[str, Any]] = []
        for spec, s in folder.runs:
            if s != seed:
                continue
            for role in spec.eval_roles(preset):
                d = folder.eval_dir(spec.name(s), role)
                rows += eval_hit_rows(d / "per_query.jsonl", role, s, spec.label, ks)
                if (d / EXTRA_HITS).is_file():
                    rows += read_jsonl_gz(d / EXTRA_HITS)
                if spec.label == "none" and (d / CURVE_HITS).is_file():
                    rows += read_jsonl_gz(d / CURVE_HITS)
                if (d / VALUES).is_file():
                    values += read_jsonl_gz(d / VALUES)
        rows.sort(key=lambda r: (r["dataset"], r["trained"], r["method"], r["group"]))
        write_jsonl_gz(pq / HITS_FILE.format(seed=seed), rows)
        values.sort(key=lambda r: (r["dataset"], r["trained"], r["name"], r["group"]))
        write_jsonl_gz(pq / VALUES_FILE.format(seed=seed), values)


def study_ks(preset: BenchPreset) -> tuple[int, ...]:
    return tuple(training_config(preset, RunSpec("none", "none"), preset.bench.seeds[0], "").eval.ks)


def study_meta(folder: BenchFolder, stage_names: Sequence[str], ran: Mapping[str, bool]) -> dict[str, Any]:
    """What the report needs besides the per-query files: preset, hashes, counts, training runs, stages."""
    from ..data.reader import open_split
    from .per_query import sha256_file

    p = folder.preset
    cfg0 = training_config(p, RunSpec("none", "none"), p.bench.seeds[0], "")
    thr = cfg0.eval.threshold_m
    datasets = {}
    for role in p.roles():
        test = role in p.roles(test_only=True)
        split = open_split(folder.data_dir(role), "test" if test else "train")
        datasets[role] = dataset_meta(split, thr, test)
        if test:
            datasets[role]["groups_sha256"] = sha256_file(folder.out / PER_QUERY_DIR / GROUPS_FILE.format(role=role))
    training = {}
    for spec, s in folder.runs:
        st = json.loads(folder.stamp(f"train-{spec.name(s)}").read_text())
        training[spec.name(s)] = {**st["info"], "wall_s": st["wall_s"], "curve": epoch_curve(folder.run_dir(spec.name(s)))}
    stages = {}
    for name in stage_names:
        path = folder.stamp(name)
        if path.is_file():
            stages[name] = {"wall_s": json.loads(path.read_text())["wall_s"], "skipped": not ran.get(name, False)}
    return {"format": FORMAT, "version": VERSION, "preset": p.name, "study_sha256": p.study_sha256(),
            "preset_resolved": to_mapping(p), "seeds": list(p.bench.seeds), "methods": list(p.methods),
            "ks": list(cfg0.eval.ks), "threshold_m": thr, "machine": machine_info(),
            "descriptor_dim": cfg0.model.num_clusters * (256 if cfg0.model.layer == "layer3" else 512)
            if cfg0.model.aggregator == "netvlad" else cfg0.model.gem_dim,
            "model": f"ResNet18 to {cfg0.model.layer} + NetVLAD K={cfg0.model.num_clusters}, "
                     f"{cfg0.data.image_size} px, weights {cfg0.model.weights}",
            "regime": {"weights": cfg0.model.weights, "image_size": cfg0.data.image_size,
                       "layer": cfg0.model.layer, "precision": cfg0.train.precision,
                       "pretraining_steps": next((v["pretraining_steps"] for v in training.values()
                                                  if v.get("pretraining_steps") is not None), None)},
            "training_schedule": {"single_epochs": 0 if p.bench.single else cfg0.train.epochs,
                                  "fine_tune_epochs": training_config(
                                      p, RunSpec("x", "none", "none", fine_tune=True), p.bench.seeds[0],
                                      "x.pt").train.epochs, "lr": cfg0.train.lr},
            "gates": {spec.name(s): json.loads((folder.run_dir(spec.name(s)) / GATES_JSON).read_text())
                      for spec, s in folder.runs if (folder.run_dir(spec.name(s)) / GATES_JSON).is_file()},
            "datasets": datasets, "training": training, "stages": stages,
            "wall_time_s": float(sum(v["wall_s"] for v in stages.values()))}


def epoch_curve(run: Path) -> list[dict[str, Any]]:
    """A trained run's per-epoch curve from its summary.json: epoch, train loss, val R@1/5/10 (empty for a
    model taken as it is, or a run without validation)."""
    from ..training.trainer import SUMMARY_JSON

    path = run / SUMMARY_JSON
    epochs = json.loads(path.read_text()).get("epochs", []) if path.is_file() else []
    return [{"epoch": e["epoch"], "loss": e["loss"],
             **{k: e.get(k) for k in ("val_recall@1", "val_recall@5", "val_recall@10")}} for e in epochs]


def dataset_meta(split, threshold_m: float, test: bool) -> dict[str, Any]:
    """A dataset's entry in study.json (``groups_sha256`` is added by the caller for test splits)."""
    man, dist = split.manifest, [d for g in split.queries for d in g.distance_m]
    return {"name": man.name, "spec_sha256": man.spec_sha256, "counts": man.counts, "test": test,
            "chance_recall@1": chance_recall(split, threshold_m) if test else None,
            "mean_distance_m": float(np.mean(dist)) if dist else None,
            "distance_range_m": [float(min(dist)), float(max(dist))] if dist else None}


def chance_recall(split, threshold_m: float) -> float:
    """Expected recall@1 of a database image drawn at random: mean over queries of the fraction of the
    database within ``threshold_m`` of the ego in the same scene."""
    if not len(split.queries):
        return 0.0
    fr = []
    for i in range(0, len(split.queries), 256):
        qp, qs = split.query_position[i:i + 256], split.query_scene[i:i + 256]
        same = qs[:, None] == split.db_scene[None, :]
        d = np.linalg.norm(qp[:, None, :] - split.db_position[None, :, :], axis=2)
        fr.append(((d <= threshold_m) & same).mean(axis=1))
    return float(np.concatenate(fr).mean())


__all__ = ["chance_recall", "dataset_meta", "epoch_curve", "machine_info", "report_stage", "study_ks", "study_meta",
           "write_per_query"]
