"""Training and evaluation configs: one strict TOML loader into frozen, documented dataclasses.

A config file has the sections ``[model]``, ``[data]``, ``[train]``, ``[eval]``; every section and key is
optional (defaults below) but an unknown one is an error that lists the valid keys. ``--set a.b=value``
overrides any field (the value is parsed as TOML, bare words as strings) with the same type checks. The
resolved config is written as ``RUN/config.toml`` by :func:`dump_toml` and stored in every checkpoint.

Presets ship as package data: ``smoke`` (seconds on CPU), ``cpu`` (a meaningful result on 2 cores in
about an hour), ``paper`` (the paper's settings, for a GPU); ``load_config("cpu")`` reads one.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from covpr_sim import config_loader

from .errors import ConfigError

PRESETS = ("smoke", "cpu", "paper")
FUSIONS = ("none", "avg", "srf", "srf-cluster", "srf-learned")
GATED_METHODS = ("srf-tau", "srf-range", "srf-consistent", "srf-learned-gate", "srf-confidence", "avg-range",
                 "avg-range-margin")
"""Gated SRF, srf-confidence and avg-range (and its margin variant; covpr.models.fusion, covpr.evaluation.gates): query-time methods whose
gate (a weight for srf-confidence) is calibrated on val splits."""
EVAL_METHODS = ("single", "avg", "reorder", "srf", "srf-cluster", "srf-learned", *GATED_METHODS)
DEFAULT_EVAL_METHODS = EVAL_METHODS[:6]
"""What ``covpr eval`` and ``eval.methods`` run by default: the gated SRFs (the last three) also embed a
calibration split, so they are asked for by name."""
AGGREGATORS = ("netvlad", "gem")
DEVICES = ("cpu", "cuda", "auto")
PRECISIONS = ("fp32", "bf16", "auto")
"""``auto`` is decided when a run starts, never stored as a choice: bf16 where the device computes it natively,
fp32 elsewhere (:func:`covpr.models.precision.resolve_precision`); the trainer logs what it chose."""
RECIPES = ("triplet", "multisimilarity")
AUGMENTS = ("none", "light")


@dataclass(frozen=True)
class ModelConfig:
    """The network. Descriptor dimension D = num_clusters x (256 for layer3, 512 for layer4) for NetVLAD,
    gem_dim for GeM."""

    layer: str = "layer4"
    """Last ResNet18 stage kept: "layer3" (256 channels, faster on CPU) or "layer4" (512, the paper's)."""
    num_clusters: int = 32
    """NetVLAD clusters K."""
    weights: str = "none"
    """Backbone initialisation: "none" (random), "imagenet" (downloaded only when asked), "covpr-indoor" (the
    shipped indoor backbone, layer3 only; docs/covpr_indoor.md) or a file path."""
    aggregator: str = "netvlad"
    """Pooling of the backbone's feature map: "netvlad" (k-means initialised) or "gem" (learned-p generalised
    mean + a linear projection to gem_dim; has no cluster blocks, so no srf-cluster)."""
    gem_dim: int = 256
    """GeM only: output size of the linear projection = descriptor dimension D."""

    def __post_init__(self) -> None:
        _choice("model.layer", self.layer, ("layer3", "layer4"))
        _positive("model.num_clusters", self.num_clusters, 1024)
        _choice("model.aggregator", self.aggregator, AGGREGATORS)
        _positive("model.gem_dim", self.gem_dim, 65536)


@dataclass(frozen=True)
class DataConfig:
    """How images are read and which database frames count as positives / negatives for training."""

    image_size: int = 0
    """Images are resized to image_size x image_size pixels. 0 (the default): the dataset's own size (its
    manifest's camera width x height, the larger side if they differ; :func:`resolve_image_size`), decided
    when training starts and written into RUN/config.toml. Another size is allowed (the paper: 200) and
    ``covpr train`` says so in one line, e.g. "training at 128 px on a 64 px dataset"."""
    pos_radius_m: float = 1.5
    """Training positives: database frames of the same scene within this distance of the ego, metres."""
    neg_radius_m: float = 3.0
    """Training negatives: database frames farther than this (or in another scene), metres."""
    val_fraction: float = 0.2
    """Without a ``val`` split, this fraction of the train scenes (at least one) is held out for validation."""
    train_scenes: int = 0
    """Train on the first this many scenes of the train split only (0 = all of them): one generated set serves
    runs of several sizes (the descriptor ablation's 20 / 60 / 180 buildings)."""

    def __post_init__(self) -> None:
        if isinstance(self.image_size, bool) or not isinstance(self.image_size, int) \
                or not 0 <= self.image_size <= MAX_IMAGE_SIZE:
            raise ConfigError(f"data.image_size: expected pixels in 1..{MAX_IMAGE_SIZE}, or 0 for the dataset's "
                              f"own size, got {self.image_size!r}")
        _positive("data.pos_radius_m", self.pos_radius_m)
        if self.neg_radius_m < self.pos_radius_m:
            raise ConfigError(f"data.neg_radius_m: must be >= data.pos_radius_m ({self.pos_radius_m}), "
                              f"got {self.neg_radius_m}")
        if self.train_scenes < 0:
            raise ConfigError(f"data.train_scenes: must be >= 0 (0 = every train scene), got {self.train_scenes}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"data.val_fraction: expected a value in [0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class TrainConfig:
    """Triplet training with hard-negative mining (NetVLAD protocol)."""

    fusion: str = "none"
    """Query descriptor during training: "none" (single agent, ego only), "avg", "srf", "srf-cluster" or
    "srf-learned" (srf with a learned gate, trained end to end)."""
    init_from: str = ""
    """Checkpoint to start from (e.g. a single-agent run's best.pt for a multi-agent run); "" = none."""
    epochs: int = 30
    """The most epochs a run trains (it stops earlier on a validation plateau, see patience)."""
    patience: int = 0
    """Early stopping: stop once this many epochs in a row brought no val recall@1 improvement over the
    best epoch ("plateau" in RUN/summary.json); 0 = off, train all epochs. Without validation (no val split
    and data.val_fraction = 0, or a single train scene) it never triggers."""
    batch_size: int = 4
    """Queries per optimiser step; each brings its agents, 1 positive and num_negatives negatives."""
    fill_steps: bool = False
    """False (the NetVLAD protocol): a step takes the next batch_size queries and drops those that violate
    no margin, so its batch (and tensor shape) changes from step to step. True: queries are mined in the same
    order until batch_size of them violate the margin, and the step takes those; every step but an epoch's
    last then has the same shape in single-agent training (multi-agent steps still vary with the
    collaborator count). Padding steps to fixed sizes instead would change BatchNorm's batch statistics
    (BatchNorm is in training mode during steps). Changes which queries share a step, so not bit-identical
    to False."""
    lr: float = 1e-5
    lr_step_epochs: int = 5
    """The learning rate is multiplied by lr_gamma every lr_step_epochs epochs."""
    lr_gamma: float = 0.5
    weight_decay: float = 0.0
    margin: float = 0.1
    """Triplet margin on L2 descriptor distances."""
    num_negatives: int = 10
    neg_pool_size: int = 1000
    """Random negatives drawn per query from the cache, plus the previous hardest ones."""
    cache_refresh_queries: int = 1000
    """The descriptor cache is recomputed at every epoch start and after this many training queries."""
    max_queries_per_epoch: int = 0
    """Cap on training queries per epoch (a random subset each epoch); 0 = all."""
    kmeans_images: int = 500
    """Database images whose local features feed the NetVLAD centroid k-means."""
    kmeans_features_per_image: int = 50
    kmeans_iters: int = 25
    seed: int = 0
    num_threads: int = 0
    """CPU threads of torch, MKL, oneDNN and faiss's k-means; 0 = torch's default. Results are bit-identical
    between runs at the same count, not across counts."""
    device: str = "cpu"
    """Where the network runs: "cpu" (bit-identical from run to run at the same num_threads), "cuda", or
    "auto" (cuda when available)."""
    scalar_lr: float = 1e-3
    """Learning rate of the single-number parameters (srf-learned's gate a and b, GeM's p): Adam moves each
    parameter by about lr per step, so at train.lr they would barely change. Follows the same schedule."""
    precision: str = "fp32"
    """Training forward/backward (and descriptor-cache) arithmetic: "fp32", "bf16" (autocast to bfloat16
    with channels_last tensors; several times faster on CPUs with AMX / AVX-512 BF16), or "auto" (bf16 where
    the device computes it natively, else fp32; decided at run time and logged). Weights, optimiser state and
    evaluation stay fp32."""
    min_delta: float = 0.0
    """Early stopping's threshold: an epoch resets the patience count only when its val recall@1 exceeds the
    best so far by more than this (0.01 = "has not improved by a point"); best.pt still follows the best."""
    recipe: str = "triplet"
    """"triplet": the NetVLAD protocol (cache, hard negatives, margin; the paper's). "multisimilarity": batches
    of places_per_batch places x views_per_place real views each (covpr.training.places), labelled by place,
    pytorch-metric-learning's multi-similarity miner and loss in the batch, no cache (GSV-Cities / MixVPR).
    Single-agent only (train.fusion = "none")."""
    places_per_batch: int = 32
    """multisimilarity: places P per step."""
    views_per_place: int = 4
    """multisimilarity: images K per place (the anchor and K-1 database views; fewer where a place has fewer)."""
    places_per_scene: int = 0
    """multisimilarity: 0 = a batch's places come from any buildings (mostly one each: easy negatives); k > 0 =
    places_per_batch // k buildings with k places each, so in-batch negatives are look-alike rooms of the same
    building (the hard negatives the triplet protocol mines from its cache)."""
    max_view_yaw_deg: float = 45.0
    """multisimilarity: a database frame is a view of a place within data.pos_radius_m and this heading gap."""
    place_anchors: str = "queries"
    """multisimilarity: what a place is built around: "queries" (a training query's ego view, rendered with
    the query-time appearance change, plus nearby database views) or "database" (a database frame plus its
    neighbours: database-time appearance only)."""
    steps_per_epoch: int = 0
    """multisimilarity: optimiser steps per epoch (one validation each); 0 = one pass over the places."""
    ms_alpha: float = 1.0
    """Multi-similarity loss: weight of positive pairs (alpha), negative pairs (beta), similarity offset
    (base) and the miner's epsilon; the defaults are GSV-Cities' and MixVPR's."""
    ms_beta: float = 50.0
    ms_base: float = 0.0
    ms_epsilon: float = 0.1
    augment: str = "none"
    """Photometric augmentation of training images, both recipes: "none" or "light" (covpr.training.augment:
    brightness, contrast, tint and gamma, the image-space counterpart of the generator's light change)."""

    def __post_init__(self) -> None:
        _choice("train.fusion", self.fusion, FUSIONS)
        for f in ("epochs", "batch_size", "lr_step_epochs", "num_negatives", "neg_pool_size",
                  "cache_refresh_queries", "kmeans_images", "kmeans_features_per_image", "kmeans_iters"):
            _positive(f"train.{f}", getattr(self, f), TRAIN_CAPS.get(f))
        _positive("train.lr", self.lr)
        _positive("train.scalar_lr", self.scalar_lr)
        _positive("train.lr_gamma", self.lr_gamma)
        _positive("train.margin", self.margin)
        _choice("train.device", self.device, DEVICES)
        _choice("train.precision", self.precision, PRECISIONS)
        _choice("train.recipe", self.recipe, RECIPES)
        _choice("train.augment", self.augment, AUGMENTS)
        _choice("train.place_anchors", self.place_anchors, ("queries", "database"))
        for f in ("places_per_batch", "views_per_place"):
            _positive(f"train.{f}", getattr(self, f), 4096)
        if self.recipe == "multisimilarity" and self.views_per_place < 2:
            raise ConfigError(f"train.views_per_place: the multi-similarity recipe needs at least 2 views of a "
                              f"place, got {self.views_per_place}")
        if self.recipe == "multisimilarity" and self.fusion != "none":
            raise ConfigError(f"train.recipe: 'multisimilarity' trains single-agent descriptors (train.fusion = "
                              f"'none'), got train.fusion = {self.fusion!r}; use the triplet recipe for fusion training")
        if not (math.isfinite(self.max_view_yaw_deg) and 0 <= self.max_view_yaw_deg <= 180):
            raise ConfigError(f"train.max_view_yaw_deg: expected degrees in 0..180, got {self.max_view_yaw_deg}")
        if not (math.isfinite(self.min_delta) and 0 <= self.min_delta < 1):
            raise ConfigError(f"train.min_delta: expected a recall difference in [0, 1), got {self.min_delta}")
        _positive("train.ms_beta", self.ms_beta)
        _positive("train.ms_alpha", self.ms_alpha)
        if not (math.isfinite(self.ms_base) and -1 <= self.ms_base <= 1):
            raise ConfigError(f"train.ms_base: expected a similarity in [-1, 1], got {self.ms_base}")
        if not (math.isfinite(self.ms_epsilon) and 0 <= self.ms_epsilon <= 2):
            raise ConfigError(f"train.ms_epsilon: expected a value in [0, 2], got {self.ms_epsilon}")
        if self.num_threads > 1024:
            raise ConfigError(f"train.num_threads: must be at most 1024, got {self.num_threads}")
        for f in ("weight_decay", "max_queries_per_epoch", "num_threads", "seed", "patience", "steps_per_epoch",
                  "places_per_scene"):
            if getattr(self, f) < 0:
                raise ConfigError(f"train.{f}: must be >= 0, got {getattr(self, f)}")


@dataclass(frozen=True)
class EvalConfig:
    """Recall@K evaluation (also used for validation during training)."""

    threshold_m: float = 1.5
    """A retrieved database image is correct within this distance of the ego position, metres."""
    ks: tuple[int, ...] = (1, 5, 10)
    methods: tuple[str, ...] = DEFAULT_EVAL_METHODS
    batch_size: int = 32
    """Images per forward pass when embedding."""
    reorder_depth: int = 25
    """"reorder": each agent's top reorder_depth items are merged and ranked by summed similarity."""
    range_noise_m: float = 0.3
    """srf-range: standard deviation of the Gaussian error of a measured inter-robot range, metres."""

    def __post_init__(self) -> None:
        _positive("eval.threshold_m", self.threshold_m)
        _positive("eval.batch_size", self.batch_size, 4096)
        _positive("eval.reorder_depth", self.reorder_depth, 1_000_000)
        if not (math.isfinite(self.range_noise_m) and 0 <= self.range_noise_m <= 100):
            raise ConfigError(f"eval.range_noise_m: expected metres in 0..100, got {self.range_noise_m}")
        if not self.ks or any(k <= 0 or k > 10_000 for k in self.ks):
            raise ConfigError(f"eval.ks: expected integers in 1..10000, got {list(self.ks)}")
        for m in self.methods:
            _choice("eval.methods", m, EVAL_METHODS)


@dataclass(frozen=True)
class RunConfig:
    """A whole training run: ``[model]``, ``[data]``, ``[train]``, ``[eval]``."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        if self.model.aggregator == "gem" and self.train.fusion == "srf-cluster":
            raise ConfigError("train.fusion: srf-cluster needs NetVLAD cluster blocks; model.aggregator = gem "
                              "has none (use srf, srf-learned or avg)")
        if self.train.device == "cpu":  # activations live in this machine's memory: a lower bound must fit
            s2 = self.data.image_size ** 2
            step = TRAIN_BYTES_PER_PIXEL * s2 * self.train.batch_size * (2 + self.train.num_negatives)
            check_fits("data.image_size", f"{self.data.image_size} px with train.batch_size = "
                       f"{self.train.batch_size} and train.num_negatives = {self.train.num_negatives} "
                       "(one training step)", step)
            check_fits("data.image_size", f"{self.data.image_size} px with eval.batch_size = "
                       f"{self.eval.batch_size} (one forward pass)", EVAL_BYTES_PER_PIXEL * s2 * self.eval.batch_size)


# --- bounds on the size knobs --------------------------------------------------------------------------
MAX_IMAGE_SIZE = 4096
"""data.image_size cap (pixels); beyond it one image's activations alone are gigabytes."""
TRAIN_CAPS = {"epochs": 100_000, "batch_size": 4096, "num_negatives": 1000, "neg_pool_size": 10_000_000,
              "kmeans_images": 1_000_000, "kmeans_features_per_image": 100_000, "kmeans_iters": 10_000}
TRAIN_BYTES_PER_PIXEL = 128
"""Lower bound of the activations one training image keeps for the backward pass, bytes per input pixel
(ResNet18's first stage alone stores 64 channels at 1/4 of the pixels, float32, before and after BN)."""
EVAL_BYTES_PER_PIXEL = 64
"""Lower bound of one image's forward pass without gradients (the first stage's output), bytes per pixel."""


def dataset_image_size(root: str | os.PathLike) -> tuple[int, int]:
    """(width, height) in pixels of the images of the dataset in ``root``: its manifest's camera, or, when its
    spec records none (a dataset written by another tool), its first training database image's."""
    from covpr_sim.records import DATABASE_RGB, read_manifest

    manifest = read_manifest(root)
    cam = manifest.spec.get("camera") if isinstance(manifest.spec, Mapping) else None
    if isinstance(cam, Mapping) and all(isinstance(cam.get(k), int) and cam[k] > 0 for k in ("width", "height")):
        return int(cam["width"]), int(cam["height"])
    prefix = DATABASE_RGB.split("{scene_id}")[0]
    for split in manifest.splits:
        first = sorted(p for p in manifest.files if p.startswith(prefix.format(split=split))
                       and p.endswith(".png") and not p.endswith(".depth.png"))
        if first:
            from PIL import Image

            with Image.open(Path(root) / first[0]) as im:
                return im.size
    raise ConfigError(f"data.image_size: {root} records no camera size and has no database image; set "
                      "data.image_size")


def resolve_image_size(cfg: RunConfig, root: str | os.PathLike) -> tuple[RunConfig, str | None]:
    """(``cfg`` with ``data.image_size`` decided for the dataset in ``root``, the one line that says when it
    differs from the dataset's own size, else None). 0 becomes the dataset's size (the larger side of a
    non-square camera: images are resized to squares)."""
    w, h = dataset_image_size(root)
    own = max(w, h)
    size = cfg.data.image_size or own
    if size != cfg.data.image_size:
        from dataclasses import replace

        cfg = replace(cfg, data=replace(cfg.data, image_size=size))
    shown = f"{w} px" if w == h else f"{w} x {h} px"
    if size != own or w != h:
        return cfg, f"training at {size} px on a {shown} dataset (data.image_size; 0 = the dataset's size)"
    return cfg, None


def memory_bytes() -> int:
    """The memory this process can use: physical RAM, or the cgroup limit when that is lower."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return total


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB" if n < 2**40 else f"{n / 2**40:.3g} TiB"


def check_fits(knob: str, what: str, need_bytes: float) -> None:
    """A ConfigError naming ``knob`` when ``need_bytes`` (a lower bound of what ``what`` needs) exceeds the
    memory of this machine, instead of a MemoryError (or the OOM killer) later."""
    have = memory_bytes()
    if need_bytes > have:
        raise ConfigError(f"{knob}: {what} needs at least {_gib(need_bytes)} of memory; this machine has "
                          f"{_gib(have)}")


def _choice(name: str, value: Any, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ConfigError(f"{name}: expected one of {', '.join(allowed)}, got {value!r}")


def _positive(name: str, value: Any, most: float | None = None) -> None:
    if not value > 0 or (isinstance(value, float) and not math.isfinite(value)):
        raise ConfigError(f"{name}: must be > 0, got {value!r}")
    if most is not None and value > most:
        raise ConfigError(f"{name}: must be at most {most}, got {value!r}")


def config_from_dict(data: Mapping[str, Any]) -> RunConfig:
    """Build a :class:`RunConfig` from nested plain data (a parsed TOML file or a checkpoint's copy)."""
    try:
        return config_loader.from_mapping(RunConfig, data)
    except config_loader.ConfigError as e:
        raise ConfigError(str(e)) from None


def config_to_dict(cfg: RunConfig) -> dict[str, dict[str, Any]]:
    return config_loader.to_mapping(cfg)


def apply_overrides(data: dict[str, dict[str, Any]], overrides: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Apply ``section.key=value`` strings to nested plain data (validated when the config is built)."""
    try:
        return config_loader.apply_overrides(data, overrides)
    except config_loader.ConfigError as e:
        raise ConfigError(str(e)) from None


def preset_path(name: str) -> Path:
    return Path(__file__).resolve().parent / "configs" / f"{name}.toml"


def load_config(source: str | Path, overrides: Sequence[str] = ()) -> RunConfig:
    """Read a TOML file, or a preset name (smoke, cpu, paper), apply ``--set`` overrides, validate."""
    path = Path(source)
    if not path.is_file() and str(source) in PRESETS:
        path = preset_path(str(source))
    if not path.is_file():
        from covpr_sim.errors import why_missing

        why = why_missing(path)
        if why is not None and not why.startswith("no such"):  # a symbolic-link loop, no permission
            raise ConfigError(f"{source}: {why}")
        raise ConfigError(f"{source}: no such config file (or preset: {', '.join(PRESETS)})")
    try:
        data = config_loader.load_toml(path, "training config")
    except config_loader.ConfigError as e:
        raise ConfigError(str(e)) from None
    try:
        return config_from_dict(apply_overrides(data, overrides))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def dump_toml(cfg: RunConfig) -> str:
    """The resolved config as TOML text that :func:`load_config` reads back to an equal config."""
    return config_loader.dumps_toml(config_to_dict(cfg))
