"""Reading checkpoints: one ``.pt`` file holding the resolved config, the weights and, for resuming, the
training state. Evaluation and training both read checkpoints through this module; writing them is the
trainer's job (:mod:`covpr.training.checkpoint`).

Loaded with ``torch.load(..., weights_only=True)`` only (no pickled code runs), then every field is checked
before use (weights must be finite), so a crafted, damaged or diverged file is a
:class:`~covpr.errors.CheckpointError` naming the field. Layout::

    {"kind": "covpr-checkpoint", "version": 1, "config": {section: {key: value}}, "model": state_dict,
     "epoch": completed epochs, "best_recall": float, "best_epoch": int, "history": [...],
     "dataset": {"name": str, "manifest_sha256": str} (the dataset the weights were trained on; optional),
     "train_state": {"optimizer", "scheduler", "torch_rng", "numpy_rng", "hardest"} or absent}
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..config import RunConfig, config_from_dict
from ..errors import CheckpointError, ConfigError

KIND = "covpr-checkpoint"
VERSION = 1
TRAIN_STATE_KEYS = ("optimizer", "scheduler", "torch_rng", "numpy_rng", "hardest")


@dataclass(frozen=True)
class DatasetStamp:
    """The dataset a run trains on: its manifest's name and the sha256 of its ``manifest.json`` bytes."""

    name: str
    manifest_sha256: str


@dataclass(frozen=True)
class Checkpoint:
    """A checked checkpoint. ``model``: state dict (name -> tensor); ``epoch``: completed epochs;
    ``best_recall``: validation recall@1 of the best epoch (-1 = no validation yet); ``dataset``: None for
    checkpoints written before runs recorded their dataset; ``train_state``: None in weights-only files."""

    config: RunConfig
    model: dict[str, torch.Tensor]
    epoch: int
    best_recall: float
    best_epoch: int
    history: list[dict[str, Any]]
    dataset: DatasetStamp | None
    train_state: dict[str, Any] | None
    path: Path


def _int(path: Path, data: Mapping[str, Any], key: str, low: int) -> int:
    v = data.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise CheckpointError(f"{path}: {key} must be an integer >= {low}, got {v!r}")
    return v


def _check_train_state(path: Path, st: Any) -> dict[str, Any]:
    if not isinstance(st, Mapping):
        raise CheckpointError(f"{path}: train_state must be a table, got {type(st).__name__}")
    missing = [k for k in TRAIN_STATE_KEYS if k not in st]
    if missing:
        raise CheckpointError(f"{path}: train_state lacks {', '.join(missing)}")
    for k in ("optimizer", "scheduler"):
        if not isinstance(st[k], Mapping):
            raise CheckpointError(f"{path}: train_state.{k} must be a table")
    rng = st["torch_rng"]
    if not isinstance(rng, torch.Tensor) or rng.dtype != torch.uint8 or rng.dim() != 1:
        raise CheckpointError(f"{path}: train_state.torch_rng must be a 1-d uint8 tensor")
    try:
        state = json.loads(st["numpy_rng"])
        ok = isinstance(state, dict) and isinstance(state.get("bit_generator"), str)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise CheckpointError(f"{path}: train_state.numpy_rng must be a numpy bit-generator state as JSON")
    hardest = st["hardest"]
    if not isinstance(hardest, torch.Tensor) or hardest.dtype != torch.int64 or hardest.dim() != 2:
        raise CheckpointError(f"{path}: train_state.hardest must be a 2-d int64 tensor")
    return dict(st)


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read and check a checkpoint; any problem is a CheckpointError naming the file and the field.
    ``"covpr-indoor"`` names the shipped whole model (hash-checked, docs/covpr_indoor.md)."""
    from .backbone import INDOOR_WEIGHTS, indoor_checkpoint_path

    if str(path) == INDOOR_WEIGHTS and not Path(path).exists():
        path = indoor_checkpoint_path()
    path = Path(path)
    if not path.is_file():
        from covpr_sim.errors import why_missing

        why = why_missing(path)
        raise CheckpointError(f"{path}: {'no such checkpoint file' if why is None or why.startswith('no such') else why}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated, foreign or malicious file: torch's many error types
        raise CheckpointError(f"{path}: not a readable covpr checkpoint ({type(e).__name__})") from None
    if not isinstance(data, dict) or data.get("kind") != KIND:
        raise CheckpointError(f"{path}: not a covpr checkpoint (expected kind {KIND!r})")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')!r}, this code reads {VERSION}")
    if not isinstance(data.get("config"), Mapping):
        raise CheckpointError(f"{path}: config must be a table")
    try:
        cfg = config_from_dict(data["config"])
    except ConfigError as e:
        raise CheckpointError(f"{path}: its stored config is invalid ({e})") from None
    model = data.get("model")
    if not isinstance(model, Mapping) or not model or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()):
        raise CheckpointError(f"{path}: model must be a non-empty table of named tensors")
    bad = [k for k, v in model.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:  # a diverged run's weights: every descriptor would be NaN and every recall 0
        raise CheckpointError(f"{path}: weights {bad[0]!r}{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''} "
                              "hold NaN or infinite values (a diverged run?); use an earlier epoch's checkpoint")
    epoch = _int(path, data, "epoch", 0)
    best_epoch = _int(path, data, "best_epoch", -1)
    best = data.get("best_recall")
    if isinstance(best, bool) or not isinstance(best, (int, float)) or not (best == -1.0 or 0.0 <= best <= 1.0):
        raise CheckpointError(f"{path}: best_recall must be -1 (no validation) or a recall in [0, 1], got {best!r}")
    history = data.get("history", [])
    if not isinstance(history, list) or not all(isinstance(h, Mapping) for h in history):
        raise CheckpointError(f"{path}: history must be a list of tables")
    stamp = data.get("dataset")
    dataset = None
    if stamp is not None:
        if not (isinstance(stamp, Mapping) and isinstance(stamp.get("name"), str)
                and isinstance(stamp.get("manifest_sha256"), str)):
            raise CheckpointError(f"{path}: dataset must be a table with name and manifest_sha256")
        dataset = DatasetStamp(stamp["name"], stamp["manifest_sha256"])
    st = data.get("train_state")
    train_state = None if st is None else _check_train_state(path, st)
    return Checkpoint(cfg, dict(model), epoch, float(best), best_epoch, [dict(h) for h in history], dataset,
                      train_state, path)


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
