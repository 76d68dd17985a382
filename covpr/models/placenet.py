"""``PlaceNet`` = ResNet18 backbone + an aggregator (NetVLAD or GeM), with fusion applied at descriptor level.

Build one from a config with :func:`model_from_config`; every consumer (training, ``covpr eval``, the
benchmark) goes through it, so a new aggregator or fusion needs no change there.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import AGGREGATORS, RunConfig
from ..errors import ConfigError
from .backbone import IMAGENET_MEAN, IMAGENET_STD, ResNet18, load_backbone_weights
from .fusion import INITIAL_GATE, GateParams, LearnedGate, fuse
from .gem import GeM
from .netvlad import NetVLAD


class PlaceNet(nn.Module):
    """Images -> unit place descriptors (B, D); :meth:`fuse_agents` combines a team's descriptors.

    aggregator : "netvlad" (D = num_clusters x C, state-dict prefix ``netvlad.``) or "gem" (D = gem_dim,
                 prefix ``gem.``), C = 256 after layer3, 512 after layer4.
    fusion     : the training fusion; "srf-learned" adds its gate (prefix ``fusion_gate.``).
    """

    def __init__(self, layer: str = "layer4", num_clusters: int = 32, fusion: str = "none",
                 aggregator: str = "netvlad", gem_dim: int = 256) -> None:
        super().__init__()
        if aggregator not in AGGREGATORS:
            raise ConfigError(f"model.aggregator: expected one of {', '.join(AGGREGATORS)}, got {aggregator!r}")
        if aggregator == "gem" and fusion == "srf-cluster":
            raise ConfigError("train.fusion = srf-cluster needs NetVLAD cluster blocks; model.aggregator = gem "
                              "has none (use srf, srf-learned or avg)")
        self.backbone = ResNet18(truncate=layer)
        self.aggregator = aggregator
        if aggregator == "netvlad":
            self.netvlad = NetVLAD(num_clusters, self.backbone.out_channels)
        else:
            self.gem = GeM(self.backbone.out_channels, gem_dim)
        self.fusion = fusion
        self.fusion_gate = LearnedGate() if fusion == "srf-learned" else None
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def pooling(self) -> nn.Module:
        return self.netvlad if self.aggregator == "netvlad" else self.gem

    @property
    def num_clusters(self) -> int | None:
        """NetVLAD's K (the blocks srf-cluster fuses); None for GeM."""
        return self.netvlad.num_clusters if self.aggregator == "netvlad" else None

    @property
    def output_dim(self) -> int:
        return self.pooling.output_dim

    def gate_params(self) -> GateParams:
        """srf-learned's gate values: the trained ones, or :data:`INITIAL_GATE` (srf's gate) for a model
        trained with another fusion (cross-evaluation)."""
        return self.fusion_gate.params() if self.fusion_gate is not None else INITIAL_GATE

    def scalar_parameters(self) -> list[nn.Parameter]:
        """Single-number parameters (srf-learned's a and b, GeM's p), trained at ``train.scalar_lr``."""
        out = [self.gem.p] if self.aggregator == "gem" else []
        if self.fusion_gate is not None:
            out += [self.fusion_gate.a_raw, self.fusion_gate.b]
        return out

    def normalize_images(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) RGB in 0..255 (on any device) -> float on the model's device, ImageNet-normalised."""
        return (images.to(self.mean.device, non_blocking=True).float() / 255.0 - self.mean) / self.std

    def local_features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> backbone maps (B, C, h, w)."""
        return self.backbone(self.normalize_images(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) RGB -> (B, D) L2-normalised descriptors."""
        return self.pooling(self.local_features(images))

    def fuse_agents(self, agents: torch.Tensor, valid: torch.Tensor | None = None,
                    method: str | None = None) -> torch.Tensor:
        """agents (B, N+1, D) descriptors (index 0 = ego), valid (B, N+1) bool -> (B, D) fused.
        srf-learned uses the trainable gate when the model has one (gradients flow into it)."""
        coll_valid = None if valid is None else valid[:, 1:]
        gate = self.fusion_gate if self.fusion_gate is not None else INITIAL_GATE
        return fuse(agents[:, 0], agents[:, 1:], method or self.fusion, self.num_clusters, coll_valid, gate)


def resolve_device(name: str) -> torch.device:
    """"cpu", "cuda" or "auto" (cuda when available) -> torch.device; cuda without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device: 'cuda' was asked for but torch sees no GPU; use 'cpu' or 'auto'")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"device: expected cpu, cuda or auto, got {name!r}")
    return torch.device(name)


def build_placenet(layer: str, num_clusters: int, fusion: str, weights: str = "none",
                   aggregator: str = "netvlad", gem_dim: int = 256) -> PlaceNet:
    net = PlaceNet(layer, num_clusters, fusion, aggregator, gem_dim)
    load_backbone_weights(net.backbone, weights)
    return net


def model_from_config(cfg: RunConfig, weights: str = "none") -> PlaceNet:
    """The network ``cfg`` describes (``[model]`` plus ``train.fusion``), backbone initialised from
    ``weights`` ("none" when a checkpoint's weights are loaded next)."""
    m = cfg.model
    return build_placenet(m.layer, m.num_clusters, cfg.train.fusion, weights, m.aggregator, m.gem_dim)
