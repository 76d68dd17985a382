"""Embedding a split: database descriptors and per-agent query descriptors, computed once.

Groups of different team sizes share one padded array with a validity mask, so every method (and later
sweeps over distance or team size) works from the same descriptors without re-embedding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..data.reader import DatasetSplit
from ..data.torch_data import SplitImages, load_split_images
from ..models.precision import autocast, prepare_images


@dataclass(frozen=True)
class Descriptors:
    """database : (Ndb, D) float32 unit rows, row i = split.database[i].
    agents   : (Q, N_max + 1, D) float32, agents[q, 0] = ego; zero rows where padded.
    valid    : (Q, N_max + 1) bool, False = padding (valid[:, 0] is always True).
    """

    database: np.ndarray
    agents: np.ndarray
    valid: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.database.shape[1])

    def take_queries(self, index: np.ndarray) -> Descriptors:
        return Descriptors(self.database, self.agents[index], self.valid[index])

    def without_nonfinite_collaborators(self) -> Descriptors:
        """These descriptors with every collaborator whose descriptor holds NaN or infinity marked invalid
        (and zeroed), as if it had sent nothing: one bad message must not turn the fused descriptor, and with
        it every fused method and gate, into NaN. The egos and the database are left as they are (see
        :meth:`nonfinite_problem`)."""
        bad = self.valid & ~np.isfinite(self.agents).all(axis=2)  # (Q, N_max + 1)
        bad[:, 0] = False
        if not bad.any():
            return self
        agents = self.agents.copy()
        agents[bad] = 0.0
        return Descriptors(self.database, agents, self.valid & ~bad)

    def nonfinite_problem(self, collaborators: bool = False) -> str | None:
        """None when every database row and every ego descriptor (and, with ``collaborators``, every valid
        collaborator's) is finite; else what is not, in words ("3 of 40 database descriptors hold NaN or
        infinite values, ...")."""
        parts = []
        db = ~np.isfinite(self.database).all(axis=1)
        if db.any():
            parts.append(f"{int(db.sum())} of {len(db)} database descriptors")
        ego = ~np.isfinite(self.agents[:, 0]).all(axis=1)
        if ego.any():
            parts.append(f"{int(ego.sum())} of {len(ego)} ego descriptors")
        if collaborators:
            co = self.valid[:, 1:] & ~np.isfinite(self.agents[:, 1:]).all(axis=2)
            if co.any():
                parts.append(f"{int(co.sum())} of {int(self.valid[:, 1:].sum())} collaborator descriptors")
        return None if not parts else ", ".join(parts) + " hold NaN or infinite values"


@torch.no_grad()
def embed(model: torch.nn.Module, images: torch.Tensor, batch_size: int = 32, precision: str = "fp32",
          rows: torch.Tensor | None = None) -> torch.Tensor:
    """uint8 (M, 3, S, S) -> (M, D) float32 descriptors, in eval mode (BatchNorm running statistics).

    rows      : optional (R,) int64 rows of ``images`` to embed -> (R, D); each batch is gathered on its own,
                so the selection is never copied whole.
    precision : "fp32" or "bf16" (autocast, :mod:`covpr.models.precision`); evaluation uses "fp32".
    """
    n = len(images) if rows is None else len(rows)
    out = torch.empty(n, model.output_dim)
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        for i in range(0, n, batch_size):
            batch = images[i:i + batch_size] if rows is None else images[rows[i:i + batch_size]]
            with autocast(precision, device):
                d = model(prepare_images(batch, precision))
            out[i:i + len(d)] = d.float()
    finally:
        model.train(was_training)
    return out


def compute_descriptors(model: torch.nn.Module, split: DatasetSplit, image_size: int, batch_size: int = 32,
                        images: SplitImages | None = None, ego_only: bool = False) -> Descriptors:
    """Embed every database frame and every agent of every query group of ``split``.

    images   : already decoded images of ``split`` (else they are decoded here at ``image_size`` px).
    ego_only : embed only agents[0] (single-agent use); collaborators are then marked invalid.
    """
    if images is None:
        images = load_split_images(split, image_size)
    db = embed(model, images.database, batch_size).numpy()
    index = images.agent_index.clone()
    if ego_only:
        index[:, 1:] = -1
    valid = index >= 0
    flat = embed(model, images.agents, batch_size, rows=index[valid])
    agents = torch.zeros(*index.shape, db.shape[1])
    agents[valid] = flat
    return Descriptors(db.astype(np.float32), agents.numpy(), valid.numpy())
