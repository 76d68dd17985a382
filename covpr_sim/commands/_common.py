"""Helpers shared by the command-line entry points of both ``covpr-sim`` and ``covpr`` (stdlib only)."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from ..errors import UsageError


@contextlib.contextmanager
def output_folder(path: str, force: bool, flag: str = "--out",
                  resumable: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Create ``path`` for a command's output and yield it; refuse a non-empty folder unless ``force``
    (docs/architecture.md, command-line contract) and a folder this user cannot write into. If the work inside fails
    (bad input found later, a full disk, ^C), what this command created is removed again: the folder (and
    any parents it made) when it did not exist, else the entries it added, so no half-written output is
    left looking like a result; unless ``resumable(out)`` says it holds a state to resume (a training run's
    ``last.pt``)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag}: {path!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise UsageError(f"{flag}: {path!r} is not empty; pass --force to overwrite")
    top = out.absolute()
    while not top.parent.exists():
        top = top.parent
    existed = out.exists()
    before = set(out.iterdir()) if existed else set()
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as e:
        if not existed and top.exists():
            shutil.rmtree(top, ignore_errors=True)
        raise UsageError(f"{flag}: cannot write into {path!r} ({e.strerror or type(e).__name__})") from None
    try:
        yield out
    except BaseException:
        if resumable is not None and resumable(out):
            raise
        if not existed:
            shutil.rmtree(top, ignore_errors=True)
        else:
            for p in set(out.iterdir()) - before:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
        raise
