"""Training and evaluation configs: one strict TOML loader into frozen, documented dataclasses.

A config file has the sections ``[model]``, ``[data]``, ``[train]``, ``[eval]``; every section and key is
optional (defaults below) but an unknown one is an error that lists the valid keys. ``--set a.b=value``
overrides any field (the value is parsed as TOML, bare words as strings) with the same type checks. The
resolved config is written as ``RUN/config.toml`` by :func:`dump_toml` and stored in every checkpoint.

Presets ship as package data: ``smoke`` (seconds on CPU), ``cpu`` (a meaningful result on 2 cores in
about an hour), ``paper`` (the paper's settings, for a GPU); ``load_config("cpu")`` reads one.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from .errors import ConfigError

PRESETS = ("smoke", "cpu", "paper")
FUSIONS = ("none", "avg", "srf", "srf-cluster")
EVAL_METHODS = ("single", "avg", "reorder", "srf", "srf-cluster")


@dataclass(frozen=True)
class ModelConfig:
    """The network. Descriptor dimension D = num_clusters x (256 for layer3, 512 for layer4)."""

    layer: str = "layer4"
    """Last ResNet18 stage kept: "layer3" (256 channels, faster on CPU) or "layer4" (512, the paper's)."""
    num_clusters: int = 32
    """NetVLAD clusters K."""
    weights: str = "none"
    """Backbone initialisation: "none" (random), "imagenet" (downloaded only when asked) or a file path."""

    def __post_init__(self) -> None:
        _choice("model.layer", self.layer, ("layer3", "layer4"))
        _positive("model.num_clusters", self.num_clusters)


@dataclass(frozen=True)
class DataConfig:
    """How images are read and which database frames count as positives / negatives for training."""

    image_size: int = 200
    """Images are resized to image_size x image_size pixels (the paper: 200)."""
    pos_radius_m: float = 1.5
    """Training positives: database frames of the same scene within this distance of the ego, metres."""
    neg_radius_m: float = 3.0
    """Training negatives: database frames farther than this (or in another scene), metres."""
    val_fraction: float = 0.2
    """Without a ``val`` split, this fraction of the train scenes (at least one) is held out for validation."""

    def __post_init__(self) -> None:
        _positive("data.image_size", self.image_size)
        _positive("data.pos_radius_m", self.pos_radius_m)
        if self.neg_radius_m < self.pos_radius_m:
            raise ConfigError(f"data.neg_radius_m: must be >= data.pos_radius_m ({self.pos_radius_m}), "
                              f"got {self.neg_radius_m}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"data.val_fraction: expected a value in [0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class TrainConfig:
    """Triplet training with hard-negative mining (NetVLAD protocol)."""

    fusion: str = "none"
    """Query descriptor during training: "none" (single agent, ego only), "avg", "srf" or "srf-cluster"."""
    init_from: str = ""
    """Checkpoint to start from (e.g. a single-agent run's best.pt for a multi-agent run); "" = none."""
    epochs: int = 30
    batch_size: int = 4
    """Queries per optimiser step; each brings its agents, 1 positive and num_negatives negatives."""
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
    """torch intra-op threads; 0 = torch's default."""

    def __post_init__(self) -> None:
        _choice("train.fusion", self.fusion, FUSIONS)
        for f in ("epochs", "batch_size", "lr_step_epochs", "num_negatives", "neg_pool_size",
                  "cache_refresh_queries", "kmeans_images", "kmeans_features_per_image", "kmeans_iters"):
            _positive(f"train.{f}", getattr(self, f))
        _positive("train.lr", self.lr)
        _positive("train.lr_gamma", self.lr_gamma)
        _positive("train.margin", self.margin)
        for f in ("weight_decay", "max_queries_per_epoch", "num_threads", "seed"):
            if getattr(self, f) < 0:
                raise ConfigError(f"train.{f}: must be >= 0, got {getattr(self, f)}")


@dataclass(frozen=True)
class EvalConfig:
    """Recall@K evaluation (also used for validation during training)."""

    threshold_m: float = 1.5
    """A retrieved database image is correct within this distance of the ego position, metres."""
    ks: tuple[int, ...] = (1, 5, 10)
    methods: tuple[str, ...] = EVAL_METHODS
    batch_size: int = 32
    """Images per forward pass when embedding."""
    reorder_depth: int = 25
    """"reorder": each agent's top reorder_depth items are merged and ranked by summed similarity."""

    def __post_init__(self) -> None:
        _positive("eval.threshold_m", self.threshold_m)
        _positive("eval.batch_size", self.batch_size)
        _positive("eval.reorder_depth", self.reorder_depth)
        if not self.ks or any(k <= 0 for k in self.ks):
            raise ConfigError(f"eval.ks: expected positive integers, got {list(self.ks)}")
        for m in self.methods:
            _choice("eval.methods", m, EVAL_METHODS)


@dataclass(frozen=True)
class RunConfig:
    """A whole training run: ``[model]``, ``[data]``, ``[train]``, ``[eval]``."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


SECTIONS: dict[str, type] = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig, "eval": EvalConfig}


def _choice(name: str, value: Any, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ConfigError(f"{name}: expected one of {', '.join(allowed)}, got {value!r}")


def _positive(name: str, value: Any) -> None:
    if not value > 0 or (isinstance(value, float) and not math.isfinite(value)):
        raise ConfigError(f"{name}: must be > 0, got {value!r}")


def _coerce(name: str, value: Any, typ: Any) -> Any:
    """Check ``value`` against the field type (int, float, str, bool, tuple[int|str, ...])."""
    if typing.get_origin(typ) is tuple:
        inner = typing.get_args(typ)[0]
        if isinstance(value, str) and inner is str:
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: expected a list of {inner.__name__}, got {value!r}")
        return tuple(_coerce(f"{name}[{i}]", v, inner) for i, v in enumerate(value))
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    raise TypeError(typ)


def _build_section(section: str, data: Mapping[str, Any]) -> Any:
    cls = SECTIONS[section]
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{section}]: expected a table of keys, got {data!r}")
    unknown = sorted(set(data) - set(valid))
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}: unknown key; valid keys: {', '.join(valid)}")
    return cls(**{k: _coerce(f"{section}.{k}", v, hints[k]) for k, v in data.items()})


def config_from_dict(data: Mapping[str, Any]) -> RunConfig:
    """Build a :class:`RunConfig` from nested plain data (a parsed TOML file or a checkpoint's copy)."""
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"[{unknown[0]}]: unknown section; valid sections: {', '.join(SECTIONS)}")
    return RunConfig(**{s: _build_section(s, data.get(s, {})) for s in SECTIONS})


def config_to_dict(cfg: RunConfig) -> dict[str, dict[str, Any]]:
    return {s: {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(getattr(cfg, s)).items()}
            for s in SECTIONS}


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # bare words are strings: --set train.fusion=srf


def apply_overrides(data: dict[str, dict[str, Any]], overrides: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Apply ``section.key=value`` strings to nested plain data (validated when the config is built)."""
    out = {s: dict(v) for s, v in data.items()}
    for item in overrides:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise ConfigError(f"--set: expected section.key=value, got {item!r}")
        if section not in SECTIONS:
            raise ConfigError(f"--set {key}: unknown section {section!r}; valid sections: {', '.join(SECTIONS)}")
        valid = [f.name for f in dataclasses.fields(SECTIONS[section])]
        if name not in valid:
            raise ConfigError(f"--set {key}: unknown key; valid keys of [{section}]: {', '.join(valid)}")
        out.setdefault(section, {})[name] = _parse_value(value.strip())
    return out


def preset_path(name: str) -> Path:
    return Path(__file__).resolve().parent / "configs" / f"{name}.toml"


def load_config(source: str | Path, overrides: Sequence[str] = ()) -> RunConfig:
    """Read a TOML file, or a preset name (smoke, cpu, paper), apply ``--set`` overrides, validate."""
    path = Path(source)
    if not path.is_file() and str(source) in PRESETS:
        path = preset_path(str(source))
    if not path.is_file():
        raise ConfigError(f"{source}: no such config file (or preset: {', '.join(PRESETS)})")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: not a valid TOML file ({e})") from None
    try:
        return config_from_dict(apply_overrides(data, overrides))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def dump_toml(cfg: RunConfig) -> str:
    """The resolved config as TOML text that :func:`load_config` reads back to an equal config."""
    lines: list[str] = []
    for section, values in config_to_dict(cfg).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)
