"""Descriptor-level fusion of the ego's descriptor with its collaborators' (docs/architecture.md section 7).

With ``s(x) = x / ||x||_2`` and unit descriptors Y0 (ego) and Y1..YN (collaborators):

- ``none``: ``Y = Y0`` (single agent).
- ``avg``: average pooling ``Y = s(mean(Y0, Y1, ..., YN))``.
- ``srf``: similarity-regularized fusion ``Y = s(Y0 + (1/N) sum_n g_n Yn)``, ``g_n = max(Y0 . Yn, 0)``.
- ``srf-cluster``: the same per NetVLAD cluster block: D splits into K blocks ``V_k`` (each re-normalised),
  each block fused with its own ``g_{n,k} = max(V0_k . Vn_k, 0)`` and normalised, then concatenated and
  L2-normalised. For NetVLAD descriptors (blocks of equal norm) identical inputs give the input back.

Properties (tested): identical inputs give the single-agent descriptor; permutation invariance over
collaborators; swapping the ego with a collaborator changes the output; unit norm; N = 0 returns the ego.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

METHODS = ("none", "avg", "srf", "srf-cluster")
_EPS = 1e-12


def fuse(
    ego: torch.Tensor,
    collaborators: torch.Tensor,
    method: str,
    num_clusters: int | None = None,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fuse ``ego`` (B, D) with ``collaborators`` (B, N, D), both L2-normalised, into (B, D) unit vectors.

    valid : optional (B, N) bool, False marks padding (groups of different team sizes in one batch).
            A row with no valid collaborator returns its ego descriptor.
    """
    if method not in METHODS:
        raise ValueError(f"fusion method: expected one of {', '.join(METHODS)}, got {method!r}")
    if ego.dim() != 2 or collaborators.dim() != 3 or collaborators.shape[::2] != ego.shape:
        raise ValueError(f"fuse: expected ego (B, D) and collaborators (B, N, D), got {tuple(ego.shape)} "
                         f"and {tuple(collaborators.shape)}")
    b, n, d = collaborators.shape
    if method == "none" or n == 0:
        return ego
    if valid is None:
        valid = torch.ones(b, n, dtype=torch.bool, device=ego.device)
    w = valid.to(ego.dtype)  # (B, N)
    count = w.sum(1, keepdim=True)  # (B, 1) number of valid collaborators
    has = count > 0
    if method == "avg":
        total = ego + (collaborators * w.unsqueeze(2)).sum(1)
        out = F.normalize(total / (1.0 + count), p=2, dim=1, eps=_EPS)
    elif method == "srf":
        g = torch.clamp((collaborators * ego.unsqueeze(1)).sum(2), min=0.0) * w  # (B, N)
        agg = (g.unsqueeze(2) * collaborators).sum(1) / count.clamp(min=1.0)  # (B, D)
        out = F.normalize(ego + agg, p=2, dim=1, eps=_EPS)
    else:
        if num_clusters is None or num_clusters <= 0 or d % num_clusters:
            raise ValueError(f"srf-cluster: num_clusters must divide D = {d}, got {num_clusters!r}")
        k = num_clusters
        e = F.normalize(ego.reshape(b, k, d // k), p=2, dim=2, eps=_EPS)  # (B, K, D/K)
        c = F.normalize(collaborators.reshape(b, n, k, d // k), p=2, dim=3, eps=_EPS)  # (B, N, K, D/K)
        g = torch.clamp((c * e.unsqueeze(1)).sum(3), min=0.0) * w.unsqueeze(2)  # (B, N, K)
        agg = (g.unsqueeze(3) * c).sum(1) / count.clamp(min=1.0).unsqueeze(2)  # (B, K, D/K)
        blocks = F.normalize(e + agg, p=2, dim=2, eps=_EPS)
        out = F.normalize(blocks.reshape(b, d), p=2, dim=1, eps=_EPS)
    return torch.where(has, out, ego)
