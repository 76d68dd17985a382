"""Arithmetic precision of the network's forward and backward passes: "fp32" or "bf16".

"bf16" runs the forward pass under ``torch.autocast`` with bfloat16 (convolutions and matrix products in
bf16, reductions and normalisations in fp32; autograd follows the same casts) and keeps the model and its
input images in channels_last memory format, which is what lets oneDNN use AMX / AVX-512 BF16 kernels on
CPU. Parameters, gradients and optimiser state stay fp32 (mixed precision, no loss scaling needed with
bf16's fp32-sized exponent). Descriptors come out as fp32 unit vectors either way.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

from ..config import PRECISIONS


def check_precision(precision: str, device: torch.device) -> None:
    """Raise ConfigError naming ``train.precision`` when it is unknown or ``device`` cannot compute in it."""
    from ..errors import ConfigError

    if precision not in PRECISIONS:
        raise ConfigError(f"train.precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ConfigError("train.precision: 'bf16' was asked for but this GPU has no bfloat16 support; use 'fp32'")


def prepare_model(model: nn.Module, precision: str) -> nn.Module:
    """Put ``model`` in the memory format ``precision`` computes fastest in (in place; returns it)."""
    if precision == "bf16":
        model.to(memory_format=torch.channels_last)
    return model


def prepare_images(images: torch.Tensor, precision: str) -> torch.Tensor:
    """uint8 (B, 3, H, W) -> the same values in the memory format of ``precision`` (no copy for fp32)."""
    if precision == "bf16":
        return images.contiguous(memory_format=torch.channels_last)
    return images


@contextlib.contextmanager
def autocast(precision: str, device: torch.device) -> Iterator[None]:
    """Context for the forward pass (the backward pass replays its casts): a no-op for "fp32"."""
    if precision == "bf16":
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            yield
    else:
        yield
