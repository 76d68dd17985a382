"""Arithmetic precision of the network's forward and backward passes: "fp32" or "bf16".

"bf16" runs the forward pass under ``torch.autocast`` with bfloat16 (convolutions and matrix products in
bf16, reductions and normalisations in fp32; autograd follows the same casts) and keeps the model and its
input images in channels_last memory format, which is what lets oneDNN use AMX / AVX-512 BF16 kernels on
CPU. Parameters, gradients and optimiser state stay fp32 (mixed precision, no loss scaling needed with
bf16's fp32-sized exponent). Descriptors come out as fp32 unit vectors either way.

Whether bf16 is faster depends on the CPU, not on torch: with AVX-512 BF16 or AMX oneDNN runs bf16
convolutions natively (2-3x the fp32 rate was measured on such a Xeon); without them (an AVX2-only CPU,
e.g. the AMD EPYC hosts this project also runs on) :func:`native_bf16` is False, autocast's bf16
convolutions leave oneDNN for torch's reference kernels, and a training step runs about 10x *slower* than
in fp32. The trainer logs ``bf16_native`` in its start line and warns in that case.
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


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """The precision a run computes in: ``precision`` itself, or for "auto" bf16 where ``device`` computes
    it natively (:func:`native_bf16`) and fp32 elsewhere (on AVX2-only CPUs bf16 is about 10x slower)."""
    if precision != "auto":
        return precision
    return "bf16" if native_bf16(device) else "fp32"


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """True when ``device`` computes bfloat16 convolutions and matrix products natively (CPU: oneDNN's
    bf16 support, i.e. AVX-512 BF16 / AMX; CUDA: the GPU's bf16 support)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch without that probe: claim nothing
        return False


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
