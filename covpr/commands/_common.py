"""Helpers shared by the subcommands."""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import TypeVar

from covpr_sim.commands._common import output_folder, writer_lock
from covpr_sim.config_loader import ConfigError as LoaderConfigError

from ..errors import UsageError

__all__ = ["check_device", "load_naming_set", "output_folder", "parse_methods", "writer_lock"]
T = TypeVar("T")
_FILE_PREFIX = re.compile(r"^\S+\.toml: ")


def load_naming_set(load: Callable[[str, Sequence[str]], T], source: str, sets: Sequence[str]) -> T:
    """``load(source, sets)`` (a config or preset loader); when the file alone loads and a ``--set`` value
    breaks it, the error names that ``--set`` instead of the file (the first one that breaks it)."""
    try:
        return load(source, sets)
    except (UsageError, LoaderConfigError) as e:
        if not sets:
            raise
        first = e
    try:
        load(source, ())
    except (UsageError, LoaderConfigError):
        raise first from None  # the file is bad by itself
    for i, item in enumerate(sets):
        try:
            load(source, sets[: i + 1])
        except (UsageError, LoaderConfigError) as e:
            msg = _FILE_PREFIX.sub("", str(e))
            key = item.partition("=")[0].strip()
            raise UsageError(f"--set {msg}" if msg.startswith(f"{key}:") else f"--set {item}: {msg}") from None
    raise first  # only the combination fails


def check_device(name: str, flag: str = "--device") -> None:
    """``--device cuda`` without a GPU is bad input named by its flag (not by a config key)."""
    if name == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UsageError(f"{flag}: 'cuda' was asked for but torch sees no GPU; use cpu or auto")


def parse_methods(text: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    if not methods:
        raise UsageError(f"--methods: expected a comma-separated list of {', '.join(allowed)}")
    for m in methods:
        if m not in allowed:
            raise UsageError(f"--methods: unknown method {m!r}; allowed: {', '.join(allowed)}")
    return methods
