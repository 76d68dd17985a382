"""Helpers shared by the subcommands."""

from __future__ import annotations

from covpr_sim.commands._common import output_folder, writer_lock

from ..errors import UsageError

__all__ = ["check_device", "output_folder", "parse_methods", "writer_lock"]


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
