"""Checkpoints: one ``.pt`` file holding the resolved config, weights and (for resuming) the training state.

Loaded with ``torch.load(..., weights_only=True)`` only. Layout::

    {"kind": "covpr-checkpoint", "version": 1, "config": {section: {key: value}}, "model": state_dict,
     "epoch": completed epochs, "best_recall": float, "best_epoch": int, "history": [...],
     "train_state": {"optimizer", "scheduler", "torch_rng", "numpy_rng", "hardest"} or absent}
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..config import RunConfig, config_from_dict, config_to_dict
from ..errors import CheckpointError, ConfigError

KIND = "covpr-checkpoint"
VERSION = 1


@dataclass(frozen=True)
class Checkpoint:
    config: RunConfig
    model: dict[str, torch.Tensor]
    epoch: int
    best_recall: float
    best_epoch: int
    history: list[dict[str, Any]]
    train_state: dict[str, Any] | None
    path: Path


def save_checkpoint(path: str | os.PathLike, cfg: RunConfig, model: torch.nn.Module, epoch: int,
                    best_recall: float, best_epoch: int, history: list[dict[str, Any]],
                    train_state: dict[str, Any] | None = None) -> None:
    """Write atomically (temporary file + rename): a killed run never leaves a truncated checkpoint."""
    path = Path(path)
    data = {"kind": KIND, "version": VERSION, "config": config_to_dict(cfg), "model": model.state_dict(),
            "epoch": int(epoch), "best_recall": float(best_recall), "best_epoch": int(best_epoch),
            "history": history}
    if train_state is not None:
        data["train_state"] = train_state
    tmp = path.with_name(path.name + ".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path}: not a readable covpr checkpoint ({type(e).__name__})") from None
    if not isinstance(data, dict) or data.get("kind") != KIND:
        raise CheckpointError(f"{path}: not a covpr checkpoint (expected kind {KIND!r})")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')!r}, this code reads {VERSION}")
    try:
        cfg = config_from_dict(data["config"])
    except ConfigError as e:
        raise CheckpointError(f"{path}: its stored config is invalid ({e})") from None
    return Checkpoint(cfg, data["model"], int(data["epoch"]), float(data["best_recall"]), int(data["best_epoch"]),
                      list(data.get("history", [])), data.get("train_state"), path)


def check_model_matches(ckpt: Checkpoint, cfg: RunConfig) -> None:
    """The checkpoint's network must be the one ``cfg`` builds (layer, aggregator and its size)."""
    size = ("num_clusters",) if cfg.model.aggregator == "netvlad" else ("gem_dim",)
    for f in ("layer", "aggregator", *size):
        a, b = getattr(ckpt.config.model, f), getattr(cfg.model, f)
        if a != b:
            raise CheckpointError(f"{ckpt.path}: model.{f} is {a!r} in the checkpoint but {b!r} in the config")


FUSION_PREFIX = "fusion_gate."
"""State-dict prefix of a fusion's own parameters (srf-learned's gate)."""


def load_model_state(model: torch.nn.Module, ckpt: Checkpoint, fusion_params: str = "load") -> None:
    """Load the checkpoint's weights strictly. ``fusion_params = "init"`` (``train.init_from``): the fusion's
    own parameters are not carried over, the model keeps its initial ones (a single-agent checkpoint has none)."""
    state = ckpt.model
    if fusion_params == "init":
        own = {k: v for k, v in model.state_dict().items() if k.startswith(FUSION_PREFIX)}
        state = {**{k: v for k, v in state.items() if not k.startswith(FUSION_PREFIX)}, **own}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise CheckpointError(f"{ckpt.path}: weights do not fit the model ({first[1].strip() if len(first) > 1 else e})") from None
