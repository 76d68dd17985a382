"""Writing checkpoints (the layout and the reader live in :mod:`covpr.models.checkpoint`)."""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path
from typing import Any

import torch

from covpr_sim.errors import naming

from ..config import RunConfig, config_to_dict
from ..models.checkpoint import KIND, VERSION, DatasetStamp

TMP_SUFFIX = ".tmp"
"""Temporary checkpoint files end with this (``last.pt.tmp``); a run killed while writing one leaves it
behind, and :func:`covpr.training.trainer.killed_before_first_epoch` accepts it."""


def save_checkpoint(path: str | os.PathLike, cfg: RunConfig, model: torch.nn.Module, epoch: int,
                    best_recall: float, best_epoch: int, history: list[dict[str, Any]],
                    dataset: DatasetStamp | None = None, train_state: dict[str, Any] | None = None) -> None:
    """Write atomically: the checkpoint is serialised in memory, then written to the temporary sibling
    ``NAME.tmp``, fsynced and renamed, so a killed run never leaves a truncated checkpoint under its name. A
    failed write (a full disk) removes its temporary file and raises an OSError naming ``path``: torch.save
    never sees the disk (handed a file that fails mid-write, it raises ``RuntimeError: [enforce fail at
    inline_container.cc]`` naming nothing, or the OSError, depending on where the disk filled)."""
    path = Path(path)
    data = {"kind": KIND, "version": VERSION, "config": config_to_dict(cfg), "model": model.state_dict(),
            "epoch": int(epoch), "best_recall": float(best_recall), "best_epoch": int(best_epoch),
            "history": history}
    if dataset is not None:
        data["dataset"] = {"name": dataset.name, "manifest_sha256": dataset.manifest_sha256}
    if train_state is not None:
        data["train_state"] = train_state
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        with naming(path):
            buf = io.BytesIO()
            torch.save(data, buf)
            with open(tmp, "wb") as f:
                f.write(buf.getbuffer())
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
