"""The one exception type for bad user input, shared by every command-line entry point, and how an OSError
becomes one line."""

from __future__ import annotations


class UsageError(ValueError):
    """Bad input from the user (a spec value, a path, a flag). The CLI prints ``error: <message>`` as one
    line and exits with code 2. The message names the field, file or value and what is allowed."""


def os_error_line(e: OSError) -> str:
    """``path: reason`` for an OSError raised while reading or writing a file."""
    where = e.filename if e.filename is not None else ""
    return f"{where}: {e.strerror}" if where and e.strerror else (e.strerror or str(e) or type(e).__name__)
