"""The ``train-<run>`` stage of ``covpr bench`` (:func:`train_stage`): one model of one seed trained into
``OUT/runs/<run>/`` (resumed from ``last.pt`` after a kill), and what its stamp records of it, with
:func:`optimizer_steps` read from the run's log."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .bench_folder import BenchFolder
from .preset import RunSpec, config_sha256, training_config


def train_stage(folder: BenchFolder, spec: RunSpec, seed: int, *, log: Callable[[str], None],
                progress: bool) -> dict[str, Any]:
    from ..training.trainer import CKPT_DIR, SUMMARY_JSON, train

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


__all__ = ["optimizer_steps", "train_stage"]
