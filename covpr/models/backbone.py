"""ResNet18 written with torch alone, with torchvision's state-dict key layout.

Keys match ``torchvision.models.resnet18`` exactly (``conv1.weight``, ``bn1.running_mean``,
``layer1.0.conv1.weight``, ``layer2.0.downsample.0.weight``, ..., ``fc.weight``), so torchvision checkpoints
load directly. The network can be truncated after ``layer3`` (256 channels, stride 16, faster on CPU) or
``layer4`` (512 channels, stride 32, the paper's choice); ``None`` keeps avgpool + fc (the classifier).

Input: images ``(B, 3, H, W)`` float, normalised with the ImageNet mean and std (see
:data:`IMAGENET_MEAN`). Output: feature maps ``(B, C, H/s, W/s)``.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping

import torch
from torch import nn

from ..errors import UsageError

IMAGENET_URL = "https://download.pytorch.org/models/resnet18-f37072fd.pth"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
LAYERS = ("layer1", "layer2", "layer3", "layer4")
OUT_CHANNELS = {"layer1": 64, "layer2": 128, "layer3": 256, "layer4": 512}


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (torchvision's ``BasicBlock``)."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet18 truncated after ``truncate`` ("layer3" or "layer4"), or complete with ``truncate=None``."""

    def __init__(self, truncate: str | None = "layer4") -> None:
        super().__init__()
        if truncate is not None and truncate not in LAYERS:
            raise UsageError(f"backbone layer: expected one of {', '.join(LAYERS)}, got {truncate!r}")
        self.truncate = truncate
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        last = LAYERS.index(truncate) if truncate else len(LAYERS) - 1
        for i, name in enumerate(LAYERS[: last + 1]):
            cout = OUT_CHANNELS[name]
            stride = 1 if i == 0 else 2
            setattr(self, name, nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout)))
            cin = cout
        self.out_channels = cin
        self.avgpool = nn.AdaptiveAvgPool2d(1) if truncate is None else None
        self.fc = nn.Linear(512, 1000) if truncate is None else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @property
    def layer_names(self) -> tuple[str, ...]:
        return LAYERS if self.truncate is None else LAYERS[: LAYERS.index(self.truncate) + 1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (B, 64, H/4, W/4)
        for name in self.layer_names:
            x = getattr(self, name)(x)
        if self.fc is not None:
            x = self.fc(torch.flatten(self.avgpool(x), 1))  # (B, 1000) logits
        return x

    def load_torchvision_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Load a torchvision ResNet18 state dict, dropping the layers this truncated network lacks."""
        own = self.state_dict()
        keep = {k: v for k, v in state.items() if k in own}
        missing = sorted(set(own) - set(keep))
        if missing:
            raise UsageError(f"backbone weights: missing key(s) {', '.join(missing[:5])}"
                             + (" ..." if len(missing) > 5 else ""))
        for k, v in keep.items():
            if tuple(v.shape) != tuple(own[k].shape):
                raise UsageError(f"backbone weights: {k} has shape {tuple(v.shape)}, expected {tuple(own[k].shape)}")
        self.load_state_dict(keep, strict=True)


IMAGENET_SHA256 = "f37072fd47e89c5e827621c5baffa7500819f7896bbacec160b1a16c560e07ec"
"""The full sha256 of :data:`IMAGENET_URL`. torchvision names each weights file by the first 8 hex digits
of its sha256 (and ``torch.hub``'s ``check_hash`` checks only that prefix: 32 bits, which a forged file can
match); the whole digest is compared here, on download and on every load from the cache."""


def imagenet_weights_path() -> str:
    """Where torch.hub keeps the ImageNet weights (``$TORCH_HOME/hub/checkpoints/<file name>``)."""
    return os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(IMAGENET_URL))


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _imagenet_state() -> Mapping[str, torch.Tensor]:
    """The ImageNet ResNet18 weights, downloaded into the hub cache only when absent. The cached file is
    trusted only after its whole sha256 matches :data:`IMAGENET_SHA256`, and it is read with ``weights_only=True``,
    so a file planted in the cache can neither run code nor be loaded in place of the real weights."""
    path = imagenet_weights_path()
    if not os.path.isfile(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        try:  # download_url_to_file writes a temporary file, checks the digest, then renames: never half a file
            torch.hub.download_url_to_file(IMAGENET_URL, path, hash_prefix=IMAGENET_SHA256, progress=True)
        except Exception as e:  # URLError, socket and HTTP errors, a hash mismatch: all mean "not available here"
            raise UsageError(
                f"model.weights = 'imagenet': could not download {IMAGENET_URL} ({type(e).__name__}: {e}); "
                "use weights = 'none' or a local path to resnet18 weights"
            ) from None
    digest = _sha256(path)
    if digest != IMAGENET_SHA256:
        raise UsageError(f"model.weights = 'imagenet': {path} has sha256 {digest}, expected the published "
                         f"{IMAGENET_SHA256}; delete the file to download it again")
    return _load_state_file(path, "model.weights = 'imagenet'")


def _load_state_file(path: str, what: str) -> Mapping[str, torch.Tensor]:
    """A state dict from ``path``, unpickled with ``weights_only=True`` (tensors and containers only): the
    file's top level, or the table under its ``"state_dict"`` (common training scripts) or ``"backbone"``
    (the shipped indoor file) key. Anything else (a bare tensor, ``{"backbone": tensor}``, a table holding
    non-tensors) is a UsageError naming ``what`` and the file."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UsageError(f"{what}: cannot read {path!r} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
                         ) from None
    if isinstance(state, Mapping) and state.get("kind") == "covpr-checkpoint" and isinstance(state.get("model"), Mapping):
        # a whole covpr model (the shipped covpr-indoor v2, or any run's checkpoint): its backbone
        state = {k[len("backbone."):]: v for k, v in state["model"].items() if k.startswith("backbone.")}
    for key in ("state_dict", "backbone"):
        if isinstance(state, Mapping) and key in state:
            if not isinstance(state[key], Mapping):
                raise UsageError(f"{what}: {path!r} holds {key!r} = {type(state[key]).__name__}, expected a state "
                                 "dict (a table of named tensors)")
            state = state[key]
            break
    if not isinstance(state, Mapping) or not state or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise UsageError(f"{what}: {path!r} holds a {type(state).__name__}, expected a state dict of tensors")
    return state


def check_weight_values(state: Mapping[str, torch.Tensor], own: Mapping[str, torch.Tensor], what: str) -> None:
    """UsageError naming ``what`` and the first bad key unless every tensor of ``state`` that ``own`` holds
    as floating point is stored as floating point (an int64 file would be cast silently and trained) and is
    finite (a NaN or an infinite layer gives NaN features, and k-means or the loss fail far from the cause)."""
    for k, v in state.items():
        mine = own.get(k)
        if mine is None or not mine.is_floating_point():
            continue
        if not v.is_floating_point():
            raise UsageError(f"{what}: {k} is stored as {v.dtype}, expected floating-point weights "
                             f"({mine.dtype}); a cast would train on rounded values")
        if not bool(torch.isfinite(v).all()):
            n = int((~torch.isfinite(v)).sum())
            raise UsageError(f"{what}: {k} holds {n} NaN or infinite value(s) of {v.numel()}; every weight must be "
                             "a finite number")


INDOOR_WEIGHTS = "covpr-indoor"
INDOOR_FILE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "weights", "covpr_indoor.pt")
"""The shipped indoor model, covpr-indoor v2: a whole single-agent PlaceNet (ResNet18 to layer3 + NetVLAD) as a
covpr checkpoint without training state, stored in fp16; ``--checkpoint covpr-indoor`` reads all of it,
``model.weights = "covpr-indoor"`` its backbone. Model card: docs/covpr_indoor.md; trained and exported by
``scripts/pretrain_indoor.py``."""
INDOOR_SHA256: str | None = "c24bfcca18c9db95a5dd4dcee5a0e604efa9085804072819cbeefc3c1f9c9a5f"
"""sha256 of :data:`INDOOR_FILE` as committed (None: the weights are not in this checkout yet). The file is
refused unless it matches, so a corrupt or substituted file never initialises a model."""


def indoor_checkpoint_path(what: str = f"--checkpoint {INDOOR_WEIGHTS}") -> str:
    """The shipped whole model's file (``covpr eval --checkpoint covpr-indoor``), after its sha256 matched
    :data:`INDOOR_SHA256`; a UsageError beginning with ``what`` otherwise."""
    if INDOOR_SHA256 is None or not os.path.isfile(INDOOR_FILE):
        raise UsageError(f"{what}: the shipped model is not in this checkout ({INDOOR_FILE}); build it with "
                         "scripts/pretrain_indoor.py")
    digest = _sha256(INDOOR_FILE)
    if digest != INDOOR_SHA256:
        raise UsageError(f"{what}: {INDOOR_FILE} has sha256 {digest[:16]}..., expected {INDOOR_SHA256[:16]}... "
                         "(a corrupt or replaced file); restore it from the repository")
    return INDOOR_FILE


def _indoor_state() -> Mapping[str, torch.Tensor]:
    what = f"model.weights = {INDOOR_WEIGHTS!r}"
    state = _load_state_file(indoor_checkpoint_path(what), what)
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def load_backbone_weights(net: ResNet18, weights: str) -> None:
    """``weights``: "none" (random init), "imagenet" (torch.hub download, only when asked; hash-checked),
    "covpr-indoor" (the shipped indoor backbone, hash-checked) or a file path to a torchvision-layout state
    dict. Every file is loaded with ``weights_only=True``."""
    if weights == "none":
        return
    if weights == "imagenet":
        state = _imagenet_state()
    elif weights == INDOOR_WEIGHTS:
        state = _indoor_state()
    else:
        if not os.path.isfile(weights):
            raise UsageError(f"model.weights: expected 'none', 'imagenet', {INDOOR_WEIGHTS!r} or an existing file, "
                             f"got {weights!r}")
        state = _load_state_file(weights, "model.weights")
    check_weight_values(state, net.state_dict(), f"model.weights = {weights!r}")
    net.load_torchvision_state_dict(state)
