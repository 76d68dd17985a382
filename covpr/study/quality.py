"""The gain of collaboration as a function of descriptor quality (issue 32, item 1).

Several checkpoints along one training (weak to strong), each evaluated **at query time** with every
fusion method on several test datasets; the analysis puts each method's gain over ``single`` against the
checkpoint's own single-agent recall@1 and tests the slope.

**Evaluation (:func:`run_curve`).** One unit of work is one checkpoint x one dataset: the checkpoint's
model embeds the dataset's test split once (:func:`covpr.evaluation.evaluate.evaluate_model`, the code
``covpr eval`` runs) and every method is ranked from those descriptors; gated methods use a calibration on
the val splits of ``calibrate_on`` (never a test split), kept per checkpoint. A unit's per-query hits are
one file, written atomically; a present file is skipped, so a killed or extended run (more checkpoints, more
datasets, more methods) recomputes only what is missing. The folder::

    OUT/quality.json                                  the plan (:class:`CurvePlan`): checkpoints with their
                                                      sha256, datasets with their manifest's, methods, K
    OUT/hits/s<seed>_e<epoch>_<dataset>.jsonl.gz      one unit: rows of covpr.study.per_query.hit_rows,
                                                      trained label ``none@e<epoch>`` (layout.CURVE_TRAINED)
    OUT/calibration/s<seed>_e<epoch>.json             the gates' calibration of one checkpoint (gated methods)
    OUT/per_query/groups_<dataset>.jsonl.gz           the test groups (covpr.study.per_query.GroupInfo)
    OUT/per_query/hits_s<seed>.jsonl.gz               the units of one seed gathered (the study's format)
    OUT/quality_results.json, OUT/quality.md, OUT/plots/quality_curve.png

A *seed* is a training seed: the checkpoints of one training run share it. Runs of other seeds, or of other
checkpoints of the same seed, made anywhere, merge (:func:`merge_runs`) when their datasets are the same
bytes (manifest sha256) and no (seed, epoch) names two different checkpoint files.

**Analysis (:func:`analyse`).** Per dataset, the *pools* of groups: all of them; on a dataset that labels
distance bins (the sweep) also near (<= :data:`NEAR_M`) and far (>= :data:`FAR_M`) and each bin; where some
but not all ego views are degraded, the degraded ones. Per pool and checkpoint: single R@1 and each
method's gain, with the paired hierarchical bootstrap of :mod:`covpr.evaluation.stats` (buildings with
replacement, keeping their groups, and seeds; one draw shared by every checkpoint and method) and the exact
query-level sign-flip p-value, Holm-adjusted over the checkpoints of one method and pool. The slope of the
gain against single R@1 over the checkpoints is tested two ways:

- **bootstrap (primary):** each replicate recomputes every checkpoint's single R@1 (x) and gain (y) on the
  same drawn buildings and seeds and fits the least-squares slope over the checkpoints, so the interval
  holds the correlation between checkpoints (they share their queries) and the error in x;
- **weighted least squares (secondary):** statsmodels' WLS of y on x with weights 1 / SE(y)^2, which treats
  the checkpoints as independent and x as exact (its interval is too narrow when they are not).

Slopes are in gain (recall fraction) per unit of single-agent recall@1. The gain contains -x itself, so a
slope of -1 means the fused recall stays put while single recall rises, 0 that both rise together. The one figure
(:func:`plot_quality_curve`) draws, per pool, each method's gain against single R@1 as points with error
bars on both axes (no line or band between checkpoints: they are separate models).
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UsageError
from ..evaluation.stats import (
    NUM_RESAMPLES,
    Estimate,
    Resample,
    _bootstrap,
    adjust,
    format_p,
    gain_estimate,
    recall_estimate,
)
from .analysis import BOOTSTRAP_SEED, resample_for
from .layout import CURVE_METHODS, CURVE_TRAINED, GROUPS_FILE, HITS_FILE, PER_QUERY_DIR, PLOTS_DIR
from .per_query import Study, read_jsonl_gz, sha256_file, write_jsonl_gz

PLAN_JSON = "quality.json"
HITS_DIR = "hits"
UNIT_FILE = "s{seed}_e{epoch:03d}_{dataset}.jsonl.gz"
"""One checkpoint x one dataset, in ``OUT/hits/``."""
CALIBRATION_FILE = "calibration/s{seed}_e{epoch:03d}.json"
RESULTS_JSON = "quality_results.json"
REPORT_MD = "quality.md"
PLOT_PNG = f"{PLOTS_DIR}/quality_curve.png"
FORMAT = "covpr-quality-curve"
VERSION = 1
NEAR_M = 1.5
"""The near pool of a dataset with distance bins: groups whose collaborators are at most this far, metres."""
FAR_M = 3.0
"""The far pool: groups whose collaborators are at least this far, metres."""
SPAN_TARGET = 0.40
"""The single-agent R@1 the checkpoints should span on the primary dataset (issue 32)."""
PRIMARY = "gibson_like"
DEFAULT_METHODS = CURVE_METHODS
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")
_UNIT = re.compile(r"s(\d+)_e(\d+)_(.+)\.jsonl\.gz")


# --- the plan ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CurveCheckpoint:
    """One checkpoint of the curve. seed: its training seed; epoch: completed epochs (its label in the
    per-query files is ``none@e<epoch>``); path: where it was read (informative only); sha256: its bytes."""

    seed: int
    epoch: int
    path: str
    sha256: str

    @property
    def label(self) -> str:
        return f"{CURVE_TRAINED}{self.epoch}"


@dataclass(frozen=True)
class CurveDataset:
    """One test dataset. name: its role in the analysis (file names, tables); root: its folder (informative
    only: a merge may read units made elsewhere); manifest_sha256: the bytes the units were made on."""

    name: str
    root: str
    manifest_sha256: str


@dataclass(frozen=True)
class CurvePlan:
    """What one output folder holds: evaluations of every checkpoint on every dataset with ``methods``,
    recall@K at ``ks``, correct within ``threshold_m`` metres of the ego."""

    ks: tuple[int, ...]
    threshold_m: float
    methods: tuple[str, ...]
    checkpoints: tuple[CurveCheckpoint, ...]
    datasets: tuple[CurveDataset, ...]
    calibrate_on: tuple[str, ...] = ()

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(sorted({c.seed for c in self.checkpoints}))

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "ks": list(self.ks), "threshold_m": self.threshold_m,
                "methods": list(self.methods), "calibrate_on": list(self.calibrate_on),
                "checkpoints": [{"seed": c.seed, "epoch": c.epoch, "path": c.path, "sha256": c.sha256}
                                for c in self.checkpoints],
                "datasets": [{"name": d.name, "root": d.root, "manifest_sha256": d.manifest_sha256}
                             for d in self.datasets]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str) -> CurvePlan:
        if d.get("format") != FORMAT or d.get("version") != VERSION:
            raise UsageError(f"{where}: not a {FORMAT} plan of version {VERSION}")
        try:
            return cls(tuple(int(k) for k in d["ks"]), float(d["threshold_m"]), tuple(d["methods"]),
                       tuple(CurveCheckpoint(int(c["seed"]), int(c["epoch"]), str(c["path"]), str(c["sha256"]))
                             for c in d["checkpoints"]),
                       tuple(CurveDataset(str(x["name"]), str(x["root"]), str(x["manifest_sha256"]))
                             for x in d["datasets"]),
                       tuple(d.get("calibrate_on", ())))
        except (KeyError, TypeError, ValueError) as e:
            raise UsageError(f"{where}: malformed plan ({type(e).__name__}: {e})") from None

    def union(self, other: CurvePlan) -> CurvePlan:
        """Both plans in one; raises :class:`UsageError` when they disagree on K, the threshold, a dataset's
        bytes or the checkpoint of a (seed, epoch). Methods: those of both (units lacking one are redone)."""
        if self.ks != other.ks or self.threshold_m != other.threshold_m:
            raise UsageError(f"ks / threshold_m: {list(other.ks)} within {other.threshold_m} m, but the folder holds "
                             f"{list(self.ks)} within {self.threshold_m} m; use another --out")
        ck = {(c.seed, c.epoch): c for c in self.checkpoints}
        for c in other.checkpoints:
            mine = ck.get((c.seed, c.epoch))
            if mine is not None and mine.sha256 != c.sha256:
                raise UsageError(f"--checkpoint: {c.path} is seed {c.seed} epoch {c.epoch}, but the folder holds "
                                 f"another file for it ({mine.path}); pass --seed for another training or use another --out")
            ck.setdefault((c.seed, c.epoch), c)
        ds = {d.name: d for d in self.datasets}
        for d in other.datasets:
            mine = ds.get(d.name)
            if mine is not None and mine.manifest_sha256 != d.manifest_sha256:
                raise UsageError(f"--data: {d.name} at {d.root} is not the dataset the folder was made on "
                                 f"({mine.root}, another manifest); name it differently or use another --out")
            ds.setdefault(d.name, d)
        return CurvePlan(self.ks, self.threshold_m, tuple(dict.fromkeys((*self.methods, *other.methods))),
                         tuple(ck[k] for k in sorted(ck)), tuple(ds[k] for k in sorted(ds)),
                         tuple(dict.fromkeys((*self.calibrate_on, *other.calibrate_on))))


def _check_methods(methods: Sequence[str]) -> tuple[str, ...]:
    from ..config import EVAL_METHODS

    bad = [m for m in methods if m not in EVAL_METHODS]
    if bad:
        raise UsageError(f"--methods: {bad[0]!r} is not a method; expected some of {', '.join(EVAL_METHODS)}")
    if not methods:
        raise UsageError("--methods: give at least one method besides single")
    return tuple(dict.fromkeys(("single", *methods)))


def parse_dataset(arg: str) -> CurveDataset:
    """``NAME=DIR`` or ``DIR`` (named by its manifest) -> the dataset, checked to have a test split."""
    from covpr_sim.records import RecordError, read_manifest_with_sha256

    name, sep, root = arg.partition("=")
    if not sep:
        name, root = "", arg
    try:
        manifest, sha = read_manifest_with_sha256(root)
    except (OSError, RecordError) as e:  # a missing folder or manifest: one line naming it
        raise UsageError(f"--data: {root} is not a complete dataset ({str(e).splitlines()[0] if str(e) else e})") from None
    name = name or manifest.name
    if not _NAME.fullmatch(name):
        raise UsageError(f"--data: dataset name {name!r} must be letters, digits, '_' or '-' (pass NAME=DIR)")
    if not (manifest.counts.get("test") or {}).get("queries"):
        raise UsageError(f"--data: {root} has no test query groups")
    return CurveDataset(name, str(root), sha)


def make_plan(checkpoints: Sequence[str | Path], datasets: Sequence[str], methods: Sequence[str] = DEFAULT_METHODS,
              seed: int | None = None, calibrate_on: Sequence[str | Path] = (), epoch_offset: int = 0) -> CurvePlan:
    """The plan of one run from the command line's values. ``checkpoints``: ``.pt`` files or run folders
    (their ``checkpoints/epoch_*.pt``); ``seed``: the training seed (default: each checkpoint's
    ``train.seed``); ``epoch_offset``: epochs trained before these checkpoints' run began (a later segment
    of one training, resumed from an earlier run's model, counts its epochs after the earlier ones). Two
    files of one (seed, epoch) are refused."""
    from ..models.checkpoint import load_checkpoint
    from ..models.fusion import GATED
    from ..training.trainer import epoch_checkpoints

    if epoch_offset < 0:
        raise UsageError(f"--epoch-offset: epochs trained before these checkpoints, >= 0; got {epoch_offset}")
    methods = _check_methods([m for m in methods if m != "single"])
    cal = tuple(str(c) for c in calibrate_on)
    if any(m in GATED for m in methods) and not cal:
        raise UsageError(f"--calibrate-on: {', '.join(m for m in methods if m in GATED)} are calibrated on val "
                         "splits; pass the datasets whose val split calibrates them")
    ds = [parse_dataset(d) for d in datasets]
    if not ds:
        raise UsageError("--data: give at least one test dataset")
    names = [d.name for d in ds]
    if len(set(names)) != len(names):
        raise UsageError(f"--data: two datasets are named {next(n for n in names if names.count(n) > 1)!r}; pass NAME=DIR")
    files: list[Path] = []
    for c in checkpoints:
        p = Path(c)
        if p.is_dir():
            found = epoch_checkpoints(p)
            if not found:
                raise UsageError(f"--checkpoint: {p} holds no checkpoints/epoch_*.pt")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise UsageError(f"--checkpoint: {p} is neither a checkpoint file nor a run folder")
    if not files:
        raise UsageError("--checkpoint: give at least one checkpoint or run folder")
    cks: dict[tuple[int, int], CurveCheckpoint] = {}
    ks, thr = None, None
    for p in files:
        ck = load_checkpoint(p)
        e = ck.config.eval
        if ks is None:
            ks, thr = tuple(int(k) for k in e.ks), float(e.threshold_m)
        elif (tuple(e.ks), float(e.threshold_m)) != (ks, thr):
            raise UsageError(f"--checkpoint: {p} evaluates recall@{list(e.ks)} within {e.threshold_m} m, the others "
                             f"@{list(ks)} within {thr} m; the curve needs one protocol")
        if "srf-cluster" in methods and ck.config.model.aggregator != "netvlad":
            raise UsageError(f"--methods: srf-cluster needs NetVLAD cluster blocks, but {p} has model.aggregator = "
                             f"{ck.config.model.aggregator}; leave srf-cluster out")
        s = int(ck.config.train.seed if seed is None else seed)
        c = CurveCheckpoint(s, int(ck.epoch) + epoch_offset, str(p), sha256_file(p))
        prev = cks.get((s, c.epoch))
        if prev is not None and prev.sha256 != c.sha256:
            raise UsageError(f"--checkpoint: {prev.path} and {p} are both seed {s} epoch {c.epoch}; pass one of them "
                             "(or run the other with --seed)")
        cks[(s, c.epoch)] = c
    return CurvePlan(ks, thr, methods, tuple(cks[k] for k in sorted(cks)), tuple(sorted(ds, key=lambda d: d.name)), cal)


def read_plan(out: str | Path) -> CurvePlan | None:
    p = Path(out) / PLAN_JSON
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise UsageError(f"{p}: not JSON") from None
    return CurvePlan.from_dict(doc, str(p))


def _write_plan(out: Path, plan: CurvePlan) -> None:
    from covpr_sim.records import write_atomic

    write_atomic(out / PLAN_JSON, json.dumps(plan.to_dict(), indent=2) + "\n")


# --- evaluation ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSummary:
    """What :func:`run_curve` did: units evaluated now, units found done, seconds spent evaluating."""

    evaluated: tuple[str, ...]
    skipped: tuple[str, ...]
    seconds: float


def unit_path(out: Path, seed: int, epoch: int, dataset: str) -> Path:
    return out / HITS_DIR / UNIT_FILE.format(seed=seed, epoch=epoch, dataset=dataset)


def _unit_methods(path: Path) -> set[str]:
    return {str(r.get("method")) for r in read_jsonl_gz(path)}


def _groups_rows(root: str) -> list[dict[str, Any]]:
    from ..data.reader import open_split
    from .per_query import groups_of_split

    return groups_of_split(open_split(root, "test"))


def _write_groups(out: Path, plan: CurvePlan) -> None:
    """``per_query/groups_<dataset>.jsonl.gz`` of every dataset; a present file must hold the same groups."""
    pq = out / PER_QUERY_DIR
    pq.mkdir(parents=True, exist_ok=True)
    for d in plan.datasets:
        path = pq / GROUPS_FILE.format(role=d.name)
        if path.is_file():
            continue  # the plan's manifest sha256 already pins the dataset's bytes
        write_jsonl_gz(path, _groups_rows(d.root))


def run_curve(plan: CurvePlan, out: str | Path, device: str = "cpu", batch_size: int | None = None,
              log: Callable[[str], None] = print) -> RunSummary:
    """Evaluate every (checkpoint, dataset) unit of ``plan`` that ``out`` does not hold yet (a unit file
    lacking a method of the plan is redone); ``out`` may hold an earlier plan, which must agree
    (:meth:`CurvePlan.union`). Writes the plan first, then each unit atomically."""
    from ..data.reader import open_split
    from ..evaluation.evaluate import evaluate_model, hits_matrix
    from ..models.checkpoint import load_checkpoint, load_model_state
    from ..models.fusion import GATED
    from ..models.placenet import model_from_config, resolve_device
    from .per_query import hit_rows

    if batch_size is not None and batch_size <= 0:
        raise UsageError(f"--batch-size: must be > 0, got {batch_size}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} is a file, not a folder")
    old = read_plan(out)
    if old is None and out.is_dir() and any(out.iterdir()):
        raise UsageError(f"--out: {out} is not empty and holds no {PLAN_JSON}; pick an empty or new folder")
    plan = old.union(plan) if old is not None else plan
    out.mkdir(parents=True, exist_ok=True)
    _write_plan(out, plan)
    _write_groups(out, plan)
    (out / HITS_DIR).mkdir(exist_ok=True)
    want = set(plan.methods)
    done, todo = [], []
    for c in plan.checkpoints:
        missing = []
        for d in plan.datasets:
            p = unit_path(out, c.seed, c.epoch, d.name)
            (done if p.is_file() and want <= _unit_methods(p) else missing).append((c, d))
        todo += missing
    t_all = 0.0
    evaluated = []
    by_ck: dict[CurveCheckpoint, list[CurveDataset]] = {}
    for c, d in todo:
        by_ck.setdefault(c, []).append(d)
    for c, ds in by_ck.items():
        if not Path(c.path).is_file() or sha256_file(c.path) != c.sha256:
            raise UsageError(f"--checkpoint: seed {c.seed} epoch {c.epoch} ({c.path}) is needed for "
                             f"{', '.join(d.name for d in ds)} but the file is missing or changed")
        ck = load_checkpoint(c.path)
        cfg, e = ck.config, ck.config.eval
        model = model_from_config(cfg)
        load_model_state(model, ck)
        model.to(resolve_device(device))
        cal = _calibration(out, c, plan, model, cfg, batch_size) if any(m in GATED for m in plan.methods) else None
        for d in ds:
            t0 = time.perf_counter()
            split = open_split(d.root, "test")
            res, _ = evaluate_model(model, split, plan.methods, cfg.data.image_size, plan.ks, plan.threshold_m,
                                    batch_size or e.batch_size, e.reorder_depth, calibration=cal)
            ids = [q.query_id for q in split.queries]
            rows = [r for m in plan.methods
                    for r in hit_rows(d.name, c.seed, c.label, m, ids, hits_matrix(res, m), plan.ks)]
            write_jsonl_gz(unit_path(out, c.seed, c.epoch, d.name), rows)
            dt = time.perf_counter() - t0
            t_all += dt
            name = unit_path(out, c.seed, c.epoch, d.name).name
            evaluated.append(name)
            log(f"{name}: " + ", ".join(f"{m} {res.recall[m][plan.ks[0]]:.3f}" for m in plan.methods) + f" ({dt:.0f} s)")
    skipped = tuple(unit_path(out, c.seed, c.epoch, d.name).name for c, d in done)
    return RunSummary(tuple(evaluated), skipped, t_all)


def _calibration(out: Path, c: CurveCheckpoint, plan: CurvePlan, model, cfg, batch_size: int | None):
    """The gates' parameters of one checkpoint, from the val splits of ``plan.calibrate_on`` (kept on disk)."""
    from covpr_sim.records import read_manifest, write_atomic

    from ..evaluation.gates import GateCalibration, calibrate_model, calibration_split

    path = out / CALIBRATION_FILE.format(seed=c.seed, epoch=c.epoch)
    if path.is_file():  # kept unless it predates one of the plan's methods
        cal = GateCalibration.from_dict(json.loads(path.read_text()))
        if cal.covers(plan.methods):
            return cal
    roots = [r for r in plan.calibrate_on if calibration_split(read_manifest(r)) == "val"]
    if not roots:
        raise UsageError(f"--calibrate-on: none of {', '.join(plan.calibrate_on)} has val query groups")
    e = cfg.eval
    cal = calibrate_model(model, roots, "val", cfg.data.image_size, batch_size or e.batch_size, plan.threshold_m,
                          e.range_noise_m)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(cal.to_dict(), indent=2) + "\n")
    return cal


# --- gathering and merging -----------------------------------------------------------------------------
def gather(out: str | Path) -> Study:
    """Write ``per_query/hits_s<seed>.jsonl.gz`` from the unit files of ``out`` and load them as a checked
    :class:`~covpr.study.per_query.Study` (an epoch some seeds lack is left out by the loader)."""
    out = Path(out)
    plan = read_plan(out)
    if plan is None:
        raise UsageError(f"{out}: no {PLAN_JSON}; run the curve first")
    pq = out / PER_QUERY_DIR
    for s in plan.seeds:
        rows: list[dict[str, Any]] = []
        for c in (c for c in plan.checkpoints if c.seed == s):
            for d in plan.datasets:
                p = unit_path(out, s, c.epoch, d.name)
                if p.is_file():
                    rows += [r for r in read_jsonl_gz(p) if r.get("method") in plan.methods]
        rows.sort(key=lambda r: (r["dataset"], r["trained"], r["method"], r["group"]))
        write_jsonl_gz(pq / HITS_FILE.format(seed=s), rows)
    return Study.load(pq, plan.ks, plan.seeds)


def merge_runs(folders: Sequence[str | Path], out: str | Path) -> CurvePlan:
    """Copy the units of several curve folders (other seeds, other checkpoints; any machine) into ``out``,
    which may already hold some. Refused (:class:`UsageError`): plans that disagree
    (:meth:`CurvePlan.union`), groups files of one dataset that differ, or two folders holding one unit
    with different bytes."""
    import shutil

    out = Path(out)
    plan = read_plan(out)
    if plan is None and out.is_dir() and any(out.iterdir()):
        raise UsageError(f"--out: {out} is not empty and holds no {PLAN_JSON}; pick an empty or new folder")
    plans = []
    for f in folders:
        p = read_plan(f)
        if p is None:
            raise UsageError(f"{f}: no {PLAN_JSON}; not a quality-curve folder")
        plans.append((Path(f), p))
    for _, p in plans:
        plan = p if plan is None else plan.union(p)
    assert plan is not None
    out.mkdir(parents=True, exist_ok=True)
    (out / HITS_DIR).mkdir(exist_ok=True)
    (out / PER_QUERY_DIR).mkdir(exist_ok=True)
    for f, p in plans:
        for d in p.datasets:
            src = f / PER_QUERY_DIR / GROUPS_FILE.format(role=d.name)
            dst = out / PER_QUERY_DIR / GROUPS_FILE.format(role=d.name)
            if not src.is_file():
                raise UsageError(f"{src}: missing")
            if dst.is_file():
                if sha256_file(src) != sha256_file(dst):
                    raise UsageError(f"{src}: other test groups than {dst}")
            else:
                shutil.copyfile(src, dst)
        for src in sorted((f / HITS_DIR).glob("*.jsonl.gz")):
            if not _UNIT.fullmatch(src.name):
                continue
            dst = out / HITS_DIR / src.name
            if dst.is_file():
                if sha256_file(src) != sha256_file(dst):
                    raise UsageError(f"{src}: {dst} holds other hits for the same checkpoint and dataset")
                continue
            shutil.copyfile(src, dst.with_name(dst.name + ".tmp"))
            dst.with_name(dst.name + ".tmp").replace(dst)
        cal = f / "calibration"
        if cal.is_dir():
            (out / "calibration").mkdir(exist_ok=True)
            for src in cal.glob("*.json"):
                if not (out / "calibration" / src.name).is_file():
                    shutil.copyfile(src, out / "calibration" / src.name)
    _write_plan(out, plan)
    return plan


# --- analysis ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pool:
    """A set of groups of one dataset. mask: (Q,) bool over the dataset's groups in their file order."""

    dataset: str
    name: str
    mask: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class CurvePoint:
    """One checkpoint in one pool: its single-agent recall@K and each method's gain over it (recall
    fractions; gains carry the Holm-adjusted p-value over the pool's checkpoints of that method)."""

    label: str
    seeds: int
    single: Estimate
    gains: Mapping[str, Estimate]


@dataclass(frozen=True)
class SlopeFit:
    """The slope of one method's gain against single R@K over the checkpoints of a pool, in gain per unit of
    single-agent recall. bootstrap: the primary estimate (module docstring); wls_*: statsmodels' weighted
    least squares (None when it cannot be fit: fewer than 3 checkpoints or a zero standard error)."""

    method: str
    points: int
    bootstrap: Estimate
    wls_slope: float | None = None
    wls_ci95: tuple[float, float] | None = None
    wls_p: float | None = None


@dataclass(frozen=True)
class PoolCurve:
    """The curve of one pool: its groups, buildings, bootstrap scheme, one point per checkpoint (ordered by
    epoch) and one slope per method."""

    dataset: str
    pool: str
    n: int
    buildings: int
    scheme: str
    points: tuple[CurvePoint, ...]
    slopes: tuple[SlopeFit, ...]

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(self.points[0].gains) if self.points else ()


@dataclass(frozen=True)
class Span:
    """Single-agent R@K over the checkpoints of the primary pool: lowest, highest, and whether the width
    reaches :data:`SPAN_TARGET`."""

    dataset: str
    low: float
    high: float
    best_label: str

    @property
    def width(self) -> float:
        return self.high - self.low

    @property
    def meets_target(self) -> bool:
        return self.width >= SPAN_TARGET


@dataclass(frozen=True)
class QualityResult:
    """Everything :func:`analyse` found; :meth:`to_dict` is ``quality_results.json``."""

    k: int
    seeds: tuple[int, ...]
    methods: tuple[str, ...]
    pools: tuple[PoolCurve, ...]
    span: Span | None
    resamples: int
    bootstrap_seed: int
    targets: Mapping[str, Any] = field(default_factory=dict)
    """trained label -> the fusion rules' targets at that checkpoint (:func:`rule_targets`)."""

    def pool(self, dataset: str, name: str) -> PoolCurve:
        for p in self.pools:
            if p.dataset == dataset and p.pool == name:
                return p
        raise KeyError((dataset, name))

    def to_dict(self) -> dict[str, Any]:
        def est(e: Estimate, decides: bool = True) -> dict[str, Any]:
            d = e.to_dict()
            if decides:
                d["decided"] = e.decided()
            return d

        return {
            "format": FORMAT, "version": VERSION, "k": self.k, "seeds": list(self.seeds), "methods": list(self.methods),
            "statistics": {
                "interval": "95% expanded-percentile bootstrap, paired and hierarchical (buildings with replacement "
                            "keeping their groups, and seeds); one draw per dataset shared by every checkpoint and "
                            "method; scheme 'groups' where a dataset has fewer than 5 buildings",
                "test": "exact two-sided sign-flip test of the seed-averaged per-query gain; Holm over the "
                        "checkpoints of one method and pool",
                "slope_bootstrap": "least-squares slope of gain on single R@K over the checkpoints, refit in every "
                                   "replicate (correlated checkpoints, error in x)",
                "slope_wls": "statsmodels WLS, weights 1/SE(gain)^2; treats checkpoints as independent and x as exact",
                "slope_units": f"gain (recall@{self.k} fraction) per unit of single-agent recall@{self.k}",
                "resamples": self.resamples, "bootstrap_seed": self.bootstrap_seed,
                "pools": f"all; near <= {NEAR_M:g} m and far >= {FAR_M:g} m and every bin where distance bins are "
                         "labelled; ego degraded where some but not all are"},
            "span": None if self.span is None else {
                "dataset": self.span.dataset, "low": _r(self.span.low), "high": _r(self.span.high),
                "width": _r(self.span.width), "best": self.span.best_label, "target_width": SPAN_TARGET,
                "meets_target": self.span.meets_target},
            "pools": [{"dataset": p.dataset, "pool": p.pool, "n": p.n, "buildings": p.buildings, "scheme": p.scheme,
                       "points": [{"trained": c.label, "epoch": _epoch(c.label), "seeds": c.seeds,
                                   f"single_recall@{self.k}": est(c.single, decides=False),
                                   f"gain@{self.k}": {m: est(g) for m, g in c.gains.items()}} for c in p.points],
                       "slope": {s.method: {"points": s.points, "bootstrap": est(s.bootstrap),
                                            "wls": None if s.wls_slope is None else {
                                                "slope": _r(s.wls_slope), "ci95": [_r(v) for v in s.wls_ci95],
                                                "p_value": s.wls_p}} for s in p.slopes}}
                      for p in self.pools],
            "fusion_targets": {str(_epoch(t)): doc for t, doc in self.targets.items()}}


def _r(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 6)


def _epoch(label: str) -> int:
    return int(label[len(CURVE_TRAINED):])


def _distance(study: Study, dataset: str) -> np.ndarray | None:
    """(Q,) the distance bin of every group, metres (nan: none), or None when the dataset labels no bins."""
    bins = study.column(dataset, "distance_bin_m")
    if all(b is None for b in bins):
        return None
    return np.array([np.nan if b is None else float(b) for b in bins])


def pools_of(study: Study, dataset: str) -> list[Pool]:
    """The pools of one dataset (module docstring), empty pools left out."""
    q = len(study.groups[dataset])
    out = [Pool(dataset, "all", np.ones(q, bool))]
    x = _distance(study, dataset)
    if x is not None:
        out.append(Pool(dataset, f"near <= {NEAR_M:g} m", x <= NEAR_M))
        out.append(Pool(dataset, f"far >= {FAR_M:g} m", x >= FAR_M))
        out += [Pool(dataset, f"bin {b:g} m", x == b) for b in np.unique(x[np.isfinite(x)])]
    deg = study.column(dataset, "ego_degraded")
    flags = {bool(v) for v in deg if v is not None}
    if flags == {True, False}:
        out.append(Pool(dataset, "ego degraded", np.array([v is True or v == 1 for v in deg])))
    return [p for p in out if p.mask.any()]


def slope_vs_quality(singles: Sequence[np.ndarray], fused: Sequence[np.ndarray], rs: Resample,
                     mask: np.ndarray | None = None) -> Estimate:
    """Least-squares slope of the gain ``fused_c - single_c`` against single recall over checkpoints c.

    singles, fused : one (S, Q) 0/1 array per checkpoint (the same S seeds and Q groups).
    Returns the slope (gain per unit of single recall) with the bootstrap interval: every replicate
    recomputes each checkpoint's recall and gain on the same draw and refits (module docstring).
    """
    c = len(singles)
    if c != len(fused) or c < 2:
        return Estimate(math.nan, (math.nan, math.nan), 0, (), None)
    s = [np.asarray(a, np.float64) for a in singles]
    g = [np.asarray(f, np.float64) - a for f, a in zip(fused, s, strict=True)]
    if mask is not None:
        sm, gm = [a[:, mask] for a in s], [a[:, mask] for a in g]
    else:
        sm, gm = s, g
    n = int(sm[0].shape[1])
    if n == 0:
        return Estimate(math.nan, (math.nan, math.nan), 0, (), None)

    def fit(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """x, y (C, ...) -> (...) least-squares slope over axis 0 (nan when x does not vary)."""
        xc, yc = x - x.mean(axis=0), y - y.mean(axis=0)
        den = (xc * xc).sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, (xc * yc).sum(axis=0) / np.where(den > 0, den, 1), np.nan)

    xs = np.stack([a.mean(axis=1) for a in sm])          # (C, S)
    ys = np.stack([a.mean(axis=1) for a in gm])
    per_seed = tuple(float(v) for v in fit(xs, ys))
    value = float(fit(xs.mean(axis=1), ys.mean(axis=1)))

    def stat(r: Resample) -> np.ndarray:
        x = np.stack([r.mean(a, mask) for a in s])      # (C, B)
        y = np.stack([r.mean(a, mask) for a in g])
        return fit(x, y)

    ci, se, mc, b = _bootstrap(stat, rs, mask)
    return Estimate(value, ci, n, per_seed, None, rs.buildings_in(mask), se, mc, b)


def wls_slope(x: Sequence[float], y: Sequence[float], se: Sequence[float]) -> tuple[float, tuple[float, float], float] | None:
    """statsmodels WLS of y on x with weights 1 / se^2: (slope, 95% interval, two-sided p), or None when it
    cannot be fit (fewer than 3 points, an SE that is zero or not finite, or an exact fit with no residual)."""
    x, y, se = (np.asarray(v, np.float64) for v in (x, y, se))
    if x.size < 3 or not (np.all(np.isfinite(se)) and np.all(se > 0)) or np.ptp(x) == 0:
        return None
    import statsmodels.api as sm

    fit = sm.WLS(y, sm.add_constant(x, has_constant="add"), weights=1.0 / se ** 2).fit()
    if not fit.ssr > 1e-12 * max(float(np.sum(y * y / se ** 2)), 1e-300):
        return None  # the line goes through every point: no residual, so no standard error to test with
    lo, hi = fit.conf_int(alpha=0.05)[1]
    return float(fit.params[1]), (float(lo), float(hi)), float(fit.pvalues[1])


def analyse(study: Study, methods: Sequence[str] | None = None, num_resamples: int = NUM_RESAMPLES,
            bootstrap_seed: int = BOOTSTRAP_SEED) -> QualityResult:
    """The curve of every pool of every dataset of ``study`` (trained labels ``none@e<epoch>``)."""
    k = study.ks[0]
    pools: list[PoolCurve] = []
    all_methods: list[str] = []
    for d in sorted(study.groups):
        series = study.hits.get(d, {})
        labels = sorted({t for (t, _) in series if t.startswith(CURVE_TRAINED)}, key=_epoch)
        labels = [t for t in labels if (t, "single") in series]
        if not labels:
            continue
        have = [m for m in (methods or sorted({m for (_, m) in series})) if m != "single"
                and all((t, m) in series for t in labels)]
        all_methods += [m for m in have if m not in all_methods]
        rs = resample_for(study, d, num_resamples, bootstrap_seed)
        singles = {t: study.get(d, t, "single", k) for t in labels}
        for pool in pools_of(study, d):
            mask = pool.mask
            single = [recall_estimate(singles[t], rs, mask) for t in labels]
            gains: dict[str, list[Estimate]] = {}
            for m in have:
                es = [gain_estimate(study.get(d, t, m, k), singles[t], rs, mask) for t in labels]
                adj = adjust([e.p_value for e in es], "holm")
                gains[m] = [replace(e, p_adjusted=p) for e, p in zip(es, adj, strict=True)]
            points = tuple(CurvePoint(t, len(study.seeds), single[i], {m: gains[m][i] for m in have})
                           for i, t in enumerate(labels))
            slopes = []
            for m in have:
                boot = slope_vs_quality([singles[t] for t in labels], [study.get(d, t, m, k) for t in labels], rs, mask)
                w = wls_slope([e.value for e in single], [e.value for e in gains[m]], [e.se for e in gains[m]])
                slopes.append(SlopeFit(m, len(labels), boot, *(w or (None, None, None))))
            pools.append(PoolCurve(d, pool.name, int(mask.sum()), rs.buildings_in(mask), rs.scheme, points,
                                   tuple(slopes)))
    span = None
    main = next((p for p in pools if p.dataset == PRIMARY and p.pool == "all"),
                next((p for p in pools if p.pool == "all"), None))
    if main is not None and main.points:
        vals = [c.single.value for c in main.points]
        span = Span(main.dataset, min(vals), max(vals), main.points[int(np.argmax(vals))].label)
    return QualityResult(k, tuple(study.seeds), tuple(all_methods), tuple(pools), span, num_resamples, bootstrap_seed,
                         rule_targets(study, num_resamples, bootstrap_seed))


CONTROL_ALIASES = ("positive_control",)
"""Names a curve may give the positive control (the study calls it ``control``)."""


def rule_targets(study: Study, num_resamples: int = NUM_RESAMPLES,
                 bootstrap_seed: int = BOOTSTRAP_SEED) -> dict[str, Any]:
    """The fusion rules' targets (:func:`covpr.study.gates.fusion_targets`: positive-control share of
    averaging's gain, non-inferiority from 3 m on, against SRF on ``gibson_like`` and in the nearest bin) at
    every checkpoint, each seen as the study's query-time model; trained label -> its document (checkpoints
    whose datasets answer none are left out)."""
    from .gates import fusion_targets
    from .preset import GATE_MODEL

    rename = {} if "control" in study.groups else {d: "control" for d in CONTROL_ALIASES if d in study.groups}
    rss = {rename.get(d, d): resample_for(study, d, num_resamples, bootstrap_seed) for d in study.groups}
    labels = sorted({t for hs in study.hits.values() for (t, _) in hs if t.startswith(CURVE_TRAINED)}, key=_epoch)

    def at(table: Mapping[str, Mapping[tuple[str, str], np.ndarray]], t: str) -> dict:
        return {rename.get(d, d): {(GATE_MODEL, m): v for (tt, m), v in series.items() if tt == t}
                for d, series in table.items()}

    out = {}
    for t in labels:
        view = Study(study.ks, study.seeds, {rename.get(d, d): g for d, g in study.groups.items()},
                     at(study.hits, t), at(study.values, t))
        doc = fusion_targets(view, rss)
        if doc is not None:
            out[t] = doc
    return out


# --- report --------------------------------------------------------------------------------------------
def _ci(e: Estimate, signed: bool = False) -> str:
    if not math.isfinite(e.value):
        return "n/a"
    f = "{:+.3f}" if signed else "{:.3f}"
    lo, hi = e.ci95
    return f"{f.format(e.value)} [{f.format(lo)}, {f.format(hi)}]" if math.isfinite(lo) and math.isfinite(hi) \
        else f.format(e.value)


def markdown(result: QualityResult, title: str = "Gain against descriptor quality") -> str:
    """The report: the span, one long table of gains (a row per pool, checkpoint and method, 9 columns)
    and one of slopes (a row per pool and method, 8 columns)."""
    k = result.k
    L = [f"# {title}", ""]
    if result.span is not None:
        s = result.span
        L += [f"Single-agent R@{k} on `{s.dataset}` spans {s.low:.3f} to {s.high:.3f} (width {s.width:.3f}; the "
              f"target is at least {SPAN_TARGET:.2f}: {'met' if s.meets_target else 'not met'}); the strongest "
              f"checkpoint is epoch {_epoch(s.best_label)}.", ""]
    L += [f"Every checkpoint evaluated at query time; gain = the method's R@{k} minus single-agent R@{k} of the same "
          f"checkpoint on the same groups. {len(result.seeds)} training seed(s); intervals: 95% paired bootstrap over "
          "buildings (and seeds), `groups` scheme where a dataset has fewer than 5 buildings; p: exact sign-flip, "
          "Holm over the checkpoints of one method and pool; **decided** when the adjusted p and the interval "
          "agree.", ""]
    pooled = [p for p in result.pools if not p.pool.startswith("bin ")]
    binned = [p for p in result.pools if p.pool.startswith("bin ")]
    for heading, pools in (("Gain per checkpoint", pooled), ("Gain per checkpoint and distance bin", binned)):
        if not pools:
            continue
        L += [f"## {heading}", "",
              f"| dataset | pool | epoch | groups (buildings) | single R@{k} | method | gain | p (Holm) | decided |",
              "|---|---|---|---|---|---|---|---|---|"]
        for p in pools:
            for c in p.points:
                for m, g in c.gains.items():
                    dec = {1: "gain", -1: "loss", 0: "no"}[g.decided()]
                    L.append(f"| {p.dataset} | {p.pool} | {_epoch(c.label)} | {p.n} ({p.buildings}{_dagger(p)}) | "
                             f"{_ci(c.single)} | {m} | {_ci(g, True)} | {format_p(g.p_adjusted)[2:] or 'n/a'} | {dec} |")
        L.append("")
    if any(p.scheme == "groups" for p in result.pools):
        L += ["† fewer than 5 buildings: the groups are resampled as if independent (no between-building "
              "variance in the interval)."]
    L += ["", f"## Slope of the gain against single-agent R@{k}", "",
          f"In gain per unit of single R@{k} (0.1 = one point of gain per 10 points of single R@{k}). Bootstrap: refit "
          "in every replicate of the buildings and seeds (the primary test; decided when its interval excludes 0). "
          "WLS: statsmodels, weights 1/SE^2, treating the checkpoints as independent (too narrow when they share "
          f"queries, as here). Since gain = fused R@{k} - single R@{k}, a slope of -1 means the fused recall does not "
          f"move with single R@{k} at all, and 0 that it moves one for one.", "",
          f"| dataset | pool | method | checkpoints | single R@{k} range | slope (bootstrap) | decided | WLS slope, p |",
          "|---|---|---|---|---|---|---|---|"]
    for p in result.pools:
        xs = [c.single.value for c in p.points]
        for s in p.slopes:
            w = "n/a" if s.wls_slope is None else \
                f"{s.wls_slope:+.3f} [{s.wls_ci95[0]:+.3f}, {s.wls_ci95[1]:+.3f}], {format_p(s.wls_p)}"
            dec = {1: "rises", -1: "falls", 0: "no"}[s.bootstrap.excludes_zero()]
            L.append(f"| {p.dataset} | {p.pool} | {s.method} | {s.points} | {min(xs):.3f} to {max(xs):.3f} | "
                     f"{_ci(s.bootstrap, True)} | {dec} | {w} |")
    L += ["", f"![gain against single-agent R@{k}]({PLOT_PNG})", ""]
    L += _targets_markdown(result)
    return "\n".join(L) + "\n"


def _targets_markdown(result: QualityResult) -> list[str]:
    """The rules' four targets at every checkpoint (one row per checkpoint and method), then the strongest
    checkpoint's full trade-off table (:func:`covpr.study.report.fusion_targets_section`)."""
    from .gates import RULES
    from .report import FUSION_TARGETS, _ni, fusion_targets_section

    if not result.targets:
        return []
    single = {}
    if result.span is not None:
        main = result.pool(result.span.dataset, "all")
        single = {c.label: c.single.value for c in main.points}
    first = next(iter(result.targets.values()))
    keys = [key for key, _ in FUSION_TARGETS]
    L = ["## The fusion rules against their targets, checkpoint by checkpoint", "",
         f"Each checkpoint's query-time methods as the study's `{first['model']}` model (R@{first['k']}): the share "
         f"of averaging's positive-control gain (target >= {first['control_share']:.0%}, decided by the ratio's "
         f"interval), non-inferiority to single from {first['far_m']:g} m on and to SRF on `gibson_like` (margin "
         f"{100 * first['margin']:g} point), and to SRF in the nearest bin (margin {100 * first['near_margin']:g} "
         "points); `met` only when decided.", "",
         "| epoch | single R@1 | method | share of avg's control gain | from 3 m on, minus single | "
         "minus SRF, gibson_like | minus SRF, nearest bin | targets met |", "|---|---|---|---|---|---|---|---|"]
    for t, doc in result.targets.items():
        for m in [*RULES, "srf", "avg"]:
            r = doc["methods"].get(m)
            if r is None:
                continue
            share = r.get("control_share")
            sh = "n/a" if not share or share["mean"] is None else \
                f"{share['mean']:.2f} [{_fmt(share['ci95'][0])}, {_fmt(share['ci95'][1])}]"
            met = sum(bool(r["targets"].get(key)) for key in keys)
            L.append(f"| {_epoch(t)} | {single.get(t, math.nan):.3f} | `{m}` | {sh} | {_ni(r.get('far'))} | "
                     f"{_ni(r.get('gibson_vs_srf'))} | {_ni(r.get('near_vs_srf'))} | {met} of {len(keys)} |")
    best = result.span.best_label if result.span is not None and result.span.best_label in result.targets else \
        next(reversed(result.targets))
    section = fusion_targets_section({"fusion_targets": result.targets[best]})
    if section:
        section[0] = f"## Every query-time method at the strongest checkpoint (epoch {_epoch(best)})"
    return ["", *L, "", *section]


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _dagger(p: PoolCurve) -> str:
    return "†" if p.scheme == "groups" else ""


PLOT_POOL_ORDER = ("all", f"near <= {NEAR_M:g} m", f"far >= {FAR_M:g} m", "ego degraded")


def quality_figure(result: QualityResult, pools: Sequence[tuple[str, str]] | None = None):
    """The figure of :func:`plot_quality_curve` (a matplotlib Figure, not saved): one panel per pool (default:
    every dataset's all / near / far / ego-degraded pools, no single bins), each method's gain against single
    R@K as points with 95% error bars on both axes (x: the checkpoint's single R@K interval, drawn thin and
    light); the methods of one checkpoint are spread sideways by 1.5% of the panel's x range so their bars do
    not hide each other."""
    from matplotlib.ticker import FormatStrFormatter, MaxNLocator

    from ..plots import _plt

    plt = _plt()
    chosen = [p for p in result.pools if (pools is None and p.pool in PLOT_POOL_ORDER)
              or (pools is not None and (p.dataset, p.pool) in pools)]
    if not chosen:
        raise UsageError("quality curve: no pool to plot")
    n = len(chosen)
    cols = min(2, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.6 * cols, 4.2 * rows), squeeze=False, layout="constrained")
    methods = list(result.methods)
    markers = "osD^vP*X<>"
    colours = plt.get_cmap("tab10")
    k = result.k
    for i, p in enumerate(chosen):
        ax = axes[i // cols][i % cols]
        xs = np.array([c.single.value for c in p.points])
        span = float(np.ptp(xs)) if xs.size > 1 and np.ptp(xs) > 0 else 0.05
        step = 0.015 * span
        ms = [m for m in methods if m in p.methods]
        xlo = np.array([c.single.ci95[0] for c in p.points])
        xhi = np.array([c.single.ci95[1] for c in p.points])
        xerr = np.clip(np.nan_to_num(np.vstack([xs - xlo, xhi - xs])), 0, None)
        for j, m in enumerate(ms):
            off = (j - (len(ms) - 1) / 2) * step
            y = np.array([c.gains[m].value for c in p.points])
            ylo = np.array([c.gains[m].ci95[0] for c in p.points])
            yhi = np.array([c.gains[m].ci95[1] for c in p.points])
            yerr = np.clip(np.nan_to_num(np.vstack([y - ylo, yhi - y])), 0, None)
            colour = colours(methods.index(m) % 10)
            # x: the checkpoint's single R@K interval, thin and light (the same for every method of a checkpoint)
            ax.errorbar(xs + off, y, xerr=xerr, fmt="none", ecolor=colour, alpha=0.35, elinewidth=0.7, capsize=0)
            ax.errorbar(xs + off, y, yerr=yerr, fmt=markers[j % len(markers)], color=colour, ms=5, capsize=2,
                        elinewidth=1.0, linestyle="none", label=m)
        ax.axhline(0.0, color="0.4", lw=0.8, zorder=0)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
        ax.yaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))
        ax.xaxis.set_major_formatter(FormatStrFormatter(_tick_format(ax.get_xlim())))
        ax.yaxis.set_major_formatter(FormatStrFormatter(_tick_format(ax.get_ylim())))
        ax.tick_params(labelsize=9)
        ax.set_xlabel(f"single-agent R@{k} of the checkpoint")
        ax.set_ylabel(f"gain in R@{k} over single")
        ax.set_title(f"{p.dataset}, {p.pool}: {p.n} groups, {p.buildings} buildings", fontsize=10)
        ax.grid(alpha=0.3, lw=0.5)
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].set_visible(False)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), fontsize=9, frameon=False)
    fig.suptitle(f"Gain of query-time fusion against descriptor quality ({len(result.seeds)} seed(s), 95% intervals)",
                 fontsize=11)
    return fig


def _tick_format(lim: tuple[float, float]) -> str:
    """Enough decimals for the ticks of a narrow range (0.638 to 0.650 gets three), no more."""
    width = abs(lim[1] - lim[0])
    return "%.3f" if width < 0.05 else "%.2f" if width < 2 else "%.1f"


def plot_quality_curve(result: QualityResult, path: str | Path, pools: Sequence[tuple[str, str]] | None = None) -> Path:
    """Draw :func:`quality_figure` and write it to ``path`` (PNG, atomically)."""
    from ..plots import _save

    _save(quality_figure(result, pools), path)
    return Path(path)


def finish(out: str | Path, num_resamples: int = NUM_RESAMPLES, methods: Sequence[str] | None = None) -> QualityResult:
    """Gather the units of ``out``, analyse them and write ``quality_results.json``, ``quality.md`` and the
    plot (the JSON last, atomically: its presence means the report is complete)."""
    from covpr_sim.records import write_atomic

    out = Path(out)
    study = gather(out)
    plan = read_plan(out)
    res = analyse(study, methods or (plan.methods if plan else None), num_resamples)
    if not res.pools:
        raise UsageError(f"{out}: no checkpoint has been evaluated yet")
    (out / RESULTS_JSON).unlink(missing_ok=True)
    plot_quality_curve(res, out / PLOT_PNG)
    write_atomic(out / REPORT_MD, markdown(res))
    write_atomic(out / RESULTS_JSON, json.dumps(res.to_dict(), indent=2) + "\n")
    return res


__all__ = ["CurveCheckpoint", "CurveDataset", "CurvePlan", "CurvePoint", "FAR_M", "NEAR_M", "Pool", "PoolCurve",
           "QualityResult", "RunSummary", "SlopeFit", "Span", "analyse", "finish", "gather", "make_plan", "markdown",
           "merge_runs", "parse_dataset", "plot_quality_curve", "pools_of", "quality_figure", "read_plan", "run_curve",
           "slope_vs_quality", "wls_slope"]
