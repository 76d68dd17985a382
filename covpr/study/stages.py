"""``covpr bench``: the stages of a study, from dataset specs to the per-query files and the report,
resumable stage by stage (orchestration only: the numbers come from :mod:`covpr.study.analysis`).

Stages, in order (each one's finish is marked by an atomically written stamp ``OUT/stages/<stage>.json``
holding its wall time; a rerun skips stamped stages, and a killed run resumes inside the stage it was in:
generation with ``--resume``, training from ``last.pt``)::

    data-<role>            generate each dataset role                          DATA/<role>/ (default OUT/data)
    train-<run>            the models of each seed, see :func:`~covpr.study.preset.run_specs`   OUT/runs/<run>/
    eval-<run>-<role>      every method on the role's test split                OUT/evals/<run>/<role>/
    grids                  qualitative and failure grids from the datasets      OUT/grids.json, OUT/plots/
    report                 per_query/, study.json, then results.json and report.md (analysis + report)

Dataset roles: ``gibson_like`` (trains the models, ranks the methods), ``sweep`` (collaborator at 1..15 m,
``condition.distance_bin_m``), ``team`` (2..5 robots), ``heading`` (yaw difference bins,
``condition.heading_bin_deg``), and ``gibson_far`` (train split only: collaborators 0.5 to 8 m away, for
the training-distance control). Every role but ``gibson_like`` is optional (no spec and no path = off).

Models per seed (``<label>_s<seed>``): ``none`` (single-agent), one per ``bench.fusions`` (started from
``none``), and the controls: ``none-ft`` (``bench.equal_training``: the single-agent model trained on for
the fusion models' epochs, no fusion, so gains can be read against equal training), ``srf-far``
(``bench.far_training``: SRF trained on ``gibson_far``), ``gem-<fusion>`` (``bench.gem_fusions``: the
GeM aggregator instead of NetVLAD). :data:`~covpr.study.preset.EVAL_ROLES` says which model is evaluated
on which dataset. The folder's files are listed in :mod:`covpr.study.layout`.

Data flows one way: the stages write ``per_query/`` and ``study.json``; the analysis reads only those; the
report reads only the analysis' ``results.json`` and the images. ``covpr bench merge`` and ``rebuild`` run
the same analysis and report on other inputs (:mod:`covpr.study.merge`).

This module holds the orchestration (:class:`Bench`: the stage list, the stamps, run and resume, the dataset
checks, the generation stage) and :func:`run_bench`; the other stages' bodies take the folder's record
(:class:`~covpr.study.bench_folder.BenchFolder`) and live beside it: training in :mod:`covpr.study.bench_train`,
the evaluations and the quality curve in :mod:`covpr.study.bench_eval`, the grids in
:mod:`covpr.study.bench_grids`, the per-query files and ``study.json`` in :mod:`covpr.study.bench_report`.

This is the one module of :mod:`covpr` that imports the simulator beyond its records: the generator is
imported lazily, only when a dataset has to be generated (docs/architecture.md, dependency direction).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from covpr_sim.config_loader import ConfigError as RecordsConfigError
from covpr_sim.config_loader import to_mapping
from covpr_sim.records import write_atomic

from ..config import GATED_METHODS as GATED
from ..errors import UsageError
from .bench_eval import _model_from_checkpoint as _model_from_checkpoint  # re-exported (tests import it here)
from .bench_eval import curve_stage, evaluate_stage, feasible_share_codes
from .bench_folder import BenchFolder
from .bench_grids import grids_stage
from .bench_report import chance_recall, dataset_meta, machine_info, report_stage
from .bench_train import optimizer_steps, train_stage
from .layout import BENCH_JSON, FORMAT, REPORT_MD, STAGES_DIR, VERSION
from .preset import (
    GATE_MODEL,
    BenchPreset,
    default_specs_dir,
    flatten_overrides,
    gate_calibration_roles,
    load_bench_preset,
    spec_file,
)
from .runner import Stage, make_runner


class Bench:
    """The benchmark in ``out`` for ``preset``; :meth:`run` executes the stages not finished yet.
    ``data_root`` holds the generated datasets (default ``out/data``; several runs of one study may share it)."""

    def __init__(self, preset: BenchPreset, out: str | os.PathLike, *, specs_dir: str | os.PathLike | None = None,
                 workers: int | None = None, progress: bool = True, log: Callable[[str], None] | None = None,
                 data_root: str | os.PathLike | None = None, executor: str = "local", address: str | None = None
                 ) -> None:
        self.preset = preset
        self.executor = executor  # "local" or "ray": how stages (and generation units) run
        self.runner = make_runner(executor, address)
        self.out = Path(out)
        self.data_root = Path(data_root) if data_root else self.out / "data"
        self.folder = BenchFolder(preset, self.out, self.data_root)  # where the stages' files lie
        self.specs_dir = Path(specs_dir) if specs_dir else default_specs_dir()
        self.workers = workers or preset.bench.workers
        self.progress = progress
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.ran: dict[str, bool] = {}

    # output folder
    def prepare(self, force: bool) -> None:
        """Create ``out``; a folder of the same preset resumes, anything else non-empty needs ``force``."""
        doc = {"format": FORMAT, "version": VERSION, "preset": to_mapping(self.preset)}
        text = json.dumps(doc, indent=2, sort_keys=True) + "\n"
        if self.out.exists() and not self.out.is_dir():
            raise UsageError(f"--out: {self.out} exists and is not a folder")
        if self.out.is_dir() and any(self.out.iterdir()):
            mine = self.out / BENCH_JSON
            if force:
                for p in self.out.iterdir():
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
            elif not mine.is_file():
                raise UsageError(f"--out: {self.out} is not empty and not a covpr bench folder; pass --force to "
                                 "overwrite")
            elif mine.read_text() != text:
                raise UsageError(f"--out: {self.out} holds a bench run of another preset or other --set values; "
                                 "pass --force to start over or choose another --out")
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / STAGES_DIR).mkdir(exist_ok=True)
        write_atomic(self.out / BENCH_JSON, text)

    def stages(self) -> list[Stage]:
        """Training datasets, the trainings, the test-only datasets, the evaluations, the report: each
        dataset is generated just before it is first needed. Each stage names the stages it needs (what the
        Ray runner schedules by); the list order runs them locally."""
        p, folder = self.preset, self.folder
        train_roles = list(dict.fromkeys(spec.role for spec, _ in folder.runs))
        test_roles = [r for r in p.roles() if r not in train_roles]
        made = {r: f"data-{r}" for r in p.roles() if not getattr(p.datasets, r).path}

        def data(roles: list[str]) -> list[Stage]:
            return [Stage(made[r], lambda r=r: self._generate(r)) for r in roles if r in made]

        st = data(train_roles)
        st += [Stage(f"train-{spec.name(s)}",
                     lambda spec=spec, s=s: train_stage(folder, spec, s, log=self.log, progress=self.progress),
                     needs=tuple(filter(None, (made.get(spec.role), spec.init and f"train-{spec.init}_s{s}",
                                               spec.match and f"train-{spec.match}_s{s}"))),
                     where="train") for spec, s in folder.runs]
        st += data(test_roles)
        cal = gate_calibration_roles(p) if any(m in GATED for m in p.methods) else ()
        st += [Stage(f"eval-{spec.name(s)}-{r}", lambda spec=spec, s=s, r=r: evaluate_stage(folder, spec, s, r),
                     needs=(f"train-{spec.name(s)}", *dict.fromkeys(
                         made[x] for x in (r, "gibson_like", *(cal if spec.label == GATE_MODEL else ())) if x in made)),
                     where="eval") for spec, s in folder.runs for r in spec.eval_roles(p)]
        if p.bench.quality_curve:
            st += [Stage(f"curve-none_s{s}-{r}", lambda s=s, r=r: curve_stage(folder, s, r),
                         needs=(f"train-none_s{s}", f"eval-none_s{s}-{r}", *((made[r],) if r in made else ())),
                         where="eval")
                   for s in p.bench.seeds for r in p.bench.curve_roles if getattr(p.datasets, r).enabled]
        st.append(Stage("grids", lambda: grids_stage(folder),
                        needs=tuple(x.name for x in st if x.name.startswith("eval-"))))
        names = [x.name for x in st] + ["report"]  # study.json lists the wall time of every stage stamped
        st.append(Stage("report", lambda: report_stage(folder, names, self.ran), needs=tuple(x.name for x in st)))
        return st

    def run(self, force: bool = False) -> Path:
        """Run every unfinished stage, holding the folder's one-writer lock; returns the path of ``report.md``."""
        from covpr_sim.commands._common import writer_lock

        with writer_lock(self.out):
            fresh = force or not self.out.exists() or (self.out.is_dir() and not any(self.out.iterdir()))
            made = not self.out.exists()
            try:
                return self._run(force)
            except UsageError:  # bad input before any stage finished: leave nothing a corrected rerun must --force
                if fresh and not any(self.ran.values()) and self.out.is_dir():
                    if made:
                        shutil.rmtree(self.out, ignore_errors=True)
                    else:
                        for p in self.out.iterdir():
                            shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink()
                raise

    def check_datasets(self) -> None:
        """Every enabled dataset's spec (with its overrides) loads, and every ``path`` holds a dataset, before
        anything is written: a typo in a later role must not fail after the first dataset and trainings."""
        from covpr_sim.records import RecordError, read_manifest
        from covpr_sim.spec import load_spec
        from scenes.errors import SpecError

        for role in self.preset.roles():
            entry = getattr(self.preset.datasets, role)
            try:
                if entry.path:
                    read_manifest(entry.path)
                else:
                    path = spec_file(entry, self.specs_dir)
                    load_spec(path, flatten_overrides(entry.set))
            except (RecordsConfigError, RecordError, SpecError) as e:
                what = "path" if entry.path else "spec"
                raise UsageError(f"datasets.{role}.{what}: {str(e).splitlines()[0] if str(e) else repr(e)}") from None

    def _run(self, force: bool) -> Path:
        self.check_datasets()
        self.prepare(force)
        stages = self.stages()
        self.log(f"bench {self.preset.name}: {len(stages)} stages in {self.out}"
                 + (" (Ray tasks)" if self.executor == "ray" else ""))
        self.runner.run(stages, self)
        return self.out / REPORT_MD

    def stage_done(self, stage: Stage) -> bool:
        """True when ``stage`` is stamped (then it counts as skipped on this call)."""
        if self.folder.stamp(stage.name).is_file():
            self.ran[stage.name] = False
            return True
        return False

    def finish_stage(self, stage: Stage, wall_s: float, info: dict[str, Any]) -> None:
        self.ran[stage.name] = True
        write_atomic(self.folder.stamp(stage.name),
                     json.dumps({"stage": stage.name, "wall_s": wall_s, "info": info}, indent=2) + "\n")

    # --- generation ---------------------------------------------------------------------------------
    def _generate(self, role: str) -> dict[str, Any]:
        from covpr_sim.errors import UsageError as SimUsageError
        from covpr_sim.generate import generate
        from covpr_sim.placement.queries import PlacementError
        from covpr_sim.spec import load_spec
        from scenes.errors import SpecError

        entry = getattr(self.preset.datasets, role)
        path = spec_file(entry, self.specs_dir)
        try:
            spec = load_spec(path, flatten_overrides(entry.set))
            manifest = generate(spec, self.folder.data_dir(role), workers=self.workers, resume=True,
                                mesh_base_dir=str(path.parent), progress=self.progress, executor=self.executor,
                                wait_for_lock=True)
        except (RecordsConfigError, SimUsageError, PlacementError, SpecError) as e:
            raise UsageError(f"datasets.{role} ({path.name}): {str(e).splitlines()[0] if str(e) else repr(e)}") from None
        return {"spec": str(path.name), "spec_sha256": manifest.spec_sha256, "counts": manifest.counts}


def run_bench(preset: str | os.PathLike, out: str | os.PathLike, overrides: Sequence[str] = (), *,
              force: bool = False, workers: int | None = None, specs_dir: str | None = None,
              progress: bool = True, data_root: str | None = None, executor: str = "local",
              address: str | None = None) -> tuple[Path, dict[str, bool]]:
    """Load the preset and run the benchmark; returns (report.md, stage -> ran on this call).
    executor : "local" (stages in order, here) or "ray" (independent stages as Ray tasks, covpr/study/runner.py)."""
    p = load_bench_preset(preset, overrides)
    if workers is not None and not 1 <= workers <= 64:
        raise UsageError(f"--workers: expected 1..64, got {workers}")
    b = Bench(p, out, specs_dir=specs_dir, workers=workers, progress=progress, data_root=data_root,
              executor=executor, address=address)
    report = b.run(force=force)
    return report, dict(b.ran)


# the stage bodies' names this module has always offered (benchmarks/ and tests/ import them from here)
__all__ = ["Bench", "chance_recall", "dataset_meta", "feasible_share_codes", "machine_info", "optimizer_steps",
           "run_bench"]
