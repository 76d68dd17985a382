"""Exception types for bad user input; the CLI prints ``error: <message>`` as one line and exits 2."""

from __future__ import annotations


class UsageError(ValueError):
    """Bad input from the user (a flag, a path, a value). The message names it and what is allowed."""


class ConfigError(UsageError):
    """A config file or ``--set`` override is invalid (unknown key, wrong type, value out of range)."""


class CheckpointError(UsageError):
    """A checkpoint is missing, unreadable, or does not match the config it is used with."""
