"""Helpers shared by the command-line entry points of both ``covpr-sim`` and ``covpr`` (stdlib only)."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from ..errors import UsageError

LOCK_NAME = ".{name}.covpr-lock"
"""The lock file of a single output file ``P/NAME`` (``covpr-sim preview --out``, ``bench rebuild --readme``):
``P/.NAME.covpr-lock`` in the file's real folder. An output folder needs none: its lock is held on the folder."""


def _missing_dirs(real: Path) -> list[Path]:
    """The folders of ``real`` (a resolved path) that do not exist yet, the deepest first."""
    missing = []
    while not real.exists() and not real.is_symlink() and real != real.parent:
        missing.append(real)
        real = real.parent
    return missing


def _make_dirs(missing: list[Path], path: str | os.PathLike, flag: str) -> list[Path]:
    """Create ``missing`` (deepest first) from the top; the ones this call made, deepest first."""
    made = []
    try:
        for d in reversed(missing):
            try:
                os.mkdir(d)
            except FileExistsError:  # another writer made it first: not ours to remove
                continue
            made.insert(0, d)
    except OSError as e:
        _remove_empty(made)
        raise UsageError(f"{flag}: cannot write into {str(path)!r} ({e.strerror or type(e).__name__})") from None
    return made


def _remove_empty(made: list[Path]) -> None:
    for d in made:  # deepest first; a folder something was written into stays
        with contextlib.suppress(OSError):
            os.rmdir(d)


def lock_holder(st: os.stat_result) -> str:
    """The pid holding an ``flock`` on the file or folder of ``st`` (Linux ``/proc/locks``), or "unknown"."""
    dev = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    pids, by_inode = [], []
    with contextlib.suppress(OSError):
        for line in Path("/proc/locks").read_text().splitlines():
            f = line.split()
            if len(f) < 6 or "->" in f or f[1] != "FLOCK":  # "->": a process waiting, not the holder
                continue
            if f[5] == dev:
                pids.append(f[4])
            elif f[5].rsplit(":", 1)[-1] == str(st.st_ino):  # overlay file systems may show another device
                by_inode.append(f[4])
    found = pids or (by_inode if len(by_inode) == 1 else [])
    return found[0] if found else "unknown"


def _busy(flag: str, path: str | os.PathLike, holder: str) -> UsageError:
    return UsageError(f"{flag}: {str(path)!r} is being written by another process (pid {holder}); wait for it to "
                      "finish or choose another folder")


FLOCK_UNSUPPORTED = {errno.EBADF, errno.ENOLCK, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP}
"""What ``flock`` on a folder answers where the file system cannot lock one (NFS emulates ``flock`` with
POSIX locks, which need a file open for writing): the lock falls back to a file beside the folder."""


@contextlib.contextmanager
def writer_lock(path: str | os.PathLike, flag: str = "--out", wait: bool = False) -> Iterator[None]:
    """Hold the one-writer lock of the output folder ``path`` for the whole block: an exclusive ``flock`` on
    the folder itself (an fd of its real path, opened no-follow), so every spelling of it (a symbolic link,
    ``a/b/..``, any ``TMPDIR``) meets the same lock, no file has to be created for it, and none can be
    deleted or planted under it. The folder is created when missing (and removed again at the end while
    empty, with the parents this call made). A second writer is refused (:class:`UsageError` naming the
    holder's pid, from ``/proc/locks``), or with ``wait`` blocks until the first is done (runs of one study
    sharing its datasets). The kernel drops the lock when its holder dies, so a killed writer leaves no
    stale lock. Where the file system cannot lock a folder (:data:`FLOCK_UNSUPPORTED`), the lock is a file
    beside it in its real parent, taken as :func:`file_lock` takes one."""
    real = Path(os.path.realpath(path))
    if real.exists() and not real.is_dir():
        raise UsageError(f"{flag}: {str(path)!r} exists and is not a folder")
    made = _make_dirs(_missing_dirs(real), path, flag)
    fd = -1
    try:
        fd = _lock_folder(real, path, flag, wait, made)
        if fd < 0:
            with _lock_beside(real, path, flag, wait):
                yield
        else:
            yield
    finally:
        _remove_empty(made)  # still holding the lock: a waiting writer finds the folder gone and makes it anew
        if fd >= 0:
            os.close(fd)


def _lock_folder(real: Path, path: str | os.PathLike, flag: str, wait: bool, made: list[Path]) -> int:
    """An fd of the folder ``real`` holding its ``flock``; -1 where the file system cannot lock a folder."""
    import stat

    while True:
        try:
            fd = os.open(real, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC)
        except OSError as e:
            raise UsageError(f"{flag}: cannot lock {str(path)!r} ({e.strerror or type(e).__name__})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = lock_holder(os.fstat(fd))
            os.close(fd)
            raise _busy(flag, path, holder) from None
        except OSError as e:
            os.close(fd)
            if e.errno in FLOCK_UNSUPPORTED:
                return -1
            raise UsageError(f"{flag}: cannot lock {str(path)!r} ({e.strerror or type(e).__name__})") from None
        try:  # the holder before us may have removed (or replaced) the folder: lock the one on disk
            now, ours = os.stat(real, follow_symlinks=False), os.fstat(fd)
            same = stat.S_ISDIR(now.st_mode) and (now.st_dev, now.st_ino) == (ours.st_dev, ours.st_ino)
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)
        made += _make_dirs(_missing_dirs(real), path, flag)
        time.sleep(0.01)


@contextlib.contextmanager
def file_lock(path: str | os.PathLike, flag: str = "--out") -> Iterator[None]:
    """The one-writer lock of a single output file ``path``: an exclusive ``flock`` on ``.NAME.covpr-lock``
    in the file's real folder (:data:`LOCK_NAME`), created there no-follow through an fd of that folder, and
    only ever written (the holder's pid) when it is a plain file of one link, so a planted link or hard link
    is refused and nothing outside is truncated. Refused like :func:`writer_lock`; removed at the end."""
    real = Path(os.path.realpath(path))
    if real.is_dir():
        raise UsageError(f"{flag}: {str(path)!r} is a folder; expected a file")
    made = _make_dirs(_missing_dirs(real.parent), path, flag)
    try:
        with _lock_beside(real, path, flag, wait=False):
            yield
    finally:
        _remove_empty(made)


@contextlib.contextmanager
def _lock_beside(real: Path, path: str | os.PathLike, flag: str, wait: bool) -> Iterator[None]:
    """``flock`` on ``.NAME.covpr-lock`` beside ``real`` (a resolved path), as :func:`file_lock` describes."""
    import stat

    name = LOCK_NAME.format(name=real.name)
    dfd = fd = -1
    try:
        try:
            dfd = os.open(real.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as e:
            raise UsageError(f"{flag}: cannot write into {str(real.parent)!r} ({e.strerror or type(e).__name__})"
                             ) from None
        while True:
            try:
                fd = os.open(name, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644, dir_fd=dfd)
            except OSError as e:  # ELOOP: a link planted under the lock's name
                raise UsageError(f"{flag}: cannot lock {str(path)!r}: {real.parent / name} "
                                 f"({e.strerror or type(e).__name__})") from None
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
                os.close(fd)
                fd = -1
                raise UsageError(f"{flag}: cannot lock {str(path)!r}: {real.parent / name} is not a plain file "
                                 "of its own (a link?); remove it")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or lock_holder(st)
                os.close(fd)
                fd = -1
                raise _busy(flag, path, holder) from None
            try:  # the holder before us may have removed the file after we opened it: lock the one on disk
                now = os.stat(name, dir_fd=dfd, follow_symlinks=False)
                same = (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino)
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
            fd = -1
            time.sleep(0.01)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        if fd >= 0:
            with contextlib.suppress(OSError):
                os.unlink(name, dir_fd=dfd)
            os.close(fd)
        if dfd >= 0:
            os.close(dfd)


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
