"""How ``covpr bench`` runs its stages: one after another in this process (``local``), or as Ray tasks (``ray``).

The benchmark (:class:`covpr.study.stages.Bench`) owns the stage list, each stage's work and its stamp; a runner
only decides where and when each unfinished stage runs. A stage names the stages it ``needs`` and where it
runs: ``driver`` (this process: dataset generation, whose units fan out themselves, and the report) or a
task of kind ``train`` / ``eval``.

:class:`RayRunner` submits every stage whose needs are met as a Ray task (one CPU; ``num_gpus=1`` for a
training task when the cluster has GPUs), runs ``driver`` stages inline while the tasks proceed, and writes
each stamp here when its task returns, so a rerun skips it exactly as after a local run. Per seed, the
single-agent model trains first, then the multi-agent models that start from it run in parallel, then their
evaluations. The tasks write their run and evaluation folders under ``--out`` themselves, so on a cluster
``--out`` must be a filesystem every node mounts; seeds can also run as separate ``covpr bench`` jobs on
separate machines and be joined with ``covpr bench merge``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

RUNNERS = ("local", "ray")
WHERE = ("driver", "train", "eval")


@dataclass(frozen=True)
class Stage:
    """One resumable step. ``run`` returns a JSON-able ``info`` dict stored in the stamp.

    needs : names of the stages that must be finished first. where : "driver", "train" or "eval"."""

    name: str
    run: Callable[[], dict[str, Any]]
    needs: tuple[str, ...] = ()
    where: str = "driver"


class StageHost(Protocol):
    """What a runner needs from the benchmark."""

    def log(self, text: str) -> None: ...
    def stage_done(self, stage: Stage) -> bool: ...
    def finish_stage(self, stage: Stage, wall_s: float, info: dict[str, Any]) -> None: ...


@dataclass
class LocalRunner:
    """The stages in list order, in this process."""

    def run(self, stages: Sequence[Stage], host: StageHost) -> None:
        n = len(stages)
        for i, stage in enumerate(stages, 1):
            if host.stage_done(stage):
                host.log(f"[{i}/{n}] {stage.name}: done before, skipped")
                continue
            host.log(f"[{i}/{n}] {stage.name} ...")
            t0 = time.perf_counter()
            info = stage.run()
            wall = time.perf_counter() - t0
            host.finish_stage(stage, wall, info)
            host.log(f"[{i}/{n}] {stage.name}: {wall:.1f} s")


def _run_stage_task(stage: Stage) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    info = stage.run()
    return time.perf_counter() - t0, info


@dataclass
class RayRunner:
    """Independent stages as Ray tasks (module docstring). ``address``: None starts a local cluster of
    ``num_cpus`` CPUs (None = every core), "auto" or "HOST:PORT" joins a running one."""

    address: str | None = None
    num_cpus: int | None = None

    def run(self, stages: Sequence[Stage], host: StageHost) -> None:
        from covpr_sim.errors import UsageError as SimUsageError
        from covpr_sim.executors import check_reachable, import_ray, start_ray

        from ..errors import UsageError

        names = [s.name for s in stages]
        for s in stages:
            missing = [d for d in s.needs if d not in names[: names.index(s.name)]]
            if missing or s.where not in WHERE:
                raise ValueError(f"stage {s.name}: needs {missing} that do not come before it, or where={s.where!r}")
        n = len(stages)
        index = {s.name: i for i, s in enumerate(stages, 1)}
        done = {s.name for s in stages if host.stage_done(s)}
        for s in stages:
            if s.name in done:
                host.log(f"[{index[s.name]}/{n}] {s.name}: done before, skipped")
        if len(done) == n:
            return
        try:
            ray = import_ray()
            if self.address and self.address != "auto":
                check_reachable(self.address)
            owned = start_ray(self.address, self.num_cpus)
        except SimUsageError as e:
            raise UsageError(str(e)) from None
        gpus = ray.cluster_resources().get("GPU", 0) > 0
        task = ray.remote(max_retries=0)(_run_stage_task)
        running: dict[Any, Stage] = {}
        try:
            while len(done) < n:
                ready = [s for s in stages if s.name not in done and s not in running.values()
                         and all(d in done for d in s.needs)]
                for s in (s for s in ready if s.where != "driver"):
                    opts = {"num_cpus": 1, "num_gpus": 1 if gpus and s.where == "train" else 0}
                    running[task.options(**opts).remote(s)] = s
                    host.log(f"[{index[s.name]}/{n}] {s.name}: submitted to Ray ({opts['num_cpus']} CPU"
                             f"{', 1 GPU' if opts['num_gpus'] else ''})")
                inline = next((s for s in ready if s.where == "driver"), None)
                if inline is not None:  # runs here while the submitted tasks proceed
                    host.log(f"[{index[inline.name]}/{n}] {inline.name} ...")
                    wall, info = _run_stage_task(inline)
                    host.finish_stage(inline, wall, info)
                    done.add(inline.name)
                    host.log(f"[{index[inline.name]}/{n}] {inline.name}: {wall:.1f} s")
                    continue
                if not running:
                    raise RuntimeError(f"stages {sorted(set(names) - done)} wait for stages that cannot run")
                finished, _ = ray.wait(list(running), num_returns=1, timeout=None)
                for ref in finished:
                    s = running.pop(ref)
                    try:
                        wall, info = ray.get(ref)
                    except ray.exceptions.RayTaskError as e:
                        cause = getattr(e, "cause", None)
                        raise (cause if isinstance(cause, BaseException) else e) from None
                    host.finish_stage(s, wall, info)
                    done.add(s.name)
                    host.log(f"[{index[s.name]}/{n}] {s.name}: {wall:.1f} s (Ray task)")
        finally:
            for ref in running:
                ray.cancel(ref, force=True)
            if owned:
                ray.shutdown()


def make_runner(executor: str, address: str | None = None, num_cpus: int | None = None) -> LocalRunner | RayRunner:
    from ..errors import UsageError

    if executor not in RUNNERS:
        raise UsageError(f"--executor: expected one of {', '.join(RUNNERS)}, got {executor!r}")
    if address and executor != "ray":
        raise UsageError("--address: only with --executor ray")
    return RayRunner(address, num_cpus) if executor == "ray" else LocalRunner()
