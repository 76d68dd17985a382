"""Helpers shared by the command-line entry points of both ``covpr-sim`` and ``covpr`` (stdlib only)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from ..errors import UsageError

LOCK_NAME = ".{name}.covpr-lock"
"""The lock file of an output folder ``P/NAME``: ``P/.NAME.covpr-lock``, beside the folder (inside it, it
would make an empty folder non-empty)."""


def lock_path(path: str | os.PathLike) -> Path:
    """Beside the folder; where its parent cannot be written, in the temporary folder, named by the path."""
    import hashlib

    out = Path(path).absolute()
    if os.access(out.parent, os.W_OK) or not out.parent.exists():
        return out.parent / LOCK_NAME.format(name=out.name)
    return Path(tempfile.gettempdir()) / f"covpr-{hashlib.sha1(str(out).encode()).hexdigest()[:16]}.lock"


@contextlib.contextmanager
def writer_lock(path: str | os.PathLike, flag: str = "--out", wait: bool = False) -> Iterator[None]:
    """Hold the one-writer lock of the output folder ``path`` for the whole block: an exclusive ``flock``
    on its lock file, which records the holder's pid. A second writer is refused (:class:`UsageError`
    naming the holder's pid), or with ``wait`` blocks until the first is done (runs of one study sharing
    its datasets). The kernel drops the lock when its holder dies, so a killed writer leaves no stale lock;
    the file itself is removed when the block ends."""
    lock = lock_path(path)
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag}: cannot write into {str(path)!r} ({e.strerror or type(e).__name__})") from None
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise UsageError(f"{flag}: cannot write into {str(lock.parent)!r} ({e.strerror or type(e).__name__})"
                             ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise UsageError(f"{flag}: {str(path)!r} is being written by another process (pid {holder}); wait for "
                             "it to finish or choose another folder") from None
        try:  # the holder before us may have removed the file after we opened it: lock the one on disk
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
        time.sleep(0.01)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)


def die_with_parent() -> None:
    """Ask the kernel to stop this process when its parent dies (Linux ``PR_SET_PDEATHSIG``): a pool worker
    or a torchrun rank whose parent was killed must not go on computing and writing. A no-op elsewhere."""
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
        if os.getppid() == 1:  # the parent died before the call: stop now
            os.kill(os.getpid(), signal.SIGTERM)


@contextlib.contextmanager
def output_folder(path: str, force: bool, flag: str = "--out",
                  resumable: Callable[[Path], bool] | None = None,
                  restart: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Create ``path`` for a command's output and yield it; refuse a non-empty folder unless ``force``
    (docs/architecture.md, command-line contract) and a folder this user cannot write into. If the work inside fails
    (bad input found later, a full disk, ^C), what this command created is removed again: the folder (and
    any parents it made) when it did not exist, else the entries it added, so no half-written output is
    left looking like a result; unless ``resumable(out)`` says it holds a state to resume (a training run's
    ``last.pt``). A non-empty folder for which ``restart(out)`` holds (what this command leaves when it is
    killed before it has a state to resume from) is emptied and used without ``force``; it is checked under
    the writer lock, so a live writer's folder is never taken for one."""
    out = Path(path)
    top = out.absolute()
    while not top.parent.exists():
        top = top.parent
    with writer_lock(path, flag):  # held for the whole command: the emptiness check below cannot race
        if out.exists() and not out.is_dir():
            raise UsageError(f"{flag}: {path!r} exists and is not a folder")
        if out.is_dir() and any(out.iterdir()) and not force and restart is not None and restart(out):
            for p in list(out.iterdir()):
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        if out.is_dir() and any(out.iterdir()) and not force:
            raise UsageError(f"{flag}: {path!r} is not empty; pass --force to overwrite")
        with _created(out, top, flag, resumable) as made:
            yield made


@contextlib.contextmanager
def _created(out: Path, top: Path, flag: str, resumable: Callable[[Path], bool] | None) -> Iterator[Path]:
    path = str(out)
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
