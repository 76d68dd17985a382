"""Helpers shared by the subcommands."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError


def prepare_out(path: str, force: bool, flag: str = "--out") -> Path:
    """Create ``path``; refuse a non-empty folder unless ``force`` (docs/architecture.md section 5)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag}: {path!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise UsageError(f"{flag}: {path!r} is not empty; pass --force to overwrite")
    out.mkdir(parents=True, exist_ok=True)
    return out


def parse_methods(text: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    if not methods:
        raise UsageError(f"--methods: expected a comma-separated list of {', '.join(allowed)}")
    for m in methods:
        if m not in allowed:
            raise UsageError(f"--methods: unknown method {m!r}; allowed: {', '.join(allowed)}")
    return methods
