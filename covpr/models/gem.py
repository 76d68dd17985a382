"""GeM pooling (generalised mean, Radenovic et al., TPAMI 2019) with a linear projection, as in CosPlace.

Local features ``x`` (B, C, H, W) are L2-normalised across channels, pooled per channel with the generalised
mean ``f_c = (mean_i max(x_ic, eps)^p)^(1/p)`` (p = 1: average pooling, p -> inf: max pooling; p is learned,
initialised at 3 and clamped to >= 1), projected by a linear layer ``C -> out_dim`` and L2-normalised:
``(B, out_dim)`` unit descriptors.

The projection starts as a random orthogonal map with zero bias: when ``out_dim == C`` it is a rotation,
so the untrained descriptor has the same cosine geometry as the pooled features; when ``out_dim < C`` it is
a random orthogonal projection. GeM needs no k-means initialisation (that is NetVLAD's) and has no cluster
blocks, so ``srf-cluster`` does not apply to it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class GeM(nn.Module):
    def __init__(self, dim: int, out_dim: int, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        if out_dim <= 0:
            raise ValueError(f"GeM: out_dim must be > 0, got {out_dim}")
        self.dim = int(dim)
        self.out_dim = int(out_dim)
        self.eps = float(eps)
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.proj = nn.Linear(dim, out_dim)
        nn.init.orthogonal_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    @property
    def output_dim(self) -> int:
        return self.out_dim

    def pool(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C, H, W) -> (B, C) generalised means of the channel-normalised features."""
        p = self.p.clamp(min=1.0)
        x = F.normalize(x, p=2, dim=1).clamp(min=self.eps)
        return x.pow(p).mean(dim=(2, 3)).pow(1.0 / p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C, H, W) local features -> (B, out_dim) unit-norm descriptors."""
        return F.normalize(self.proj(self.pool(x)), p=2, dim=1)
