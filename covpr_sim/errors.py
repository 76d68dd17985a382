"""The one exception type for bad user input, shared by every command-line entry point, and how an OSError
becomes one line."""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator


class UsageError(ValueError):
    """Bad input from the user (a spec value, a path, a flag). The CLI prints ``error: <message>`` as one
    line and exits with code 2. The message names the field, file or value and what is allowed."""


def os_error_line(e: OSError) -> str:
    """``path: reason`` for an OSError raised while reading or writing a file."""
    where = e.filename if e.filename is not None else ""
    return f"{where}: {e.strerror}" if where and e.strerror else (e.strerror or str(e) or type(e).__name__)


@contextlib.contextmanager
def naming(path: str | os.PathLike) -> Iterator[None]:
    """Give an OSError raised inside without a file name (``write``, ``flush`` or ``fsync`` on a full disk:
    "No space left on device") the name of ``path``, so its line reads ``PATH: reason``."""
    try:
        yield
    except OSError as e:
        if e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror or os.strerror(e.errno), os.fspath(path)) from None
        raise


def why_missing(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be opened, in words ("no such file or folder", "too many levels of symbolic links"
    (a symlink loop, ELOOP), "permission denied", ...), or None when it can be looked up."""
    try:
        os.stat(path)
    except OSError as e:
        if e.errno == errno.ENOENT:
            return "no such file or folder"
        return (e.strerror or os.strerror(e.errno or 0)).lower()
    return None
