"""Where ``covpr-sim generate`` runs its work units: in this process, in local worker processes, or as Ray tasks.

:func:`open_pool` returns ``None`` (run units here, one after another), a spawn ``ProcessPoolExecutor``
(``--workers N``) or a :class:`RayUnitPool` (``--executor ray``). The generator submits the same units with
the same arguments to any of them and waits with ``concurrent.futures.as_completed``; which one ran a unit
never changes its bytes, because every unit seeds itself from the spec (:mod:`covpr_sim.generate`).

Ray (an optional extra: ``pip install -e .[ray]``): each unit is one task (``num_cpus=1``, retried when its
worker dies). The task renders into a private scratch folder on the worker's own disk, reads back exactly
the files its result lists and returns their bytes through Ray's object store, so no shared filesystem is
needed. The driver writes them into ``--out`` with the one writer (:func:`covpr_sim.writer.write_bytes`),
checks each sha256 against the worker's, and only then resolves the unit's future, so the generator saves
the unit result after its files as always: the manifest-last, resume and checksum guarantees of
:mod:`covpr_sim.writer` hold unchanged. Without ``--address`` a local cluster is started (``--workers N > 1``
CPUs, else every core) and stopped at the end; ``--address auto|HOST:PORT`` joins a running cluster whose
nodes have the same covpr version installed (checked per unit).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import tempfile
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future, InvalidStateError
from pathlib import Path
from typing import Any

from . import __version__
from .errors import UsageError

EXECUTORS = ("local", "ray")
RAY_HINT = "Ray is not installed: pip install 'covpr[ray]' (or pip install ray)"


def check_executor(executor: str, address: str | None) -> None:
    """Refuse a bad ``--executor`` / ``--address`` before anything is written."""
    if executor not in EXECUTORS:
        raise UsageError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if address and executor != "ray":
        raise UsageError("--address: only with --executor ray")
    if executor == "ray":
        import_ray()
        if address and address != "auto":
            check_reachable(address)


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """``HOST:PORT`` must accept a TCP connection (Ray itself retries an unreachable head for minutes)."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UsageError(f"--address: expected auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise UsageError(f"--address: no Ray head answers at {address} ({e.strerror or type(e).__name__}); start "
                         "one with `ray start --head` or omit --address for a local cluster") from None


class RaySlots:
    """The scheduler's pool interface (``executors``, ``shutdown``) over one :class:`RayUnitPool`: ``slots``
    units in flight at a time; Ray places them on the cluster (scene affinity is the local pool's concern)."""

    def __init__(self, pool: RayUnitPool, slots: int) -> None:
        self.pool = pool
        self.executors = [pool] * max(1, slots)

    def shutdown(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def open_pool(executor: str, workers: int, out: Path, address: str | None = None):
    """The pool that runs the units of a dataset written to ``out`` (:class:`covpr_sim.scheduler.AffinityPool`
    or :class:`RaySlots`); None = run them in this process.

    executor : "local" (``workers`` spawn processes, one GL context each; 1 = this process) or "ray".
    address  : Ray only; None starts a local cluster, "auto" or "HOST:PORT" joins a running one.
    """
    from .scheduler import AffinityPool

    check_executor(executor, address)
    if executor == "local":
        return AffinityPool(workers) if workers > 1 else None
    pool = RayUnitPool(out, address=address, num_cpus=workers if workers > 1 else None)
    slots = workers if workers > 1 else int(pool._ray.cluster_resources().get("CPU", 2))
    return RaySlots(pool, slots)


def import_ray():
    try:
        import ray
    except ImportError:
        raise UsageError(f"--executor ray: {RAY_HINT}") from None
    return ray


def start_ray(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Connect to Ray unless already connected; returns True when this call started the connection (and so
    owns it: the caller shuts it down). Without ``address``, a local cluster of ``num_cpus`` CPUs (None =
    every core) is started with the dashboard and usage statistics off."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    kw: dict[str, Any] = {"include_dashboard": False, "logging_level": "WARNING", "log_to_driver": False,
                          "configure_logging": True}
    if address:
        kw["address"] = address
    else:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        kw["num_cpus"] = num_cpus or os.cpu_count() or 1
    try:
        ray.init(**kw)
    except (ConnectionError, ValueError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UsageError(f"--address: cannot connect to a Ray cluster at {address or 'a new local cluster'} "
                         f"({first})") from None
    return True


SCRATCH_PREFIX = "covpr-unit-"


def _remove_orphan_scratch() -> None:
    """Scratch folders of task processes that died (a killed worker never runs its cleanup)."""
    for p in Path(tempfile.gettempdir()).glob(f"{SCRATCH_PREFIX}*-*"):
        pid = p.name[len(SCRATCH_PREFIX):].split("-", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except PermissionError:
            pass  # another user's live process


def _run_unit_on_worker(fn: Callable[..., dict[str, Any]], driver_out: str, *args: Any) -> tuple[dict, dict, str]:
    """Ray task body: ``fn(*args)`` with ``driver_out`` replaced by a scratch folder; returns (result,
    {relative path: bytes} of exactly the files the result lists, this worker's covpr version)."""
    _remove_orphan_scratch()
    scratch = tempfile.mkdtemp(prefix=f"{SCRATCH_PREFIX}{os.getpid()}-")
    try:
        result = fn(*[scratch if a == driver_out else a for a in args])
        root = Path(scratch)
        files = {rel: (root / rel).read_bytes() for rel in result["files"]}
        stray = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()
                       and str(p.relative_to(root)) not in files)
        if stray:  # a file the unit wrote but did not report would silently go missing from the dataset
            raise RuntimeError(f"work unit wrote files its result does not list: {', '.join(stray[:3])}")
        return result, files, __version__
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


class RayUnitPool(Executor):
    """Runs generation units as Ray tasks and writes their files into ``out`` on the driver (module docstring).

    ``submit(fn, *args)`` takes a unit function whose arguments include ``str(out)`` (the folder it writes
    under) and that returns ``{"files": {relative path: sha256}, ...}``; the returned future resolves to that
    result once the files are written here. Large list/dict arguments shared by many units (a scene's
    database poses) are put into the object store once.
    """

    def __init__(self, out: Path, *, address: str | None = None, num_cpus: int | None = None) -> None:
        from .writer import write_bytes

        self._write_bytes = write_bytes
        self.out = Path(out)
        self._owned = start_ray(address, num_cpus)
        ray = import_ray()
        self._ray = ray
        self._task = ray.remote(num_cpus=1, max_retries=3)(_run_unit_on_worker)
        self._shared: dict[int, tuple[Any, Any]] = {}  # id(arg) -> (arg kept alive, its ObjectRef)
        self._pending: dict[Any, Future] = {}
        self._lock = threading.Lock()

    def _arg(self, a: Any) -> Any:
        if isinstance(a, (list, dict)) and len(a) > 16:
            if id(a) not in self._shared:
                self._shared[id(a)] = (a, self._ray.put(a))
            return self._shared[id(a)][1]
        return a

    def submit(self, fn: Callable[..., dict[str, Any]], /, *args: Any, **kwargs: Any) -> Future:
        if kwargs:
            raise TypeError("RayUnitPool.submit takes positional arguments only")
        ref = self._task.remote(fn, str(self.out), *[self._arg(a) for a in args])
        outer: Future = Future()
        with self._lock:
            self._pending[ref] = outer
        ref.future().add_done_callback(lambda inner, ref=ref: self._deliver(ref, inner))
        return outer

    def _deliver(self, ref: Any, inner: Future) -> None:
        """Ray's callback thread: write the unit's files, then resolve its future (never the other way)."""
        with self._lock:
            outer = self._pending.pop(ref, None)
        if outer is None or outer.done():
            return
        try:
            result, files, version = inner.result()
            if version != __version__:
                raise UsageError(f"--executor ray: a worker runs covpr {version}, this driver {__version__}; "
                                 "install the same version on every node")
            hashes: dict[str, str] = {}
            for rel, data in files.items():
                self._write_bytes(self.out, rel, data, hashes)
            bad = [rel for rel, h in hashes.items() if result["files"].get(rel) != h]
            if bad:
                raise RuntimeError(f"sha256 of {bad[0]} changed between the Ray worker and the driver")
        except BaseException as e:  # noqa: BLE001  (handed to the waiting generator)
            cause = getattr(e, "cause", None)  # RayTaskError wraps the unit's own exception
            with contextlib.suppress(InvalidStateError):  # cancelled meanwhile by shutdown()
                outer.set_exception(cause if isinstance(cause, BaseException) else e)
            return
        with contextlib.suppress(InvalidStateError):
            outer.set_result(result)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            pending = list(self._pending.items())
            self._pending.clear()
        for ref, outer in pending:
            if cancel_futures:
                outer.cancel()
            try:
                self._ray.cancel(ref)
            except Exception:  # noqa: BLE001  (already finished or the cluster is gone)
                pass
        self._shared.clear()
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()
