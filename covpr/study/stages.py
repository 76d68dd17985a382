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

This is the one module of :mod:`covpr` that imports the simulator beyond its records: the generator is
imported lazily, only when a dataset has to be generated (docs/architecture.md, dependency direction).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from covpr_sim.config_loader import ConfigError as RecordsConfigError
from covpr_sim.config_loader import to_mapping
from covpr_sim.records import write_atomic

from ..config import GATED_METHODS as GATED
from ..errors import ConfigError, UsageError
from ..machine import machine_info as _machine_info
from .layout import (
    BENCH_JSON,
    CURVE_HITS,
    CURVE_METHODS,
    CURVE_TRAINED,
    EVALS_DIR,
    EXTRA_HITS,
    FORMAT,
    GATES_JSON,
    GRIDS_JSON,
    GROUPS_FILE,
    HITS_FILE,
    PER_QUERY_DIR,
    PLOTS_DIR,
    RANKED_NPZ,
    REPORT_MD,
    RUNS_DIR,
    STAGES_DIR,
    STUDY_JSON,
    VALUES,
    VALUES_FILE,
    VERSION,
    WHY_ROLES,
)
from .preset import (
    COMPRESSED,
    GATE_MODEL,
    BenchPreset,
    RunSpec,
    config_sha256,
    default_specs_dir,
    flatten_overrides,
    gate_calibration_roles,
    load_bench_preset,
    run_specs,
    spec_file,
    training_config,
)
from .runner import Stage, make_runner


# --- machine ------------------------------------------------------------------------------------------
def machine_info() -> str:
    return _machine_info(with_torch=True)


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
        self.specs_dir = Path(specs_dir) if specs_dir else default_specs_dir()
        self.workers = workers or preset.bench.workers
        self.progress = progress
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.ran: dict[str, bool] = {}

    # paths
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
        p = self.preset
        train_roles = list(dict.fromkeys(spec.role for spec, _ in self.runs))
        test_roles = [r for r in p.roles() if r not in train_roles]
        made = {r: f"data-{r}" for r in p.roles() if not getattr(p.datasets, r).path}

        def data(roles: list[str]) -> list[Stage]:
            return [Stage(made[r], lambda r=r: self._generate(r)) for r in roles if r in made]

        st = data(train_roles)
        st += [Stage(f"train-{spec.name(s)}", lambda spec=spec, s=s: self._train(spec, s),
                     needs=tuple(filter(None, (made.get(spec.role), spec.init and f"train-{spec.init}_s{s}",
                                               spec.match and f"train-{spec.match}_s{s}"))),
                     where="train") for spec, s in self.runs]
        st += data(test_roles)
        cal = gate_calibration_roles(p) if any(m in GATED for m in p.methods) else ()
        st += [Stage(f"eval-{spec.name(s)}-{r}", lambda spec=spec, s=s, r=r: self._evaluate(spec, s, r),
                     needs=(f"train-{spec.name(s)}", *dict.fromkeys(
                         made[x] for x in (r, "gibson_like", *(cal if spec.label == GATE_MODEL else ())) if x in made)),
                     where="eval") for spec, s in self.runs for r in spec.eval_roles(p)]
        if p.bench.quality_curve:
            st += [Stage(f"curve-none_s{s}-{r}", lambda s=s, r=r: self._curve(s, r),
                         needs=(f"train-none_s{s}", f"eval-none_s{s}-{r}", *((made[r],) if r in made else ())),
                         where="eval")
                   for s in p.bench.seeds for r in p.bench.curve_roles if getattr(p.datasets, r).enabled]
        st.append(Stage("grids", self._grids_stage, needs=tuple(x.name for x in st if x.name.startswith("eval-"))))
        st.append(Stage("report", self._report, needs=tuple(x.name for x in st)))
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
        if self.stamp(stage.name).is_file():
            self.ran[stage.name] = False
            return True
        return False

    def finish_stage(self, stage: Stage, wall_s: float, info: dict[str, Any]) -> None:
        self.ran[stage.name] = True
        write_atomic(self.stamp(stage.name), json.dumps({"stage": stage.name, "wall_s": wall_s, "info": info},
                                                        indent=2) + "\n")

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
            manifest = generate(spec, self.data_dir(role), workers=self.workers, resume=True,
                                mesh_base_dir=str(path.parent), progress=self.progress, executor=self.executor,
                                wait_for_lock=True)
        except (RecordsConfigError, SimUsageError, PlacementError, SpecError) as e:
            raise UsageError(f"datasets.{role} ({path.name}): {str(e).splitlines()[0] if str(e) else repr(e)}") from None
        return {"spec": str(path.name), "spec_sha256": manifest.spec_sha256, "counts": manifest.counts}

    # --- training -----------------------------------------------------------------------------------
    def _train(self, spec: RunSpec, seed: int) -> dict[str, Any]:
        from ..training.trainer import CKPT_DIR, SUMMARY_JSON, train

        init = str(self.run_dir(f"{spec.init}_s{seed}") / CKPT_DIR / "best.pt") if spec.init else ""
        match = None
        if spec.match:  # the equal-training control: exactly the epochs the controlled fusion model ran
            match = int(json.loads((self.run_dir(f"{spec.match}_s{seed}") / SUMMARY_JSON).read_text())["epochs_run"])
        cfg = training_config(self.preset, spec, seed, init, match)
        run = self.run_dir(spec.name(seed))
        resume = (run / CKPT_DIR / "last.pt").is_file()
        if not resume and run.exists():
            shutil.rmtree(run)  # killed before its first epoch finished: nothing to keep
        run.mkdir(parents=True, exist_ok=True)
        if resume:
            self.log(f"  resuming {spec.name(seed)} from {CKPT_DIR}/last.pt")
        s = train(cfg, self.data_dir(spec.role), run, resume=resume, progress=self.progress)
        init_run = f"{spec.init}_s{seed}" if spec.init else ""
        # the recipe shared by the seeds: an equal-training control's config before its epochs are matched
        # (the matched count is the outcome of this seed's fusion run, not part of the recipe)
        recipe = cfg if match is None else training_config(self.preset, spec, seed, init)
        return {"label": spec.label, "fusion": spec.fusion, "seed": seed, "data": spec.role, "init": spec.init,
                "matches": spec.match or None,
                "epochs": s.epochs, "best_epoch": s.best_epoch, "best_val_recall@1": s.best_recall_at_1,
                "optimizer_steps": optimizer_steps(run), "stop_reason": s.stop_reason,
                "image_size": cfg.data.image_size, "weights": cfg.model.weights, "precision": cfg.train.precision,
                "train_queries": s.train_queries, "images_per_s": s.images_per_s,
                "config_sha256": config_sha256(cfg, init_run), "recipe_sha256": config_sha256(recipe, init_run, seed=False)}

    # --- evaluation ---------------------------------------------------------------------------------
    def _load_model(self, run: str):
        from ..models.checkpoint import load_checkpoint
        from ..models.placenet import resolve_device
        from ..training.trainer import CKPT_DIR

        ck = load_checkpoint(self.run_dir(run) / CKPT_DIR / "best.pt")
        _pin_threads(ck.config)
        model = _model_from_checkpoint(ck)
        model.to(resolve_device(ck.config.train.device))  # the device the preset trains on (paper: auto)
        return model, ck.config

    def _methods_for(self, spec: RunSpec) -> tuple[str, ...]:
        methods = self.preset.methods
        if spec.label != GATE_MODEL:
            methods = tuple(m for m in methods if m not in GATED)
        if spec.label.startswith("gem-"):
            methods = tuple(m for m in methods if m != "srf-cluster")  # no cluster blocks in a GeM descriptor
        return methods

    def _evaluate(self, spec: RunSpec, seed: int, role: str) -> dict[str, Any]:
        from ..data.reader import open_split
        from ..evaluation.evaluate import evaluate_model, write_results
        from ..evaluation.retrieval import rank_method
        from .per_query import write_jsonl_gz

        name = spec.name(seed)
        model, cfg = self._load_model(name)
        split = open_split(self.data_dir(role), "test")
        e = cfg.eval
        methods = self._methods_for(spec)
        cal = self._gate_calibration(name, model, cfg) if any(m in GATED for m in methods) else None
        res, desc = evaluate_model(model, split, methods, cfg.data.image_size, e.ks, e.threshold_m, e.batch_size,
                                   e.reorder_depth, calibration=cal)
        keeps = res.keep
        out = self.eval_dir(name, role)
        out.mkdir(parents=True, exist_ok=True)
        extra: list[dict[str, Any]] = []
        if role == "team" and desc.valid.shape[1] > 1:
            extra += _subset_hits(desc, split, methods, e, model, role, seed, spec.label, keeps)
        if role == "gibson_like" and self.preset.bench.share and spec.label in COMPRESSED and spec.fusion in methods:
            extra += self._compressed_hits(model, cfg, desc, split, spec, seed)
        values: list[dict[str, Any]] = []
        if spec.label == "none" and role in WHY_ROLES and desc.valid.shape[1] > 1:
            extra_, values = _why_rows(desc, split, e, role, seed, spec.label)
            extra += extra_
        values += [{"dataset": role, "seed": int(seed), "trained": spec.label, "group": r.query_id,
                    "name": f"fused:{r.method}", "value": r.fused} for r in res.per_query if r.fused is not None]
        write_jsonl_gz(out / EXTRA_HITS, extra)
        write_jsonl_gz(out / VALUES, values)
        if role == "gibson_like":
            shown = max(self.preset.bench.shown, 1)
            ranked = {m: rank_method(desc, m, shown, model.num_clusters, e.reorder_depth, gate=model.gate_params(),
                                     keep=keeps.get(m)) for m in methods}
            tmp = out / (RANKED_NPZ + ".tmp.npz")
            np.savez(tmp, **{m.replace("-", "_"): r for m, r in ranked.items()})
            os.replace(tmp, out / RANKED_NPZ)
        write_results(out, res, {"split": "test", "train_fusion": cfg.train.fusion, "run": name, "role": role,
                                 "dataset": split.manifest.name},
                      title=f"{role}: test split, model {name}")
        return {"num_queries": res.num_queries, "recall@1": {m: r[e.ks[0]] for m, r in res.recall.items()}}

    def _gate_calibration(self, run: str, model, cfg):
        """The gates' parameters of one model, chosen on the calibration role's val split once and kept in
        ``OUT/runs/<run>/gates.json`` (every evaluation of the model uses the same)."""
        from covpr_sim.records import read_manifest

        from ..evaluation.gates import GateCalibration, calibrate_model, calibration_split

        path = self.run_dir(run) / GATES_JSON
        if path.is_file():
            return GateCalibration.from_dict(json.loads(path.read_text()))
        roles = gate_calibration_roles(self.preset)
        roots = [self.data_dir(r) for r in roles if calibration_split(read_manifest(self.data_dir(r))) == "val"]
        if not roots:
            raise ConfigError(f"datasets.{' / '.join(roles)}: the gated methods are calibrated on their val splits, "
                              "and none has val query groups")
        e = cfg.eval
        cal = calibrate_model(model, roots, "val", cfg.data.image_size, e.batch_size, e.threshold_m, e.range_noise_m)
        write_atomic(path, json.dumps(cal.to_dict(), indent=2) + "\n")
        return cal

    def _curve(self, seed: int, role: str) -> dict[str, Any]:
        """Query-time methods on every epoch checkpoint of the seed's single-agent run (``none@e<epoch>``).
        The best epoch is the ``none`` model itself: its hits are taken from that model's evaluation of the
        role (``eval-none``, the same weights and settings) instead of being computed a second time."""
        from ..data.reader import open_split
        from ..evaluation.evaluate import evaluate_model, hits_matrix
        from ..models.checkpoint import load_checkpoint
        from ..training.trainer import CKPT_DIR
        from .per_query import hit_rows, write_jsonl_gz

        run = self.run_dir(f"none_s{seed}") / CKPT_DIR
        split = open_split(self.data_dir(role), "test")
        ids = [q.query_id for q in split.queries]
        methods = tuple(m for m in CURVE_METHODS if m in self.preset.methods)
        rows: list[dict[str, Any]] = []
        epochs = sorted(run.glob("epoch_*.pt"))
        best = load_checkpoint(run / "best.pt").epoch
        done = self.eval_dir(f"none_s{seed}", role) / "per_query.jsonl"
        for path in epochs:
            ck = load_checkpoint(path)
            if ck.epoch == best and done.is_file():
                ks = ck.config.eval.ks
                rows += [r for r in _eval_hit_rows(done, role, seed, f"{CURVE_TRAINED}{best}", ks) if r["method"] in methods]
                continue
            _pin_threads(ck.config)
            model = _model_from_checkpoint(ck)
            e = ck.config.eval
            res, _ = evaluate_model(model, split, methods, ck.config.data.image_size, e.ks, e.threshold_m,
                                    e.batch_size, e.reorder_depth)
            for m in methods:
                rows += hit_rows(role, seed, f"{CURVE_TRAINED}{ck.epoch}", m, ids, hits_matrix(res, m), e.ks)
        out = self.eval_dir(f"none_s{seed}", role)
        out.mkdir(parents=True, exist_ok=True)
        write_jsonl_gz(out / CURVE_HITS, rows)
        return {"epochs": len(epochs)}

    def _compressed_hits(self, model, cfg, desc, split, spec: RunSpec, seed: int) -> list[dict[str, Any]]:
        """Hits of the model's own fusion method when collaborators send compressed descriptors (PCA fit on
        the training database of the main dataset, embedded with the same model)."""
        from ..evaluation import compression
        from ..evaluation.recall import hits_at_k
        from ..evaluation.retrieval import rank_method
        from .per_query import hit_rows

        e = cfg.eval
        train_db = compression.train_database_descriptors(model, self.data_dir("gibson_like"), cfg.data.image_size,
                                                          e.batch_size)
        ids = [q.query_id for q in split.queries]
        rows: list[dict[str, Any]] = []
        codes = feasible_share_codes(self.preset.bench.share, *train_db.shape)
        codecs = compression.fit_codecs(codes, train_db)
        for code in codes:
            shared = compression.compress_collaborators(desc, codecs[code])
            ranked = rank_method(shared, spec.fusion, max(e.ks), model.num_clusters, e.reorder_depth,
                                 gate=model.gate_params())
            hits = hits_at_k(ranked, split.query_position, split.db_position, e.ks, e.threshold_m,
                             split.query_scene, split.db_scene)
            rows += hit_rows("gibson_like", seed, spec.label, f"{spec.fusion}|{code}", ids, hits, e.ks)
        return rows

    # --- grids and report ---------------------------------------------------------------------------
    def _grids_stage(self) -> dict[str, Any]:
        """The qualitative and failure grids (images from the datasets) and grids.json, for the report."""
        from .. import plots

        qual, fails, fail_rows = self._grids(plots)
        (self.out / PLOTS_DIR).mkdir(exist_ok=True)
        plots.retrieval_grid(qual, self.out / PLOTS_DIR / "qualitative.png")
        plots.retrieval_grid(fail_rows, self.out / PLOTS_DIR / "failures.png",
                             title="failure cases: fusion wrong at R@1 (green = correct, red = wrong)")
        doc = {"plots": {"qualitative": f"{PLOTS_DIR}/qualitative.png", "failures": f"{PLOTS_DIR}/failures.png"},
               "failures": fails}
        write_atomic(self.out / GRIDS_JSON, json.dumps(doc, indent=2) + "\n")
        return {"failures": len(fails)}

    def _report(self) -> dict[str, Any]:
        from .merge import finish_report
        from .per_query import RECORD_KEY, per_query_sha256

        self.write_per_query()
        meta = self.study_meta()
        meta[RECORD_KEY] = per_query_sha256(self.out / PER_QUERY_DIR)  # what merge and rebuild check on read
        write_atomic(self.out / STUDY_JSON, json.dumps(meta, indent=2, sort_keys=True) + "\n")
        finish_report(self.out, [meta])
        return {"report": REPORT_MD}

    def write_per_query(self) -> None:
        """``OUT/per_query/``: the groups of every evaluated dataset and each seed's hits (every evaluation's
        ``per_query.jsonl`` plus its extra hits), in the portable form of :mod:`covpr.study.per_query`."""
        from ..data.reader import open_split
        from .per_query import groups_of_split, read_jsonl_gz, write_jsonl_gz

        pq = self.out / PER_QUERY_DIR
        pq.mkdir(exist_ok=True)
        ks = self._ks()
        for role in self.preset.roles(test_only=True):
            write_jsonl_gz(pq / GROUPS_FILE.format(role=role), groups_of_split(open_split(self.data_dir(role), "test")))
        for seed in self.preset.bench.seeds:
            rows: list[dict[str, Any]] = []
            values: list[dict[str, Any]] = []
            for spec, s in self.runs:
                if s != seed:
                    continue
                for role in spec.eval_roles(self.preset):
                    d = self.eval_dir(spec.name(s), role)
                    rows += _eval_hit_rows(d / "per_query.jsonl", role, s, spec.label, ks)
                    if (d / EXTRA_HITS).is_file():
                        rows += read_jsonl_gz(d / EXTRA_HITS)
                    if spec.label == "none" and (d / CURVE_HITS).is_file():
                        rows += read_jsonl_gz(d / CURVE_HITS)
                    if (d / VALUES).is_file():
                        values += read_jsonl_gz(d / VALUES)
            rows.sort(key=lambda r: (r["dataset"], r["trained"], r["method"], r["group"]))
            write_jsonl_gz(pq / HITS_FILE.format(seed=seed), rows)
            values.sort(key=lambda r: (r["dataset"], r["trained"], r["name"], r["group"]))
            write_jsonl_gz(pq / VALUES_FILE.format(seed=seed), values)

    def _ks(self) -> tuple[int, ...]:
        return tuple(training_config(self.preset, RunSpec("none", "none"), self.preset.bench.seeds[0], "").eval.ks)

    def study_meta(self) -> dict[str, Any]:
        """What the report needs besides the per-query files: preset, hashes, counts, training runs, stages."""
        from ..data.reader import open_split
        from .per_query import sha256_file

        p = self.preset
        cfg0 = training_config(p, RunSpec("none", "none"), p.bench.seeds[0], "")
        thr = cfg0.eval.threshold_m
        datasets = {}
        for role in p.roles():
            test = role in p.roles(test_only=True)
            split = open_split(self.data_dir(role), "test" if test else "train")
            datasets[role] = dataset_meta(split, thr, test)
            if test:
                datasets[role]["groups_sha256"] = sha256_file(self.out / PER_QUERY_DIR / GROUPS_FILE.format(role=role))
        training = {}
        for spec, s in self.runs:
            st = json.loads(self.stamp(f"train-{spec.name(s)}").read_text())
            training[spec.name(s)] = {**st["info"], "wall_s": st["wall_s"]}
        stages = {}
        for stage in self.stages():
            path = self.stamp(stage.name)
            if path.is_file():
                stages[stage.name] = {"wall_s": json.loads(path.read_text())["wall_s"],
                                      "skipped": not self.ran.get(stage.name, False)}
        return {"format": FORMAT, "version": VERSION, "preset": p.name, "study_sha256": p.study_sha256(),
                "preset_resolved": to_mapping(p), "seeds": list(p.bench.seeds), "methods": list(p.methods),
                "ks": list(cfg0.eval.ks), "threshold_m": thr, "machine": machine_info(),
                "descriptor_dim": cfg0.model.num_clusters * (256 if cfg0.model.layer == "layer3" else 512)
                if cfg0.model.aggregator == "netvlad" else cfg0.model.gem_dim,
                "model": f"ResNet18 to {cfg0.model.layer} + NetVLAD K={cfg0.model.num_clusters}, "
                         f"{cfg0.data.image_size} px, weights {cfg0.model.weights}",
                "regime": {"weights": cfg0.model.weights, "image_size": cfg0.data.image_size,
                           "layer": cfg0.model.layer, "precision": cfg0.train.precision},
                "training_schedule": {"single_epochs": cfg0.train.epochs,
                                      "fine_tune_epochs": training_config(
                                          p, RunSpec("x", "none", "none", fine_tune=True), p.bench.seeds[0],
                                          "x.pt").train.epochs, "lr": cfg0.train.lr},
                "gates": {spec.name(s): json.loads((self.run_dir(spec.name(s)) / GATES_JSON).read_text())
                          for spec, s in self.runs if (self.run_dir(spec.name(s)) / GATES_JSON).is_file()},
                "datasets": datasets, "training": training, "stages": stages,
                "wall_time_s": float(sum(v["wall_s"] for v in stages.values()))}

    def _grids(self, plots) -> tuple[list, list[dict[str, Any]], list]:
        """Qualitative rows (evenly spaced test queries) and failure rows (fusion wrong at R@1, largest
        error first) from the first seed's single-agent and fusion models on the main dataset."""
        from ..data.reader import open_split
        from ..data.torch_data import decode_rgb
        from ..evaluation.evaluate import read_per_query

        p = self.preset
        seed = p.bench.seeds[0]
        fused = "srf" if "srf" in p.bench.fusions and "srf" in p.methods else \
            next((f for f in p.bench.fusions if f in p.methods), None)
        cfg = training_config(p, RunSpec("none", "none"), seed, "")
        thr, size = cfg.eval.threshold_m, min(cfg.data.image_size, 96)
        split = open_split(self.data_dir("gibson_like"), "test")
        show = [("single", f"none_s{seed}")] + ([(fused, f"{fused}_s{seed}")] if fused else [])
        ranked = {}
        for m, run in show:
            with np.load(self.eval_dir(run, "gibson_like") / RANKED_NPZ) as z:
                ranked[m] = z[m.replace("-", "_")]
        per = {(r["method"], r["query_id"]): r for r in
               read_per_query(self.eval_dir(show[-1][1], "gibson_like") / "per_query.jsonl")}
        per_single = {r["query_id"]: r for r in
                      read_per_query(self.eval_dir(f"none_s{seed}", "gibson_like") / "per_query.jsonl")
                      if r["method"] == "single"}

        def img(frame):
            return decode_rgb(split.image_path(frame), size)

        def correct(qi: int, di: int) -> bool:
            return di >= 0 and split.db_scene[di] == split.query_scene[qi] and \
                float(np.linalg.norm(split.db_position[di] - split.query_position[qi])) <= thr

        def caption(q) -> str:
            c = q.condition
            tags = [t for t in ("occluder", "light_changed", "moved") if c.get(t)]
            dist = f"d={max(q.distance_m):.1f} m" if q.distance_m else ""
            return f"{q.query_id}\n{dist} {' '.join(tags)}".strip()

        def row(qi: int, extra: bool = False):
            q = split.queries[qi]
            rets = [(m, [(img(split.database[di]), correct(qi, di)) for di in ranked[m][qi] if di >= 0])
                    for m, _ in show]
            nearest = None
            if extra:
                same = np.flatnonzero(split.db_scene == split.query_scene[qi])
                if len(same):
                    d = np.linalg.norm(split.db_position[same] - split.query_position[qi], axis=1)
                    nearest = ("nearest true", img(split.database[same[int(np.argmin(d))]]))
            return plots.GridRow([img(f) for f in q.agents], rets, caption(q), nearest)

        nq = len(split.queries)
        pick = sorted(set(np.linspace(0, nq - 1, min(p.bench.qualitative, nq)).round().astype(int).tolist())) if nq else []
        qual = [row(i) for i in pick]
        fm = show[-1][0]
        wrong = [i for i, q in enumerate(split.queries) if not per[(fm, q.query_id)]["hits"]["@1"]]
        err = [per[(fm, split.queries[i].query_id)]["top1_error_m"] for i in wrong]
        order = sorted(range(len(wrong)), key=lambda j: (-(math.inf if err[j] is None else err[j]), wrong[j]))
        chosen = [wrong[j] for j in order[: p.bench.failures]]
        fails = [{"query_id": split.queries[i].query_id, "method": fm,
                  "top1_error_m": per[(fm, split.queries[i].query_id)]["top1_error_m"],
                  "single_correct": bool(per_single[split.queries[i].query_id]["hits"]["@1"]),
                  "condition": ", ".join(f"{k}={v}" for k, v in split.queries[i].condition.items()
                                         if k in ("occluder", "light_changed", "moved", "team_size"))}
                 for i in chosen]
        return qual, fails, [row(i, extra=True) for i in chosen]




def feasible_share_codes(codes: Sequence[str], num_train: int, dim: int) -> list[str]:
    """The share codes whose PCA can be fit on ``num_train`` training descriptors of ``dim`` dimensions (at
    most ``min(num_train - 1, dim)`` components); the others are left out of the curve and listed as not
    evaluated in the report."""
    from ..evaluation.compression import parse_share

    limit = min(num_train - 1, dim)
    return [c for c in codes if (parse_share(c).pca_dim or 0) <= limit]


def _pin_threads(cfg) -> None:
    """Evaluate with the thread count the model trained with (``train.num_threads``), as the training stage
    of the same process would have left it: a run resumed at an evaluation stage gives the same bytes as
    one that never stopped (thread counts round differently, :func:`covpr.training.trainer.pin_threads`)."""
    import torch

    from ..training.trainer import pin_threads

    pin_threads(cfg.train.num_threads or torch.get_num_threads())


def _eval_hit_rows(path: Path, role: str, seed: int, trained: str, ks: Sequence[int]) -> list[dict[str, Any]]:
    """An evaluation's ``per_query.jsonl`` -> the lines of ``hits_s<seed>.jsonl.gz`` (trained label ``trained``)."""
    from ..evaluation.evaluate import read_per_query

    return [{"dataset": role, "seed": seed, "trained": trained, "method": r["method"], "group": r["query_id"],
             **{f"hit@{k}": int(bool(r["hits"][f"@{k}"])) for k in ks}} for r in read_per_query(path)]


def _model_from_checkpoint(ck):
    """The PlaceNet a checkpoint's stored config describes, with its weights."""
    from ..models.checkpoint import load_model_state
    from ..models.placenet import model_from_config

    model = model_from_config(ck.config)
    load_model_state(model, ck)
    return model


def _subset_hits(desc, split, methods, e, model, role, seed, label, keeps=None) -> list[dict[str, Any]]:
    """Per-query hits of the largest groups with only their first n collaborators used (n = 0..N_max):
    method names ``<method>@first<n>``; only the full groups get rows. ``keeps``: the gated methods' (Q, N)
    gates on the whole split (a collaborator's gate does not depend on the others)."""
    from ..evaluation.recall import hits_at_k
    from ..evaluation.retrieval import rank_method
    from .per_query import hit_rows

    n_max = desc.valid.shape[1] - 1
    full = np.flatnonzero(desc.valid.all(axis=1))
    sub = desc.take_queries(full)
    ids = [split.queries[i].query_id for i in full]
    rows: list[dict[str, Any]] = []
    for n in range(n_max + 1):
        valid = sub.valid.copy()
        valid[:, n + 1:] = False
        d = replace(sub, valid=valid)
        for m in methods:
            if m == "single":
                continue
            keep = None if m not in (keeps or {}) else keeps[m][full] * valid[:, 1:]  # bool gate or weight
            ranked = rank_method(d, m, max(e.ks), model.num_clusters, e.reorder_depth, gate=model.gate_params(),
                                 keep=keep)
            hits = hits_at_k(ranked, split.query_position[full], split.db_position, e.ks, e.threshold_m,
                             split.query_scene[full], split.db_scene)
            rows += hit_rows(role, seed, label, f"{m}@first{n}", ids, hits, e.ks)
    return rows


def _why_rows(desc, split, e, role: str, seed: int, label: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Why fusion helps or not: hits of the first collaborator's descriptor alone, judged at the ego's pose
    (method ``collab``), and ``c1`` = Y0 . Y1, the similarity that SRF's gate weighs it by."""
    from ..evaluation.recall import hits_at_k
    from ..evaluation.retrieval import retrieve
    from .per_query import hit_rows

    ids = [q.query_id for q in split.queries]
    has = desc.valid[:, 1]
    collab = np.where(has[:, None], desc.agents[:, 1], desc.agents[:, 0])
    ranked = retrieve(desc.database, collab, max(e.ks))[1]
    hits = hits_at_k(ranked, split.query_position, split.db_position, e.ks, e.threshold_m, split.query_scene,
                     split.db_scene)
    keep = np.flatnonzero(has)
    rows = hit_rows(role, seed, label, "collab", [ids[i] for i in keep], hits[keep], e.ks)
    c1 = (desc.agents[:, 0] * desc.agents[:, 1]).sum(axis=1)
    values = [{"dataset": role, "seed": int(seed), "trained": label, "group": ids[i], "name": "c1",
               "value": round(float(c1[i]), 6)} for i in keep]
    return rows, values


def optimizer_steps(run: Path) -> int:
    """Optimizer steps of a training run: its ``log.jsonl`` step lines (a resumed run's log keeps them)."""
    from ..training.trainer import LOG_JSONL

    n = 0
    with open(run / LOG_JSONL, encoding="utf-8") as f:
        for line in f:
            try:
                n += json.loads(line).get("event") == "step"
            except json.JSONDecodeError:  # a torn last line (a kill): not a step
                continue
    return n


def dataset_meta(split, threshold_m: float, test: bool) -> dict[str, Any]:
    """A dataset's entry in study.json (``groups_sha256`` is added by the caller for test splits)."""
    man, dist = split.manifest, [d for g in split.queries for d in g.distance_m]
    return {"name": man.name, "spec_sha256": man.spec_sha256, "counts": man.counts, "test": test,
            "chance_recall@1": chance_recall(split, threshold_m) if test else None,
            "mean_distance_m": float(np.mean(dist)) if dist else None,
            "distance_range_m": [float(min(dist)), float(max(dist))] if dist else None}


def chance_recall(split, threshold_m: float) -> float:
    """Expected recall@1 of a database image drawn at random: mean over queries of the fraction of the
    database within ``threshold_m`` of the ego in the same scene."""
    if not len(split.queries):
        return 0.0
    fr = []
    for i in range(0, len(split.queries), 256):
        qp, qs = split.query_position[i:i + 256], split.query_scene[i:i + 256]
        same = qs[:, None] == split.db_scene[None, :]
        d = np.linalg.norm(qp[:, None, :] - split.db_position[None, :, :], axis=2)
        fr.append(((d <= threshold_m) & same).mean(axis=1))
    return float(np.concatenate(fr).mean())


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


__all__ = ["Bench", "chance_recall", "machine_info", "optimizer_steps", "run_bench"]
