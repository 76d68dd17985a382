"""``covpr bench``: the indoor benchmark, from dataset specs to ``report.md``, stage by stage and resumable.

Stages, in order (each one's finish is marked by an atomically written stamp ``OUT/stages/<stage>.json``
holding its wall time; a rerun skips stamped stages, and a killed run resumes inside the stage it was in:
generation with ``--resume``, training from ``last.pt``)::

    data-<role>            generate the gibson_like (main), sweep and team datasets   OUT/data/<role>/
    train-none_s<seed>     single-agent model, one per seed                           OUT/runs/<run>/
    train-<fusion>_s<seed> multi-agent model (avg, srf, ...), init_from the single one
    eval-<run>-<role>      every method on the role's test split                      OUT/evals/<run>/<role>/
    report                 results.json, plots/*.png, report.md                       OUT/

Output folder::

    OUT/bench.json      the resolved preset (a rerun with another preset is refused: use --force or a new OUT)
    OUT/results.json    every number (mean and std over seeds), spec / config / preset sha256, machine, wall times
    OUT/report.md       the report, embedding OUT/plots/*.png

Presets (``covpr/configs/bench_<name>.toml``, or a path): ``smoke`` (minutes, what ``make demo`` runs),
``cpu`` (a meaningful result on 2 cores in about 1.5 hours), ``paper`` (the paper's settings, for a GPU).
A preset names a training config (``covpr/configs``) plus overrides, the seeds, the multi-agent fusions to
train, and per dataset role a spec from ``datasets/`` with overrides (or an existing dataset ``path``).

This is the one module of :mod:`covpr` that imports the simulator beyond its records: the generator is
imported lazily, only when a dataset has to be generated (DESIGN.md section 2).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from covpr_sim.config_loader import ConfigError as RecordsConfigError
from covpr_sim.config_loader import apply_overrides, from_mapping, load_toml, to_mapping
from covpr_sim.records import dumps, write_atomic

from .config import EVAL_METHODS, FUSIONS, RunConfig, config_to_dict, load_config
from .errors import ConfigError, UsageError
from .machine import machine_info as _machine_info

BENCH_PRESETS = ("smoke", "cpu", "paper")
ROLES = ("gibson_like", "sweep", "team")
"""Dataset roles: ``gibson_like`` trains every model and ranks the methods; ``sweep`` (collaborators at
1..15 m, labelled ``condition.distance_bin_m``) and ``team`` (2..5 robots, ``condition.team_size``) are
test-only and evaluated with the models trained on ``gibson_like``."""
BENCH_JSON = "bench.json"
RESULTS_JSON = "results.json"
REPORT_MD = "report.md"
STAGES_DIR = "stages"
PLOTS_DIR = "plots"
RANKED_NPZ = "ranked.npz"
SUBSETS_JSON = "subsets.json"
FORMAT = "covpr-bench"
VERSION = 1


# --- preset ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DatasetEntry:
    """One dataset role of the benchmark."""

    spec: str = ""
    """A spec in ``datasets/`` by name (e.g. "gibson_like"), or a path to a spec TOML file."""
    set: dict = field(default_factory=dict)
    """Nested overrides of the spec, e.g. ``{camera = {width = 64, height = 64}, queries = {test = 40}}``."""
    path: str = ""
    """Use this existing dataset folder instead of generating one (then ``spec`` and ``set`` are ignored)."""


@dataclass(frozen=True)
class BenchDatasets:
    gibson_like: DatasetEntry = field(default_factory=lambda: DatasetEntry("gibson_like"))
    sweep: DatasetEntry = field(default_factory=lambda: DatasetEntry("sweep"))
    team: DatasetEntry = field(default_factory=lambda: DatasetEntry("team"))


@dataclass(frozen=True)
class BenchSettings:
    """What is trained and evaluated."""

    train_config: str = "cpu"
    """Training config for every run: a preset of ``covpr/configs`` (smoke, cpu, paper) or a TOML path."""
    seeds: tuple[int, ...] = (0,)
    """Training seeds: every model is trained once per seed and every number is averaged over them."""
    fusions: tuple[str, ...] = ("avg", "srf")
    """Multi-agent models trained per seed (each init_from that seed's single-agent model)."""
    methods: tuple[str, ...] = EVAL_METHODS
    """Evaluation methods (``single`` is always included: it is the baseline of every gain)."""
    qualitative: int = 6
    """Queries in the qualitative retrieval grid."""
    failures: int = 10
    """Queries on the failure-case page."""
    shown: int = 3
    """Top retrievals shown per method in the grids."""
    workers: int = 2
    """Generation worker processes (``--workers`` overrides)."""
    expected_minutes: float = 0.0
    """Documented run time of the preset on its intended machine (informational)."""

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ConfigError("bench.seeds: expected at least one seed")
        for f in self.fusions:
            if f not in FUSIONS or f == "none":
                raise ConfigError(f"bench.fusions: expected some of {', '.join(FUSIONS[1:])}, got {f!r}")
        for m in self.methods:
            if m not in EVAL_METHODS:
                raise ConfigError(f"bench.methods: expected some of {', '.join(EVAL_METHODS)}, got {m!r}")
        for name in ("qualitative", "failures", "shown", "workers"):
            if getattr(self, name) < (1 if name in ("shown", "workers") else 0):
                raise ConfigError(f"bench.{name}: out of range, got {getattr(self, name)}")


@dataclass(frozen=True)
class BenchPreset:
    """A whole benchmark: ``[bench]``, ``[training]`` / ``[fusion_training]`` (nested overrides of the
    training config's sections, e.g. ``[training.train] epochs = 2``; the second only for multi-agent runs)
    and ``[datasets.<role>]``."""

    name: str = "custom"
    bench: BenchSettings = field(default_factory=BenchSettings)
    training: dict = field(default_factory=dict)
    fusion_training: dict = field(default_factory=dict)
    datasets: BenchDatasets = field(default_factory=BenchDatasets)

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(("single", *self.bench.methods)))


def preset_path(name: str) -> Path:
    return Path(__file__).resolve().parent / "configs" / f"bench_{name}.toml"


def load_bench_preset(source: str | os.PathLike, overrides: Sequence[str] = ()) -> BenchPreset:
    """A preset name (smoke, cpu, paper) or TOML path, with ``--set a.b=v`` overrides, strictly checked."""
    path = Path(source)
    if not path.is_file() and str(source) in BENCH_PRESETS:
        path = preset_path(str(source))
    if not path.is_file():
        raise ConfigError(f"--preset: {source!r} is neither a preset ({', '.join(BENCH_PRESETS)}) nor a file")
    try:
        data = load_toml(path, "bench preset")
        data.setdefault("name", path.stem.removeprefix("bench_"))
        data = apply_overrides(data, overrides)
        preset = from_mapping(BenchPreset, data)
    except RecordsConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    for role in ROLES:
        entry = getattr(preset.datasets, role)
        if not entry.spec and not entry.path:
            raise ConfigError(f"{path}: datasets.{role}: give a spec or a path")
    # the training config and its overrides must be valid before anything runs
    _training_config(preset, "none", preset.bench.seeds[0], "")
    if preset.bench.fusions:
        _training_config(preset, preset.bench.fusions[0], preset.bench.seeds[0], "x.pt")
    return preset


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Nested overrides -> ``a.b=value`` strings (values as TOML/JSON literals)."""
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out += _flatten(v, key + ".")
        else:
            out.append(f"{key}={json.dumps(v)}")
    return out


def _training_config(preset: BenchPreset, fusion: str, seed: int, init_from: str) -> RunConfig:
    sets = _flatten(preset.training)
    if fusion != "none":
        sets += _flatten(preset.fusion_training)
    sets += [f"train.fusion={fusion}", f"train.seed={seed}", f"train.init_from={json.dumps(init_from)}"]
    try:
        return load_config(preset.bench.train_config, sets)
    except ConfigError as e:
        raise ConfigError(f"bench preset {preset.name!r}, training: {e}") from None


def default_specs_dir() -> Path:
    """``datasets/`` of the working directory, else of the source checkout this package lives in."""
    for cand in (Path.cwd() / "datasets", Path(__file__).resolve().parents[1] / "datasets"):
        if cand.is_dir():
            return cand
    return Path.cwd() / "datasets"


def spec_file(entry: DatasetEntry, specs_dir: Path) -> Path:
    s = entry.spec
    p = Path(s) if (s.endswith(".toml") or os.sep in s) else specs_dir / f"{s}.toml"
    if not p.is_file():
        raise UsageError(f"dataset spec {s!r}: no file {p} (pass --specs DIR with the datasets/*.toml files)")
    return p


# --- machine ------------------------------------------------------------------------------------------
def machine_info() -> str:
    return _machine_info(with_torch=True)


# --- stages -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    """One resumable step. ``run`` returns a JSON-able ``info`` dict stored in the stamp."""

    name: str
    run: Callable[[], dict[str, Any]]


class Bench:
    """The benchmark in ``out`` for ``preset``; :meth:`run` executes the stages not finished yet."""

    def __init__(self, preset: BenchPreset, out: str | os.PathLike, *, specs_dir: str | os.PathLike | None = None,
                 workers: int | None = None, progress: bool = True, log: Callable[[str], None] | None = None) -> None:
        self.preset = preset
        self.out = Path(out)
        self.specs_dir = Path(specs_dir) if specs_dir else default_specs_dir()
        self.workers = workers or preset.bench.workers
        self.progress = progress
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.ran: dict[str, bool] = {}

    # paths
    def data_dir(self, role: str) -> Path:
        entry = getattr(self.preset.datasets, role)
        return Path(entry.path) if entry.path else self.out / "data" / role

    def run_dir(self, run: str) -> Path:
        return self.out / "runs" / run

    def eval_dir(self, run: str, role: str) -> Path:
        return self.out / "evals" / run / role

    def stamp(self, stage: str) -> Path:
        return self.out / STAGES_DIR / f"{stage}.json"

    @property
    def runs(self) -> list[tuple[str, str, int]]:
        """(run name, fusion, seed) in training order: each seed's single-agent model first."""
        out = []
        for s in self.preset.bench.seeds:
            out.append((f"none_s{s}", "none", s))
            out += [(f"{f}_s{s}", f, s) for f in self.preset.bench.fusions]
        return out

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
        st = [Stage(f"data-{r}", lambda r=r: self._generate(r)) for r in ROLES if not getattr(self.preset.datasets, r).path]
        st += [Stage(f"train-{name}", lambda n=name, f=f, s=s: self._train(n, f, s)) for name, f, s in self.runs]
        st += [Stage(f"eval-{name}-{r}", lambda n=name, r=r: self._evaluate(n, r)) for name, _, _ in self.runs
               for r in ROLES]
        st.append(Stage("report", self._report))
        return st

    def run(self, force: bool = False) -> Path:
        """Run every unfinished stage; returns the path of ``report.md``."""
        self.prepare(force)
        stages = self.stages()
        self.log(f"bench {self.preset.name}: {len(stages)} stages in {self.out}")
        for i, stage in enumerate(stages, 1):
            path = self.stamp(stage.name)
            if path.is_file():
                self.ran[stage.name] = False
                self.log(f"[{i}/{len(stages)}] {stage.name}: done before, skipped")
                continue
            self.log(f"[{i}/{len(stages)}] {stage.name} ...")
            t0 = time.perf_counter()
            info = stage.run()
            wall = time.perf_counter() - t0
            self.ran[stage.name] = True
            write_atomic(path, json.dumps({"stage": stage.name, "wall_s": wall, "info": info}, indent=2) + "\n")
            self.log(f"[{i}/{len(stages)}] {stage.name}: {wall:.1f} s")
        return self.out / REPORT_MD

    # --- generation ---------------------------------------------------------------------------------
    def _generate(self, role: str) -> dict[str, Any]:
        from covpr_sim.errors import UsageError as SimUsageError
        from covpr_sim.generate import generate
        from covpr_sim.placement.queries import PlacementError
        from covpr_sim.spec import load_spec

        entry = getattr(self.preset.datasets, role)
        path = spec_file(entry, self.specs_dir)
        try:
            spec = load_spec(path, _flatten(entry.set))
            manifest = generate(spec, self.data_dir(role), workers=self.workers, resume=True,
                                mesh_base_dir=str(path.parent), progress=self.progress)
        except (RecordsConfigError, SimUsageError, PlacementError) as e:
            raise UsageError(f"datasets.{role} ({path.name}): {str(e).splitlines()[0] if str(e) else e!r}") from None
        return {"spec": str(path.name), "spec_sha256": manifest.spec_sha256, "counts": manifest.counts}

    # --- training -----------------------------------------------------------------------------------
    def _train(self, name: str, fusion: str, seed: int) -> dict[str, Any]:
        from .training.trainer import CKPT_DIR, train

        init = "" if fusion == "none" else str(self.run_dir(f"none_s{seed}") / CKPT_DIR / "best.pt")
        cfg = _training_config(self.preset, fusion, seed, init)
        run = self.run_dir(name)
        resume = (run / CKPT_DIR / "last.pt").is_file()
        if not resume and run.exists():
            shutil.rmtree(run)  # killed before its first epoch finished: nothing to keep
        run.mkdir(parents=True, exist_ok=True)
        if resume:
            self.log(f"  resuming {name} from {CKPT_DIR}/last.pt")
        s = train(cfg, self.data_dir("gibson_like"), run, resume=resume, progress=self.progress)
        return {"fusion": fusion, "seed": seed, "epochs": s.epochs, "best_epoch": s.best_epoch,
                "best_val_recall@1": s.best_recall_at_1, "train_queries": s.train_queries,
                "images_per_s": s.images_per_s, "config_sha256": config_sha256(cfg, init and f"none_s{seed}")}

    # --- evaluation ---------------------------------------------------------------------------------
    def _evaluate(self, name: str, role: str) -> dict[str, Any]:
        from .data.reader import open_split
        from .evaluation.evaluate import evaluate_model, write_results
        from .evaluation.retrieval import rank_method
        from .evaluation.sweep import collaborator_subsets
        from .models.checkpoint import load_checkpoint, load_model_state
        from .models.placenet import PlaceNet, resolve_device
        from .training.trainer import CKPT_DIR

        ckpt = self.run_dir(name) / CKPT_DIR / "best.pt"
        ck = load_checkpoint(ckpt)
        cfg = ck.config
        model = PlaceNet(cfg.model.layer, cfg.model.num_clusters, cfg.train.fusion)
        load_model_state(model, ck)
        model.to(resolve_device(cfg.train.device))  # the device the preset trains on (paper: auto)
        split = open_split(self.data_dir(role), "test")
        e = cfg.eval
        methods = self.preset.methods
        res, desc = evaluate_model(model, split, methods, cfg.data.image_size, e.ks, e.threshold_m, e.batch_size,
                                   e.reorder_depth)
        out = self.eval_dir(name, role)
        out.mkdir(parents=True, exist_ok=True)
        shown = max(self.preset.bench.shown, 1)
        ranked = {m: rank_method(desc, m, shown, cfg.model.num_clusters, e.reorder_depth) for m in methods}
        tmp = out / (RANKED_NPZ + ".tmp.npz")
        np.savez(tmp, **{m.replace("-", "_"): r for m, r in ranked.items()})
        os.replace(tmp, out / RANKED_NPZ)
        if role == "team" and desc.valid.shape[1] > 1:
            sub = collaborator_subsets(desc, split.query_position, split.db_position, split.query_scene,
                                       split.db_scene, methods, e.ks, e.threshold_m, cfg.model.num_clusters,
                                       e.reorder_depth)
            write_atomic(out / SUBSETS_JSON, json.dumps(sub.to_dict(), indent=2) + "\n")
        write_results(out, res, {"split": "test", "train_fusion": cfg.train.fusion, "run": name, "role": role,
                                 "dataset": split.manifest.name},
                      title=f"{role}: test split, model {name}")
        return {"num_queries": res.num_queries,
                "recall@1": {m: r[e.ks[0]] for m, r in res.recall.items()}}

    # --- report -------------------------------------------------------------------------------------
    def _report(self) -> dict[str, Any]:
        results = self.collect()
        from . import plots
        from .evaluation.report import render_report

        self._plots(results, plots)
        write_atomic(self.out / RESULTS_JSON, json.dumps(results, indent=2) + "\n")
        write_atomic(self.out / REPORT_MD, render_report(results))
        return {"results": RESULTS_JSON, "report": REPORT_MD}

    def collect(self) -> dict[str, Any]:
        """Aggregate every finished stage's outputs into the results.json document."""
        from .data.reader import open_split
        from .evaluation.evaluate import read_per_query
        from .evaluation.report import hardness_label, mean_std, paper_claims
        from .evaluation.sweep import (
            condition_sweeps,
            distance_sweep,
            result_from_per_query,
            team_sweep,
        )

        p = self.preset
        cfg0 = _training_config(p, "none", p.bench.seeds[0], "")
        ks = tuple(cfg0.eval.ks)
        thr = cfg0.eval.threshold_m
        methods = p.methods
        fusions = ("none", *p.bench.fusions)
        results_of: dict[tuple[str, int, str], Any] = {}
        for name, f, s in self.runs:
            for role in ROLES:
                lines = read_per_query(self.eval_dir(name, role) / "per_query.jsonl")
                results_of[(f, s, role)] = result_from_per_query(lines, ks, thr)
        seeds = p.bench.seeds

        def model_for(method: str) -> str:
            """The training fusion whose model represents ``method`` in the headline numbers."""
            if method in ("single", "reorder"):
                return "none"
            if method in fusions:
                return method
            return "srf" if (method == "srf-cluster" and "srf" in fusions) else "none"

        def rec(f: str, s: int, role: str, m: str, k: int) -> float:
            return results_of[(f, s, role)].recall[m][k]

        doc: dict[str, Any] = {"format": FORMAT, "version": VERSION, "preset": p.name,
                               "preset_sha256": hashlib.sha256(dumps(to_mapping(p)).encode()).hexdigest(),
                               "preset_resolved": to_mapping(p), "machine": machine_info(),
                               "model": f"ResNet18 to {cfg0.model.layer} + NetVLAD K={cfg0.model.num_clusters}, "
                                        f"{cfg0.data.image_size} px, weights {cfg0.model.weights}, "
                                        f"{cfg0.train.epochs} epoch(s), lr {cfg0.train.lr:g}",
                               "seeds": list(seeds), "ks": list(ks), "threshold_m": thr}
        # headline: each method with its own model, on the main dataset
        doc["methods"] = {m: {"trained_with": model_for(m),
                              **{f"recall@{k}": mean_std([rec(model_for(m), s, "gibson_like", m, k) for s in seeds])
                                 for k in ks},
                              **{f"error@{k}": mean_std([1 - rec(model_for(m), s, "gibson_like", m, k) for s in seeds])
                                 for k in ks}} for m in methods}
        for m in methods:  # collaboration at query time alone: the method's model fused minus the same model alone
            doc["methods"][m]["gain_vs_same_model_alone"] = {
                f"@{k}": mean_std([rec(model_for(m), s, "gibson_like", m, k)
                                   - rec(model_for(m), s, "gibson_like", "single", k) for s in seeds]) for k in ks}
        doc["cross_evaluation"] = {f: {m: {f"recall@{k}": mean_std([rec(f, s, "gibson_like", m, k) for s in seeds])
                                           for k in ks} for m in methods} for f in fusions}
        doc["per_dataset"] = {role: {f: {m: {f"recall@{k}": mean_std([rec(f, s, role, m, k) for s in seeds])
                                             for k in ks} for m in methods} for f in fusions} for role in ROLES}

        def grouped(role: str, fn) -> dict[str, Any] | None:
            """Group each seed's headline results with ``fn`` (EvalResult -> GroupedRecall), then mean / std."""
            per_seed = []
            for s in seeds:
                per_seed.append({m: fn(results_of[(model_for(m), s, role)]) for m in methods})
            g0 = per_seed[0]["single"]
            if not g0.values:
                return None
            out = {"key": g0.key, "values": list(g0.values), "counts": list(g0.counts), "recall": {}, "gain": {}}
            for m in methods:
                gs = [ps[m] for ps in per_seed]
                if any(g.values != g0.values for g in gs):
                    raise UsageError(f"{role}: group values differ between models; results are inconsistent")
                out["recall"][m] = {f"@{k}": mean_std([g.recall[m][:, j] for g in gs]) for j, k in enumerate(ks)}
                if m != "single":
                    out["gain"][m] = {f"@{k}": mean_std([g.recall[m][:, j] - ps["single"].recall["single"][:, j]
                                                         for g, ps in zip(gs, per_seed, strict=True)])
                                      for j, k in enumerate(ks)}
            return out

        doc["distance_sweep"] = grouped("sweep", distance_sweep)
        doc["team_size"] = grouped("team", team_sweep)
        if doc["team_size"] is not None:
            nested = {}
            for m in methods:
                subs = []
                for s in seeds:
                    path = self.eval_dir(f"{model_for(m)}_s{s}", "team") / SUBSETS_JSON
                    if path.is_file():
                        subs.append(json.loads(path.read_text()))
                if subs and m in subs[0]["recall"]:
                    nested[m] = {f"@{k}": mean_std([sb["recall"][m][f"@{k}"] for sb in subs]) for k in ks}
                    nvalues, ncounts = subs[0]["values"], subs[0]["counts"]
            if nested:
                doc["team_size"]["nested"] = {"values": nvalues, "counts": ncounts, "recall": nested}
        conds: dict[str, Any] = {}
        for key in ("occluder", "light_changed", "moved"):
            g = grouped("gibson_like", lambda r, key=key: condition_sweeps(r, (key,)).get(key) or _empty(key, ks))
            if g is not None:
                conds[key] = g
        doc["conditions"] = conds

        # datasets and how hard they are
        doc["datasets"] = {}
        for role in ROLES:
            split = open_split(self.data_dir(role), "test")
            man = split.manifest
            sr1 = mean_std([rec("none", s, role, "single", ks[0]) for s in seeds])
            conds_ = [q.condition for q in split.queries]
            ov = [o for q in split.queries for o in q.overlap]
            doc["datasets"][role] = {
                "name": man.name, "path": os.path.relpath(self.data_dir(role), self.out)
                if not getattr(p.datasets, role).path else getattr(p.datasets, role).path,
                "spec_sha256": man.spec_sha256, "counts": man.counts,
                "hardness": {"single_recall@1": sr1, "label": hardness_label(sr1["mean"]),
                             "chance_recall@1": chance_recall(split, thr),
                             "occluder_frac": _frac(conds_, "occluder"),
                             "light_changed_frac": _frac(conds_, "light_changed"),
                             "moved_frac": _frac(conds_, "moved"),
                             "mean_overlap": float(np.mean(ov)) if ov else None,
                             "mean_distance_m": float(np.mean([d for q in split.queries for d in q.distance_m]))
                             if any(q.distance_m for q in split.queries) else None}}
        # training runs and stages
        doc["training"] = {}
        for name, _, _ in self.runs:
            st = json.loads(self.stamp(f"train-{name}").read_text())
            doc["training"][name] = {**st["info"], "wall_s": st["wall_s"]}
        doc["configs"] = {name: {"sha256": r["config_sha256"], "fusion": r["fusion"], "seed": r["seed"]}
                          for name, r in doc["training"].items()}
        stages = {}
        for stage in self.stages():
            path = self.stamp(stage.name)
            if path.is_file():
                stages[stage.name] = {"wall_s": json.loads(path.read_text())["wall_s"],
                                      "skipped": not self.ran.get(stage.name, False)}
        doc["stages"] = stages
        doc["wall_time_s"] = float(sum(s["wall_s"] for s in stages.values()))
        doc["claims"] = paper_claims(doc)
        doc["failures"] = []
        doc["plots"] = {}
        return doc

    def _plots(self, results: dict[str, Any], plots) -> None:
        from .evaluation.report import arr

        ks = results["ks"]
        pdir = self.out / PLOTS_DIR
        pdir.mkdir(exist_ok=True)
        P = results["plots"]

        def ms(rec):  # mean_std -> (mean, std or None)
            return arr(rec), (arr(rec, "std") if rec["n"] > 1 else None)

        series = {m: (np.array([r[f"recall@{k}"]["mean"] for k in ks]),
                      np.array([r[f"recall@{k}"]["std"] for k in ks]) if r[f"recall@{ks[0]}"]["n"] > 1 else None)
                  for m, r in results["methods"].items()}
        plots.error_bars(series, ks, pdir / "error_rates.png",
                         title=f"error rate per method, {results['datasets']['gibson_like']['name']} test")
        P["error_rates"] = f"{PLOTS_DIR}/error_rates.png"

        def stack(d: Mapping[str, Any]) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
            out = {}
            for m, byk in d.items():
                pairs = [ms(byk[f"@{k}"]) for k in ks]
                mean = np.stack([p[0] for p in pairs], axis=1)
                std = None if pairs[0][1] is None else np.stack([p[1] for p in pairs], axis=1)
                out[m] = (mean, std)
            return out

        d = results.get("distance_sweep")
        if d:
            if d["gain"]:
                plots.gain_heatmap(stack(d["gain"]), d["values"], ks, pdir / "gain_heatmap.png",
                                   title="gain over single-agent recall (points), distance x K")
                P["gain_heatmap"] = f"{PLOTS_DIR}/gain_heatmap.png"
            plots.recall_vs_distance(stack(d["recall"]), d["values"], ks, pdir / "recall_vs_distance.png")
            P["recall_vs_distance"] = f"{PLOTS_DIR}/recall_vs_distance.png"
        t = results.get("team_size")
        if t:
            nest = t.get("nested")
            plots.recall_vs_team(stack(t["recall"]), t["values"], ks, pdir / "team_size.png",
                                 nested=stack(nest["recall"]) if nest else None,
                                 nested_values=nest["values"] if nest else None)
            P["team_size"] = f"{PLOTS_DIR}/team_size.png"
        both = {name: {m: v for m, v in stack(g["recall"]).items() if m in ("single", "avg", "srf")}
                for name, g in (results.get("conditions") or {}).items() if g["values"] == [False, True]}
        if both:
            plots.conditions_bars(both, ks, pdir / "conditions.png")
            P["conditions"] = f"{PLOTS_DIR}/conditions.png"
        qual, fails, fail_rows = self._grids(plots)
        plots.retrieval_grid(qual, pdir / "qualitative.png")
        P["qualitative"] = f"{PLOTS_DIR}/qualitative.png"
        plots.retrieval_grid(fail_rows, pdir / "failures.png",
                             title="failure cases: fusion wrong at R@1 (green = correct, red = wrong)")
        P["failures"] = f"{PLOTS_DIR}/failures.png"
        results["failures"] = fails

    def _grids(self, plots) -> tuple[list, list[dict[str, Any]], list]:
        """Qualitative rows (evenly spaced test queries) and failure rows (fusion wrong at R@1, largest
        error first) from the first seed's single-agent and fusion models on the main dataset."""
        from .data.reader import open_split
        from .data.torch_data import decode_rgb
        from .evaluation.evaluate import read_per_query

        p = self.preset
        seed = p.bench.seeds[0]
        fused = "srf" if "srf" in p.bench.fusions and "srf" in p.methods else \
            next((f for f in p.bench.fusions if f in p.methods), None)
        cfg = _training_config(p, "none", seed, "")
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


def _empty(key: str, ks: Sequence[int]):
    from .evaluation.sweep import GroupedRecall

    return GroupedRecall(key, tuple(ks), (), (), {})


def _frac(conds: Sequence[Mapping[str, Any]], key: str) -> float:
    return float(np.mean([bool(c.get(key, False)) for c in conds])) if conds else 0.0


def chance_recall(split, threshold_m: float) -> float:
    """Expected recall@1 of a database image drawn at random: mean over queries of the fraction of the
    database within ``threshold_m`` of the ego in the same scene."""
    if not len(split.queries):
        return 0.0
    same = split.query_scene[:, None] == split.db_scene[None, :]
    d = np.linalg.norm(split.query_position[:, None, :] - split.db_position[None, :, :], axis=2)
    return float(((d <= threshold_m) & same).mean(axis=1).mean())


def config_sha256(cfg: RunConfig, init_run: str = "") -> str:
    """sha256 of the resolved training config, with ``init_from`` named by run (no machine paths)."""
    d = config_to_dict(cfg)
    d["train"]["init_from"] = f"runs/{init_run}/checkpoints/best.pt" if init_run else ""
    return hashlib.sha256(dumps(d).encode()).hexdigest()


def run_bench(preset: str | os.PathLike, out: str | os.PathLike, overrides: Sequence[str] = (), *,
              force: bool = False, workers: int | None = None, specs_dir: str | None = None,
              progress: bool = True) -> tuple[Path, dict[str, bool]]:
    """Load the preset and run the benchmark; returns (report.md, stage -> ran on this call)."""
    p = load_bench_preset(preset, overrides)
    if workers is not None and not 1 <= workers <= 64:
        raise UsageError(f"--workers: expected 1..64, got {workers}")
    b = Bench(p, out, specs_dir=specs_dir, workers=workers, progress=progress)
    report = b.run(force=force)
    return report, dict(b.ran)


__all__ = ["BENCH_PRESETS", "Bench", "BenchPreset", "load_bench_preset", "machine_info", "run_bench"]
