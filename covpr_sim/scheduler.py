"""Running generation units with scene affinity: a worker keeps to one scene while that scene has work.

Building a scene (layout, mesh, free space, moved-furniture variant, renderer and its GL upload) costs
about a second; rendering a unit of 8 query groups costs about as much. A shared work queue hands a
scene's units to every worker in turn, so every worker builds every scene. Here each worker process has
its own queue slot: it runs a scene's *scene unit*, then that scene's render units (which become known
when the scene unit returns its database poses), and only when its scene has nothing left takes a scene
no other worker holds, or finally helps the scene with the most units left. Each scene is then built
about once per dataset instead of once per worker, and the serial path (``workers = 1``) runs scene by
scene, reusing the scene unit's build for its render units, and (``ahead``) building and writing the next
scene on a helper thread while this one renders: the second core is otherwise idle in a serial run.

Scheduling decides only *where* a unit runs: every unit seeds its own generators from the spec, so the
bytes written never depend on it (tests compare 1 and 2 workers and a resumed run with a clean one).
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from .errors import UsageError


class WorkerDied(UsageError):
    """A worker process (``--workers N``) or the Ray cluster (``--executor ray``) died under a unit: not bad
    input, but reported the same way (one line naming the unit, exit 2). The units finished before it are
    kept, so ``--resume`` continues from them."""


def _lost(e: BaseException, u: Task, w: int, n: int) -> WorkerDied | None:
    """The one-line error for a unit whose worker died, or None for the unit's own exception."""
    if isinstance(e, BrokenProcessPool):
        return WorkerDied(f"--workers: worker process {w + 1} of {n} died while running unit {u.unit_id} (killed, "
                          "or out of memory?); rerun with --resume to continue from the units already done")
    mod = type(e).__module__ or ""
    if mod == "ray" or mod.startswith("ray."):  # LocalRayletDiedError, WorkerCrashedError, RaySystemError...
        first = (str(e).strip().splitlines() or [""])[0][:200]
        return WorkerDied(f"--executor ray: the cluster lost unit {u.unit_id} ({type(e).__name__}"
                          f"{': ' + first if first else ''}); rerun with --resume once the cluster is up")
    return None


class Task(Protocol):
    """A unit as the scheduler sees it: ``unit_id`` (unique) and ``scene_id`` (the affinity key)."""

    unit_id: str
    scene_id: str


class AffinityPool:
    """``workers`` spawned processes, one single-process executor each (a GL context lives in one process)."""

    def __init__(self, workers: int) -> None:
        ctx = mp.get_context("spawn")
        from .commands._common import die_with_parent

        # a worker stops when this process dies (a killed parent must not leave 300 MB workers behind)
        self.executors = [ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=die_with_parent)
                          for _ in range(workers)]

    def shutdown(self) -> None:
        for ex in self.executors:
            ex.shutdown(wait=True, cancel_futures=True)


def run_affine(
    first: Iterable[Task],
    follow_ups: Callable[[Task, Any], list[Task]],
    call: Callable[[Task], tuple[Callable[..., Any], tuple]],
    done: Callable[[Task, Any], None],
    pool: AffinityPool | None,
    cached: Callable[[Task], Any | None] = lambda t: None,
    ahead: Callable[[Task], bool] | None = None,
) -> None:
    """Run ``first`` and, transitively, the units ``follow_ups(unit, result)`` returns (same scene first).

    call(unit)   -> (function, args) to run it (in a worker when ``pool`` is given, else here).
    done(unit, result) is called in the calling process as each unit finishes (any order).
    cached(unit) -> a stored result (resumption): the unit is not run, its follow-ups are.
    ahead(unit)  -> True for units that may run on a thread (serial runs only): once a scene's first unit
                    is done, the next scene's first unit, if ``ahead`` allows it, starts on a helper thread
                    while this scene's other units run here. Results are handed to ``done`` in the same
                    order as without it.
    On an error the pending units are dropped and the error propagates.
    """
    queues: dict[str, deque[Task]] = {}
    order: list[str] = []  # scenes in first-seen order: unclaimed scenes are taken in this order

    def add(units: Iterable[Task]) -> None:
        pending = deque(units)
        while pending:
            u = pending.popleft()
            r = cached(u)
            if r is not None:
                pending.extend(follow_ups(u, r))
                continue
            if u.scene_id not in queues:
                queues[u.scene_id] = deque()
                order.append(u.scene_id)
            queues[u.scene_id].append(u)

    add(first)
    if pool is None:
        _run_serial(queues, order, add, follow_ups, call, done, ahead)
        return

    n = len(pool.executors)
    current: list[str | None] = [None] * n
    running: dict[Future, tuple[int, Task]] = {}

    def pick(w: int) -> Task | None:
        own = current[w]
        if own is not None and queues.get(own):
            return queues[own].popleft()
        held = {current[k] for k in range(n) if k != w}
        for sid in order:
            if queues[sid] and sid not in held:
                current[w] = sid
                return queues[sid].popleft()
        busiest = max(order, key=lambda s: len(queues[s]), default=None)
        if busiest is not None and queues[busiest]:
            current[w] = busiest
            return queues[busiest].pop()  # take from the far end: the holder keeps going in order
        return None

    def feed() -> None:
        idle = [w for w in range(n) if w not in {k for k, _ in running.values()}]
        for w in idle:
            u = pick(w)
            if u is None:
                continue
            fn, args = call(u)
            running[pool.executors[w].submit(fn, *args)] = (w, u)

    try:
        feed()
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                w, u = running.pop(f)
                try:
                    r = f.result()
                except BaseException as e:
                    lost = _lost(e, u, w, n)
                    if lost is None:
                        raise
                    raise lost from None
                done(u, r)
                add(follow_ups(u, r))
            feed()
    finally:
        for f in running:
            f.cancel()


def _run_serial(queues: dict[str, deque], order: list[str], add, follow_ups, call, done,
                ahead: Callable[[Task], bool] | None) -> None:
    """Scene by scene in this process; with ``ahead``, the next scene's first unit runs on a helper thread."""
    helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lookahead") if ahead else None
    started: dict[str, tuple[Task, Future]] = {}  # scene -> its first unit, running on the helper

    def start_next(i: int) -> None:
        if helper is None or i + 1 >= len(order):
            return
        nxt = order[i + 1]
        if nxt in started or not queues[nxt] or not ahead(queues[nxt][0]):
            return
        u = queues[nxt].popleft()
        fn, args = call(u)
        started[nxt] = (u, helper.submit(fn, *args))

    try:
        for i, sid in enumerate(order):
            q = queues[sid]
            while q or sid in started:
                if sid in started:
                    u, f = started.pop(sid)
                    r = f.result()
                else:
                    u = q.popleft()
                    fn, args = call(u)
                    r = fn(*args)
                done(u, r)
                add(follow_ups(u, r))
                start_next(i)
    finally:
        if helper is not None:
            helper.shutdown(wait=True, cancel_futures=True)
