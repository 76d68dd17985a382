"""A study's per-query files and study.json written directly (no datasets, no training), for the analysis,
report and merge tests: ``gibson_like`` groups in 12 buildings, a ``sweep`` in 9 whose SRF gain is a known
step (+0.25 within 1.5 m, 0 from 3 m on), and a positive ``control`` (ego degraded) where SRF gains +0.4.
With ``gates``, two gated methods of the single-agent model: ``srf-range``, which fuses exactly the near groups
(SRF's gain there, single elsewhere), and ``srf-tau``, which fuses half of every bin and loses 20% of the far
groups' hits; with their ``fused:<method>`` values."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from covpr.study.layout import FORMAT, STUDY_JSON, VERSION
from covpr.study.per_query import GroupInfo, write_jsonl_gz
from covpr.study.preset import BenchPreset
from covpr_sim.config_loader import to_mapping

KS = (1, 5, 10)


def _groups(name: str, buildings: int, per: int, bins=None) -> list[GroupInfo]:
    out = []
    for b in range(buildings):
        for i in range(per):
            dist = None if bins is None else float(bins[i % len(bins)])
            out.append(GroupInfo(f"{name}_{b}_{i}", f"test_{b}", 2, distance_m=dist if dist else 0.8,
                                 distance_bin_m=dist, overlap=0.5))
    return out


def write_study(out: Path, seeds=(0, 1, 2), rng_seed: int = 0, gates: bool = False) -> Path:
    """per_query/ and study.json of a finished run of ``seeds`` in ``out``; returns ``out``."""
    pq = out / "per_query"
    pq.mkdir(parents=True, exist_ok=True)
    groups = {"gibson_like": _groups("g", 12, 25), "sweep": _groups("s", 9, 30, bins=(1, 2, 3, 5, 8, 12)),
              "control": [GroupInfo(**{**g.__dict__, "ego_degraded": True}) for g in _groups("c", 12, 10)]}
    for d, gs in groups.items():
        write_jsonl_gz(pq / f"groups_{d}.jsonl.gz", [g.__dict__ for g in gs])
    for s in seeds:
        srng = np.random.default_rng(1000 * rng_seed + s)
        rows = []
        values: list[dict] = []
        for d, gs in groups.items():
            q = len(gs)
            latent = np.random.default_rng(rng_seed).random(q)               # shared by the seeds
            single = (0.6 * latent + 0.4 * srng.random(q)) < 0.55
            near = np.array([(g.distance_bin_m or 0.8) <= 1.5 for g in gs])
            win = srng.random(q) < np.where(near, 0.5 if d != "control" else 0.8, 0.0)
            srf = single | win
            avg = single | (srng.random(q) < 0.05)
            reorder = single & (srng.random(q) > 0.1)
            series = [("none", "single", single), ("srf", "srf", srf), ("none", "srf", srf), ("avg", "avg", avg),
                      ("none", "reorder", reorder)]
            if gates:
                far = np.array([(g.distance_bin_m or 0.8) >= 3 for g in gs])
                series += [("none", "srf-range", single | (win & near)),
                           ("none", "srf-tau", (single | win) & ~(far & (srng.random(q) < 0.2)))]
                values += [{"dataset": d, "seed": s, "trained": "none", "group": g.group, "name": f"fused:{m}",
                            "value": v} for i, g in enumerate(gs)
                           for m, v in (("srf-range", float(near[i])), ("srf-tau", 0.5))]
            for trained, method, h in series:
                for g, hit in zip(gs, h, strict=True):
                    rows.append({"dataset": d, "seed": s, "trained": trained, "method": method, "group": g.group,
                                 **{f"hit@{k}": int(hit) for k in KS}})
        rows.sort(key=lambda r: (r["dataset"], r["trained"], r["method"], r["group"]))
        write_jsonl_gz(pq / f"hits_s{s}.jsonl.gz", rows)
        if gates:
            values.sort(key=lambda r: (r["dataset"], r["trained"], r["name"], r["group"]))
            write_jsonl_gz(pq / f"values_s{s}.jsonl.gz", values)
    from covpr.study.per_query import RECORD_KEY, per_query_sha256, sha256_file

    preset = to_mapping(BenchPreset(name="synthetic"))
    preset["bench"]["bootstrap"] = 2000
    meta = {"format": FORMAT, "version": VERSION, "preset": "synthetic", "study_sha256": "ab" * 32,
            "preset_resolved": preset, "seeds": list(seeds),
            "methods": ["single", "avg", "reorder", "srf", *(("srf-tau", "srf-range") if gates else ())],
            "ks": list(KS), "threshold_m": 1.5, "machine": "test", "model": "ResNet18 to layer3 + NetVLAD K=32, "
            "32 px, weights none", "regime": {"weights": "none", "image_size": 32},
            "training_schedule": {"single_epochs": 1, "fine_tune_epochs": 1, "lr": 1e-4},
            "datasets": {d: {"name": d, "spec_sha256": "cd" * 32, "counts": {"test": {"database": 100}}, "test": True,
                             "chance_recall@1": 0.01, "mean_distance_m": None, "distance_range_m": None,
                             "groups_sha256": sha256_file(pq / f"groups_{d}.jsonl.gz")} for d in groups},
            "training": {f"{t}_s{s}": {"label": t, "seed": s, "fusion": t if t != "none" else "none", "data":
                                       "gibson_like", "epochs": 1, "best_val_recall@1": 0.5, "images_per_s": 1.0,
                                       "wall_s": 1.0, "recipe_sha256": t * 8, "optimizer_steps": 100,
                                       "stop_reason": "plateau"}
                         for s in seeds for t in ("none", "srf", "avg")},
            "stages": {"report": {"wall_s": 1.0, "skipped": False}}, "wall_time_s": 1.0,
            RECORD_KEY: per_query_sha256(pq)}  # what a real run records (covpr/study/stages.py)
    (out / STUDY_JSON).write_text(json.dumps(meta))
    return out
