"""``PlaceNet`` = ResNet18 backbone + NetVLAD pooling, with fusion applied at descriptor level."""

from __future__ import annotations

import torch
from torch import nn

from .backbone import IMAGENET_MEAN, IMAGENET_STD, ResNet18, load_backbone_weights
from .fusion import fuse
from .netvlad import NetVLAD


class PlaceNet(nn.Module):
    """Images -> unit place descriptors (B, K*C); :meth:`fuse_agents` combines a team's descriptors."""

    def __init__(self, layer: str = "layer4", num_clusters: int = 32, fusion: str = "none") -> None:
        super().__init__()
        self.backbone = ResNet18(truncate=layer)
        self.netvlad = NetVLAD(num_clusters, self.backbone.out_channels)
        self.fusion = fusion
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def num_clusters(self) -> int:
        return self.netvlad.num_clusters

    @property
    def output_dim(self) -> int:
        return self.netvlad.output_dim

    def normalize_images(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) RGB in 0..255 (on any device) -> float on the model's device, ImageNet-normalised."""
        return (images.to(self.mean.device, non_blocking=True).float() / 255.0 - self.mean) / self.std

    def local_features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> backbone maps (B, C, h, w)."""
        return self.backbone(self.normalize_images(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) RGB -> (B, K*C) L2-normalised descriptors."""
        return self.netvlad(self.local_features(images))

    def fuse_agents(self, agents: torch.Tensor, valid: torch.Tensor | None = None,
                    method: str | None = None) -> torch.Tensor:
        """agents (B, N+1, D) descriptors (index 0 = ego), valid (B, N+1) bool -> (B, D) fused."""
        coll_valid = None if valid is None else valid[:, 1:]
        return fuse(agents[:, 0], agents[:, 1:], method or self.fusion, self.num_clusters, coll_valid)


def resolve_device(name: str) -> torch.device:
    """"cpu", "cuda" or "auto" (cuda when available) -> torch.device; cuda without a GPU is an error."""
    from ..errors import ConfigError

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device: 'cuda' was asked for but torch sees no GPU; use 'cpu' or 'auto'")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"device: expected cpu, cuda or auto, got {name!r}")
    return torch.device(name)


def build_placenet(layer: str, num_clusters: int, fusion: str, weights: str = "none") -> PlaceNet:
    net = PlaceNet(layer, num_clusters, fusion)
    load_backbone_weights(net.backbone, weights)
    return net
