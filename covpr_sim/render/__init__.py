"""Headless rendering. Importing this package chooses the GL platform (see :mod:`.backend`)."""

from .backend import GLUnavailableError, ensure_platform

__all__ = ["GLUnavailableError", "ensure_platform"]
