"""Photometric augmentation for training images (``train.augment = "light"``).

The generator's appearance change at query time scales the light's intensity (``appearance.light_scale``,
0.7 to 1.3 in the committed specs) and tints its colour (``appearance.light_tint``, up to 0.15 per channel).
Its image-space counterpart, drawn independently per image: a brightness factor, a contrast change about the
image's mean grey, a per-channel tint and a gamma. Geometry is left alone (a crop or flip would change what
the pose says the camera sees).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LightJitter:
    """Ranges, each drawn uniformly per image: brightness and contrast factors ``1 +- value``, tint ``1 +-
    value`` per channel, gamma ``exp(+- value)``."""

    brightness: float = 0.4
    contrast: float = 0.3
    tint: float = 0.15
    gamma: float = 0.25

    def __call__(self, images: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """uint8 (B, 3, H, W) RGB -> float32 (B, 3, H, W) in 0..255 (what PlaceNet.normalize_images takes)."""
        b = images.shape[0]

        def u(*shape: int) -> torch.Tensor:  # uniform in [-1, 1)
            return torch.rand(*shape, generator=gen) * 2 - 1

        x = images.float() / 255.0
        x = x.pow(torch.exp(self.gamma * u(b, 1, 1, 1)))
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * (1 + self.contrast * u(b, 1, 1, 1)) + mean
        x = x * (1 + self.brightness * u(b, 1, 1, 1)) * (1 + self.tint * u(b, 3, 1, 1))
        return x.clamp_(0.0, 1.0) * 255.0
