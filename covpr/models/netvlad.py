"""NetVLAD pooling (Arandjelovic et al., CVPR 2016), vectorised.

Local features ``x`` (B, C, H, W) are L2-normalised across channels, softly assigned to K clusters by a
1x1 convolution + softmax, and aggregated as residuals to the centroids:
``V[k] = sum_i a_k(x_i) (x_i - c_k)``; every block V[k] is L2-normalised (intra-normalisation) and the
flattened (B, K*C) vector is L2-normalised again.

Initialisation follows the paper: with centroids ``c_k`` from k-means on sampled (normalised) local
features, the assignment is ``a_k(x) ∝ exp(-alpha ||x - c_k||^2)``, i.e. conv weight ``2 alpha c_k`` and bias
``-alpha ||c_k||^2``; alpha is chosen so that the best cluster gets ~100x the second's weight on average
(``alpha = -log(0.01) / mean(d2 - d1)`` with d1, d2 the two smallest squared distances).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class NetVLAD(nn.Module):
    def __init__(self, num_clusters: int, dim: int, alpha: float = 100.0) -> None:
        super().__init__()
        self.num_clusters = int(num_clusters)
        self.dim = int(dim)
        self.alpha = float(alpha)
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))  # (K, C)

    @property
    def output_dim(self) -> int:
        return self.num_clusters * self.dim

    def init_params(self, centroids: np.ndarray, features: np.ndarray) -> float:
        """Set centroids (K, C) and the assignment conv from k-means; ``features`` (M, C) L2-normalised
        local features used to pick alpha. Returns alpha."""
        c = torch.as_tensor(np.asarray(centroids, np.float32))
        f = torch.as_tensor(np.asarray(features, np.float32))
        d2 = torch.cdist(f, c) ** 2  # (M, K), on the CPU
        two = torch.topk(d2, 2, dim=1, largest=False).values
        gap = float((two[:, 1] - two[:, 0]).mean())
        alpha = float(-np.log(0.01) / max(gap, 1e-6))
        c = c.to(self.centroids.device)
        with torch.no_grad():
            self.centroids.copy_(c)
            self.conv.weight.copy_((2.0 * alpha * c)[:, :, None, None])
            self.conv.bias.copy_(-alpha * (c * c).sum(1))
        self.alpha = alpha
        return alpha

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C, H, W) local features -> (B, K*C) unit-norm descriptors."""
        b, c = x.shape[:2]
        x = F.normalize(x, p=2, dim=1)
        a = F.softmax(self.conv(x).flatten(2), dim=1)  # (B, K, HW) soft assignment
        xf = x.flatten(2)  # (B, C, HW)
        vlad = torch.bmm(a, xf.transpose(1, 2)) - a.sum(2).unsqueeze(2) * self.centroids.unsqueeze(0)  # (B, K, C)
        vlad = F.normalize(vlad, p=2, dim=2)  # intra-normalisation
        return F.normalize(vlad.reshape(b, -1), p=2, dim=1)  # (B, K*C)
