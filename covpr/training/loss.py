"""Training losses: the triplet margin loss of the NetVLAD protocol, and the multi-similarity loss with its
miner (pytorch-metric-learning) for place-labelled batches."""

from __future__ import annotations

from collections.abc import Callable

import torch


def triplet_loss(query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float) -> torch.Tensor:
    """Mean over queries and negatives of ``max(0, ||q - p|| - ||q - n|| + margin)``.

    query (B, D), positive (B, D), negatives (B, M, D) -> scalar.
    """
    d_pos = (query - positive).norm(dim=1)  # (B,)
    d_neg = (query.unsqueeze(1) - negatives).norm(dim=2)  # (B, M)
    return torch.clamp(d_pos.unsqueeze(1) - d_neg + margin, min=0.0).mean()


def multisimilarity(alpha: float, beta: float, base: float, epsilon: float
                    ) -> Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, int]]:
    """Multi-similarity loss (Wang et al. 2019) on cosine similarities, over the pairs its miner keeps
    (pytorch-metric-learning's ``MultiSimilarityMiner(epsilon)`` and ``MultiSimilarityLoss(alpha, beta,
    base)``). The returned function maps (n, D) unit descriptors and (n,) int place labels to (loss, number
    of mined pairs)."""
    from pytorch_metric_learning import losses, miners

    miner = miners.MultiSimilarityMiner(epsilon=epsilon)
    loss_fn = losses.MultiSimilarityLoss(alpha=alpha, beta=beta, base=base)

    def apply(desc: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, int]:
        pairs = miner(desc, labels)  # (a1, p, a2, n) index tensors
        return loss_fn(desc, labels, pairs), int(len(pairs[0]) + len(pairs[2]))

    return apply
