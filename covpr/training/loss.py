"""Triplet margin loss on L2 descriptor distances."""

from __future__ import annotations

import torch


def triplet_loss(query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float) -> torch.Tensor:
    """Mean over queries and negatives of ``max(0, ||q - p|| - ||q - n|| + margin)``.

    query (B, D), positive (B, D), negatives (B, M, D) -> scalar.
    """
    d_pos = (query - positive).norm(dim=1)  # (B,)
    d_neg = (query.unsqueeze(1) - negatives).norm(dim=2)  # (B, M)
    return torch.clamp(d_pos.unsqueeze(1) - d_neg + margin, min=0.0).mean()
