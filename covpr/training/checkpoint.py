"""Writing checkpoints (the layout and the reader live in :mod:`covpr.models.checkpoint`)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

import torch

from covpr_sim.errors import naming

from ..config import RunConfig, config_to_dict
from ..models.checkpoint import KIND, VERSION, DatasetStamp


def save_checkpoint(path: str | os.PathLike, cfg: RunConfig, model: torch.nn.Module, epoch: int,
                    best_recall: float, best_epoch: int, history: list[dict[str, Any]],
                    dataset: DatasetStamp | None = None, train_state: dict[str, Any] | None = None) -> None:
    """Write atomically (temporary file + rename): a killed run never leaves a truncated checkpoint, and a
    failed write (a full disk) removes its temporary file before the error propagates, an OSError naming
    ``path`` (torch.save is handed an open file: given a path, it reports a full disk as a RuntimeError that
    names nothing)."""
    path = Path(path)
    data = {"kind": KIND, "version": VERSION, "config": config_to_dict(cfg), "model": model.state_dict(),
            "epoch": int(epoch), "best_recall": float(best_recall), "best_epoch": int(best_epoch),
            "history": history}
    if dataset is not None:
        data["dataset"] = {"name": dataset.name, "manifest_sha256": dataset.manifest_sha256}
    if train_state is not None:
        data["train_state"] = train_state
    tmp = path.with_name(path.name + ".tmp")
    try:
        with naming(path), open(tmp, "wb") as f:
            torch.save(data, f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
