"""The ``train-<run>`` stage of ``covpr bench`` (:func:`train_stage`): one model of one seed trained into
``OUT/runs/<run>/`` (resumed from ``last.pt`` after a kill), and what its stamp records of it, with
:func:`optimizer_steps` read from the run's log; with ``bench.single`` the single-agent model is instead
the given checkpoint taken as it is (:func:`taken_stage`)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from covpr_sim.records import write_atomic

from .bench_folder import BenchFolder
from .preset import RunSpec, config_sha256, single_checkpoint, training_config

INDOOR_CARD = Path(__file__).resolve().parents[2] / "docs" / "results" / "covpr_indoor" / "training.json"
"""The shipped model's card (scripts/pretrain_indoor.py): which segment and epoch it is, and how that stopped."""


def train_stage(folder: BenchFolder, spec: RunSpec, seed: int, *, log: Callable[[str], None],
                progress: bool) -> dict[str, Any]:
    from ..training.trainer import CKPT_DIR, SUMMARY_JSON, train

    if spec.label == "none" and folder.preset.bench.single:
        return taken_stage(folder, spec, seed)
    init = str(folder.run_dir(f"{spec.init}_s{seed}") / CKPT_DIR / "best.pt") if spec.init else ""
    match = None
    if spec.match:  # the equal-training control: exactly the epochs the controlled fusion model ran
        match = int(json.loads((folder.run_dir(f"{spec.match}_s{seed}") / SUMMARY_JSON).read_text())["epochs_run"])
    cfg = training_config(folder.preset, spec, seed, init, match)
    run = folder.run_dir(spec.name(seed))
    resume = (run / CKPT_DIR / "last.pt").is_file()
    if not resume and run.exists():
        shutil.rmtree(run)  # killed before its first epoch finished: nothing to keep
    run.mkdir(parents=True, exist_ok=True)
    if resume:
        log(f"  resuming {spec.name(seed)} from {CKPT_DIR}/last.pt")
    s = train(cfg, folder.data_dir(spec.role), run, resume=resume, progress=progress)
    init_run = f"{spec.init}_s{seed}" if spec.init else ""
    # the recipe shared by the seeds: an equal-training control's config before its epochs are matched
    # (the matched count is the outcome of this seed's fusion run, not part of the recipe)
    recipe = cfg if match is None else training_config(folder.preset, spec, seed, init)
    return {"label": spec.label, "fusion": spec.fusion, "seed": seed, "data": spec.role, "init": spec.init,
            "matches": spec.match or None,
            "epochs": s.epochs, "best_epoch": s.best_epoch, "best_val_recall@1": s.best_recall_at_1,
            "optimizer_steps": optimizer_steps(run), "stop_reason": s.stop_reason,
            "image_size": cfg.data.image_size, "weights": cfg.model.weights, "precision": cfg.train.precision,
            "train_queries": s.train_queries, "images_per_s": s.images_per_s,
            "config_sha256": config_sha256(cfg, init_run), "recipe_sha256": config_sha256(recipe, init_run, seed=False)}


def taken_stage(folder: BenchFolder, spec: RunSpec, seed: int) -> dict[str, Any]:
    """``bench.single``: the whole checkpoint becomes the seed's single-agent model as it is (written as the
    run's ``best.pt`` under the study's training config, so its evaluation settings are the study's), with
    0 optimizer steps in the study; the stop reason is the one its own training recorded."""
    from ..models.backbone import INDOOR_WEIGHTS
    from ..models.checkpoint import load_model_state
    from ..models.placenet import model_from_config
    from ..training.checkpoint import save_checkpoint
    from ..training.trainer import CKPT_DIR, SUMMARY_JSON
    from .per_query import sha256_file

    source = folder.preset.bench.single
    cfg = training_config(folder.preset, spec, seed, "")
    ck = single_checkpoint(folder.preset)
    model = model_from_config(cfg)
    load_model_state(model, ck)  # an fp16 file is cast to the model's fp32 here
    run = folder.run_dir(spec.name(seed))
    (run / CKPT_DIR).mkdir(parents=True, exist_ok=True)
    save_checkpoint(run / CKPT_DIR / "best.pt", cfg, model, ck.epoch, ck.best_recall, ck.best_epoch, ck.history)
    stop, pre = shipped_record() if source == INDOOR_WEIGHTS else (None, None)
    write_atomic(run / SUMMARY_JSON, json.dumps({"epochs_run": 0, "taken": source, "stopped": stop}, indent=2) + "\n")
    return {"label": spec.label, "fusion": "none", "seed": seed, "data": spec.role, "init": "", "matches": None,
            "epochs": 0, "best_epoch": None, "best_val_recall@1": None, "optimizer_steps": 0,  # no val in the study
            "stop_reason": stop, "pretraining_steps": pre, "taken": source, "taken_sha256": sha256_file(ck.path),
            "image_size": cfg.data.image_size, "weights": source, "precision": cfg.train.precision,
            "train_queries": 0, "images_per_s": 0.0,
            "config_sha256": config_sha256(cfg), "recipe_sha256": config_sha256(cfg, seed=False)}


def shipped_record() -> tuple[str | None, int | None]:
    """How the shipped model's own training stopped and the optimizer steps that made it, from its card
    (the segment it is), or None for what the card does not hold."""
    if not INDOOR_CARD.is_file():  # an installed package without the repository's docs
        return None, None
    card = json.loads(INDOOR_CARD.read_text())
    shipped = card.get("shipped") or {}
    seg = next((s for s in card.get("segments", []) if s.get("run_id") == shipped.get("run_id")), {})
    return seg.get("stopped"), shipped.get("optimizer_steps")


def optimizer_steps(run: Path) -> int:
    """Optimizer steps of a training run: its ``log.jsonl`` step lines (a resumed run's log keeps them)."""
    from ..training.trainer import LOG_JSONL

    n = 0
    with open(run / LOG_JSONL, encoding="utf-8") as f:
        for line in f:
            try:
                n += json.loads(line).get("event") == "step"
            except json.JSONDecodeError:  # a torn last line (a kill): not a step
                continue
    return n


__all__ = ["optimizer_steps", "shipped_record", "taken_stage", "train_stage"]
