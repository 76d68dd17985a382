"""Where a benchmark's files lie (:class:`BenchFolder`): the record of a preset, its ``--out`` folder and its
dataset root that the stage bodies (:mod:`~covpr.study.bench_train`, :mod:`~covpr.study.bench_eval`,
:mod:`~covpr.study.bench_grids`, :mod:`~covpr.study.bench_report`) take instead of the whole
:class:`~covpr.study.stages.Bench`. The names inside the folder are those of :mod:`covpr.study.layout`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .layout import EVALS_DIR, RUNS_DIR, STAGES_DIR
from .preset import BenchPreset, RunSpec, run_specs


@dataclass(frozen=True)
class BenchFolder:
    """The benchmark of ``preset`` in ``out``; ``data_root`` holds the generated datasets (a role whose
    ``path`` is set lies there instead)."""

    preset: BenchPreset
    out: Path
    data_root: Path

    def data_dir(self, role: str) -> Path:
        entry = getattr(self.preset.datasets, role)
        return Path(entry.path) if entry.path else self.data_root / role

    def run_dir(self, run: str) -> Path:
        return self.out / RUNS_DIR / run

    def eval_dir(self, run: str, role: str) -> Path:
        return self.out / EVALS_DIR / run / role

    def stamp(self, stage: str) -> Path:
        return self.out / STAGES_DIR / f"{stage}.json"

    @property
    def runs(self) -> list[tuple[RunSpec, int]]:
        """(model, seed) in training order: each seed's models after the ones they start from."""
        specs = run_specs(self.preset)
        return [(r, s) for s in self.preset.bench.seeds for r in specs]


__all__ = ["BenchFolder"]
