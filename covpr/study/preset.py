"""The benchmark preset: what a study generates, trains and evaluates, and the endpoints it declares
before it runs (``covpr/configs/bench_{smoke,cpu,paper}.toml`` or any TOML file, read strictly).

A preset has ``[bench]`` (:class:`BenchSettings`), ``[training]`` / ``[fusion_training]`` (nested overrides of
the training config's sections), ``[datasets.<role>]`` (:class:`DatasetEntry`) and ``[[endpoints]]``
(:class:`Endpoint`): each paper claim's primary endpoint (dataset, K, statistic, threshold, direction),
fixed before the run, so the claims table reports exactly what was declared. Every field is checked when the
preset is read (share codes, endpoints, training configs), so a typo fails before an hour of training.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from covpr_sim.config_loader import ConfigError as RecordsConfigError
from covpr_sim.config_loader import apply_overrides, from_mapping, load_toml, to_mapping
from covpr_sim.records import dumps

from ..config import EVAL_METHODS, FUSIONS, RunConfig, config_to_dict, load_config
from ..errors import ConfigError, UsageError
from ..evaluation.stats import ADJUSTMENTS
from .layout import CURVE_ROLES

BENCH_PRESETS = ("smoke", "cpu", "indoor", "paper")
ROLES = ("gibson_like", "sweep", "team", "heading", "control", "gibson_far")
TEST_ROLES = ("gibson_like", "sweep", "team", "heading", "control")
"""Roles with a test split that the models are evaluated on (``gibson_far`` only trains)."""

EVAL_ROLES = {"none": TEST_ROLES, "srf": TEST_ROLES, "avg": ("gibson_like",),
              "none-ft": ("gibson_like", "sweep"), "srf-far": ("gibson_like", "sweep")}
"""Datasets each model is evaluated on (what the analyses need): every method of the single-agent and SRF
models everywhere; the equal-training control where the paper's fusion claims are made, the main dataset
and the sweep, so their gains are quoted against it, per distance bin too (on team, heading and the
positive control it would add three evaluations per seed for numbers no declared endpoint reads); the
far-training control where it answers its question; other fusion models: gibson_like, sweep and heading;
GeM models: gibson_like. Disabled roles are skipped."""
GATE_MODEL = "none"
"""The model the gated SRFs (``srf-tau``, ``srf-range``, ``srf-consistent``, ``srf-learned-gate``) are evaluated on: they are
query-time methods, and on the single-agent model a closed gate gives exactly its single-agent result."""
COMPRESSED = ("avg", "srf", "srf-learned")
"""Models whose own fusion method gets the recall-versus-bytes curve (``bench.share``)."""


@dataclass(frozen=True)
class DatasetEntry:
    """One dataset role of the benchmark."""

    spec: str = ""
    """A spec in ``datasets/`` by name (e.g. "gibson_like"), or a path to a spec TOML file; "" = role off."""
    set: dict = field(default_factory=dict)
    """Nested overrides of the spec, e.g. ``{camera = {width = 64, height = 64}, queries = {test = 40}}``."""
    path: str = ""
    """Use this existing dataset folder instead of generating one (then ``spec`` and ``set`` are ignored)."""

    @property
    def enabled(self) -> bool:
        return bool(self.spec or self.path)


@dataclass(frozen=True)
class BenchDatasets:
    gibson_like: DatasetEntry = field(default_factory=lambda: DatasetEntry("gibson_like"))
    sweep: DatasetEntry = field(default_factory=lambda: DatasetEntry("sweep"))
    team: DatasetEntry = field(default_factory=lambda: DatasetEntry("team"))
    heading: DatasetEntry = field(default_factory=DatasetEntry)
    control: DatasetEntry = field(default_factory=DatasetEntry)
    """The positive control (``datasets/positive_control.toml``): the ego's view degraded, a collaborator
    within 1 m seeing the same place (overlap at least 0.5): where fusion must help."""
    gibson_far: DatasetEntry = field(default_factory=DatasetEntry)


STATISTICS = ("error_reduction", "gain", "near_far_contrast", "noninferiority")
HEADLINE_MODEL = {"single": "none", "reorder": "none", "avg": "avg", "srf": "srf", "srf-cluster": "srf",
                  "srf-learned": "srf-learned"}
"""The trained model that represents each method in the headline numbers (falls back to ``none``)."""


@dataclass(frozen=True)
class Endpoint:
    """A claim's primary endpoint, declared before the run. ``method`` and ``baseline`` name a method
    (evaluated on the model trained for it, :data:`HEADLINE_MODEL`) or ``trained:method`` explicitly.

    statistic:
      "error_reduction"   mean of ``h_method - (1 - threshold) h_baseline - threshold``: above 0 exactly when
                          the method removes more than ``threshold`` of the baseline's errors at K;
      "gain"              the paired gain ``method - baseline`` at K (``threshold``: a margin it must exceed);
      "near_far_contrast" gain over the groups with distance <= ``near_m`` minus gain over those >= ``far_m``
                          (the distance claim: a step fits the measured curve, a straight line does not);
      "noninferiority"    a claim of absence ("no loss from 3 m on", "not below SRF"): the paired gain
                          ``method - baseline`` at K pooled over the groups at >= ``far_m`` metres (``far_m =
                          0``: every group), non-inferior when its one-sided 95% building-level lower bound lies
                          above ``-threshold`` (the margin, a recall fraction: 0.01 = one point;
                          :func:`covpr.evaluation.stats.noninferiority`). ``direction`` must be +1.
    direction: +1 the claim predicts a positive statistic, -1 a negative one.
    """

    name: str
    claim: str
    statistic: Literal["error_reduction", "gain", "near_far_contrast", "noninferiority"] = "gain"
    dataset: str = "gibson_like"
    k: int = 1
    method: str = "srf"
    baseline: str = "single"
    threshold: float = 0.0
    direction: int = 1
    near_m: float = 1.5
    far_m: float = 3.0

    def __post_init__(self) -> None:
        if self.direction not in (-1, 1):
            raise ConfigError(f"endpoints.{self.name}.direction: expected 1 or -1, got {self.direction}")
        if self.statistic == "error_reduction" and not 0 < self.threshold < 1:
            raise ConfigError(f"endpoints.{self.name}.threshold: expected a fraction in (0, 1), got {self.threshold}")
        if self.statistic == "near_far_contrast" and not 0 < self.near_m < self.far_m:
            raise ConfigError(f"endpoints.{self.name}: expected 0 < near_m < far_m, got {self.near_m}, {self.far_m}")
        if self.statistic == "noninferiority":
            if not 0 < self.threshold < 0.5:
                raise ConfigError(f"endpoints.{self.name}.threshold: the non-inferiority margin, a recall fraction "
                                  f"in (0, 0.5) (0.01 = one point), got {self.threshold}")
            if self.direction != 1 or not self.far_m >= 0:
                raise ConfigError(f"endpoints.{self.name}: a non-inferiority endpoint has direction = 1 and far_m "
                                  f">= 0 (0 = every group), got {self.direction}, {self.far_m}")

    def series(self, which: str) -> tuple[str, str]:
        """(trained, method) of ``method`` or ``baseline``."""
        m = getattr(self, which)
        if ":" in m:
            t, m = m.split(":", 1)
            return t, m
        return HEADLINE_MODEL.get(m, "none"), m


DEFAULT_ENDPOINTS = (
    Endpoint("error_reduction", "collaboration (SRF) reduces the error by more than 50% (Gibson)",
             "error_reduction", threshold=0.5),
    Endpoint("avg_below_srf", "average pooling helps less than similarity-regularized fusion", "gain",
             method="srf", baseline="avg"),
    Endpoint("reorder_hurts", "re-ordering (summed similarity ranking) can hurt", "gain", method="reorder",
             direction=-1),
    Endpoint("gain_shrinks_with_distance", "the gain of collaboration shrinks with inter-robot distance",
             "near_far_contrast", dataset="sweep"),
    Endpoint("positive_control", "positive control: with the ego's view degraded and a collaborator seeing the "
             "same place, fusion helps (the pipeline can see a gain where one exists)", "gain", dataset="control"),
    Endpoint("srf_no_loss_far", "SRF loses nothing from 3 m on (non-inferior to single-agent, margin 1 point)",
             "noninferiority", dataset="sweep", threshold=0.01, far_m=3.0),
    Endpoint("query_time_srf_no_loss_far", "query-time SRF (on the single-agent model) loses nothing from 3 m on "
             "(margin 1 point)", "noninferiority", dataset="sweep", method="none:srf", baseline="none:single",
             threshold=0.01, far_m=3.0),
    Endpoint("confidence_no_loss_far", "srf-confidence loses nothing from 3 m on (margin 1 point)",
             "noninferiority", dataset="sweep", method="none:srf-confidence", baseline="none:single",
             threshold=0.01, far_m=3.0),
    Endpoint("confidence_not_below_srf", "srf-confidence is not below SRF on the same model (margin 1 point)",
             "noninferiority", method="none:srf-confidence", baseline="none:srf", threshold=0.01, far_m=0.0),
    Endpoint("avg_range_no_loss_far", "avg-range loses nothing from 3 m on (margin 1 point)",
             "noninferiority", dataset="sweep", method="none:avg-range", baseline="none:single",
             threshold=0.01, far_m=3.0),
    Endpoint("avg_range_not_below_srf", "avg-range is not below SRF on the same model (margin 1 point)",
             "noninferiority", method="none:avg-range", baseline="none:srf", threshold=0.01, far_m=0.0),
    Endpoint("avg_range_margin_no_loss_far", "avg-range-margin loses nothing from 3 m on (margin 1 point)",
             "noninferiority", dataset="sweep", method="none:avg-range-margin", baseline="none:single",
             threshold=0.01, far_m=3.0),
    Endpoint("avg_range_margin_not_below_srf", "avg-range-margin is not below SRF on the same model (margin 1 "
             "point)", "noninferiority", method="none:avg-range-margin", baseline="none:srf", threshold=0.01,
             far_m=0.0),
)
"""The paper's four indoor claims, the positive control and the claims of absence (non-inferiority, margin
1 point, pooled over the sweep's bins from 3 m on, or over every group), with their primary endpoints (R@1);
a preset may declare its own. An endpoint whose dataset (or method) the study lacks is left out of the
claims table."""


@dataclass(frozen=True)
class BenchSettings:
    """What is trained and evaluated."""

    train_config: str = "cpu"
    """Training config for every run: a preset of ``covpr/configs`` (smoke, cpu, paper) or a TOML path."""
    seeds: tuple[int, ...] = (0,)
    """Training seeds: every model is trained once per seed; intervals combine groups and seeds."""
    fusions: tuple[str, ...] = ("avg", "srf")
    """Multi-agent models trained per seed (each init_from that seed's single-agent model)."""
    methods: tuple[str, ...] = EVAL_METHODS
    """Evaluation methods (``single`` is always included: it is the baseline of every gain)."""
    single: str = ""
    """The single-agent model ``none``: "" (trained per seed with ``[training]``), or a whole checkpoint taken
    as it is, the same model in every seed: "covpr-indoor" (the shipped model, trained to its plateau;
    docs/covpr_indoor.md) or a checkpoint path. For a model whose fine-tuning adds nothing measured
    (docs/results/ablation_finetune); the fusion models and the controls still train from it, per seed."""
    equal_training: bool = False
    """Control: also train ``none-ft``, the single-agent model trained on with the fusion schedule."""
    far_training: bool = False
    """Control: also train ``srf-far``, SRF on the ``gibson_far`` dataset (collaborators far apart)."""
    roles: tuple[str, ...] = ()
    """Run only these dataset roles (``gibson_like`` always; ``covpr bench --only``), the others off and the
    controls that need them too: a study of one's own dataset is ``--only gibson_like`` with
    ``datasets.gibson_like.path`` (or ``.spec``) set. Empty = every role the preset enables."""
    quality_curve: bool = False
    """Evaluate query-time fusion on every epoch checkpoint of each seed's single-agent model, on
    ``curve_roles``: the gain of collaboration as a function of descriptor quality."""
    curve_roles: tuple[str, ...] = CURVE_ROLES
    """The test datasets of the quality curve (each epoch checkpoint is one evaluation of each)."""
    gem_fusions: tuple[str, ...] = ()
    """Second aggregator: GeM models, ``"none"`` (trained from scratch) then these fusions from it."""
    share: tuple[str, ...] = ()
    """Compression codes of what collaborators share (e.g. "pca256-int8"): the recall-versus-bytes curve."""
    link_bit_s: float = 1e6
    """The shared link of the message-budget table, bit/s."""
    rate_hz: float = 10.0
    """The query rate of the message-budget table, Hz per robot."""
    bootstrap: int = 4000
    """Bootstrap replicates of every interval (at least 2,000 for a report; ends within 3 Monte-Carlo errors
    of 0 are recomputed from 8 times as many)."""
    multiplicity: str = "holm"
    """Adjustment of the p-values within each family of cells (bins x K of one series): "holm" (family-wise
    error) or "bh" (Benjamini-Hochberg, false discovery rate)."""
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
    smoke: bool = False
    """A smoke run (the smoke preset, ``make demo``): every stage runs at toy size to show that it works, so
    the claims table says so and gives no verdicts (presentation only: not part of :meth:`study_sha256`)."""

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ConfigError("bench.seeds: expected at least one seed")
        if len(set(self.seeds)) != len(self.seeds) or any(s < 0 for s in self.seeds):
            raise ConfigError(f"bench.seeds: expected distinct seeds >= 0, got {list(self.seeds)}")
        for f in (*self.fusions, *[g for g in self.gem_fusions if g != "none"]):
            if f not in FUSIONS or f == "none":
                raise ConfigError(f"bench.fusions: expected some of {', '.join(FUSIONS[1:])}, got {f!r}")
        bad = [r for r in self.curve_roles if r not in TEST_ROLES]
        if bad:
            raise ConfigError(f"bench.curve_roles: expected some of {', '.join(TEST_ROLES)}, got {bad[0]!r}")
        if self.single and self.quality_curve:
            raise ConfigError("bench.quality_curve: needs a single-agent model trained in the study, and bench.single "
                              f"= {self.single!r} takes one as it is (the curve along the shipped model's own "
                              "training: benchmarks/quality_curve.py)")
        for m in self.methods:
            if m not in EVAL_METHODS:
                raise ConfigError(f"bench.methods: expected some of {', '.join(EVAL_METHODS)}, got {m!r}")
        if not 100 <= self.bootstrap <= 100_000:
            raise ConfigError(f"bench.bootstrap: expected 100..100000 replicates, got {self.bootstrap}")
        if self.multiplicity not in ADJUSTMENTS:
            raise ConfigError(f"bench.multiplicity: expected one of {', '.join(ADJUSTMENTS)}, got {self.multiplicity!r}")
        from ..evaluation.compression import parse_share

        for code in self.share:
            try:
                parse_share(code, "bench.share")
            except UsageError as e:
                raise ConfigError(str(e)) from None
        if not (self.link_bit_s > 0 and self.rate_hz > 0):
            raise ConfigError("bench.link_bit_s, bench.rate_hz: expected positive numbers")
        for name in ("qualitative", "failures", "shown", "workers"):
            if getattr(self, name) < (1 if name in ("shown", "workers") else 0):
                raise ConfigError(f"bench.{name}: out of range, got {getattr(self, name)}")


@dataclass(frozen=True)
class BenchPreset:
    """A whole benchmark: ``[bench]``, ``[training]`` / ``[fusion_training]`` (nested overrides of the
    training config's sections, e.g. ``[training.train] epochs = 2``; the second for every model that starts
    from another: fusion models and the controls) and ``[datasets.<role>]``."""

    name: str = "custom"
    bench: BenchSettings = field(default_factory=BenchSettings)
    training: dict = field(default_factory=dict)
    fusion_training: dict = field(default_factory=dict)
    datasets: BenchDatasets = field(default_factory=BenchDatasets)
    endpoints: tuple[Endpoint, ...] = DEFAULT_ENDPOINTS
    """Each claim's primary endpoint (``[[endpoints]]`` tables); the defaults are the paper's four claims."""

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(("single", *self.bench.methods)))

    def roles(self, test_only: bool = False) -> tuple[str, ...]:
        return tuple(r for r in (TEST_ROLES if test_only else ROLES) if getattr(self.datasets, r).enabled)

    def study_sha256(self) -> str:
        """sha256 of the preset without its seeds, workers and informational fields: runs of different seeds
        of the same study share it (``bench merge`` checks it)."""
        d = to_mapping(self)
        for k in ("seeds", "workers", "expected_minutes", "smoke"):
            d["bench"].pop(k, None)
        return hashlib.sha256(dumps(d).encode()).hexdigest()


@dataclass(frozen=True)
class RunSpec:
    """One model of a seed: ``label`` (its name in the study), train ``fusion``, the ``init`` label it starts
    from ("" = scratch), the training dataset ``role``, extra ``--set`` overrides, and whether the
    ``[fusion_training]`` overrides apply. ``match``: the label of the run whose epochs this one trains,
    exactly (the equal-training control trains as long as the fusion model it controls, which may have
    stopped early on its plateau)."""

    label: str
    fusion: str
    init: str = ""
    role: str = "gibson_like"
    sets: tuple[str, ...] = ()
    fine_tune: bool = False
    match: str = ""

    def name(self, seed: int) -> str:
        return f"{self.label}_s{seed}"

    def eval_roles(self, preset: BenchPreset) -> tuple[str, ...]:
        default = ("gibson_like",) if self.label.startswith("gem-") else ("gibson_like", "sweep", "heading")
        return tuple(r for r in EVAL_ROLES.get(self.label, default) if getattr(preset.datasets, r).enabled)


def gate_calibration_roles(preset: BenchPreset) -> tuple[str, ...]:
    """The datasets whose val splits calibrate the gates together: ``gibson_like`` (collaborators within
    1 m) and, when the study has it, ``gibson_far`` (0.5 to 8 m away), both in held-out buildings, so the
    gates see collaborators that share the view and ones that do not; never a test split."""
    return ("gibson_like", "gibson_far") if preset.datasets.gibson_far.enabled else ("gibson_like",)


def run_specs(preset: BenchPreset) -> list[RunSpec]:
    """The models of every seed, in training order (each after the one it starts from)."""
    b = preset.bench
    out = [RunSpec("none", "none")]
    out += [RunSpec(f, f, "none", fine_tune=True) for f in b.fusions]
    if b.equal_training:
        controlled = "srf" if "srf" in b.fusions else (b.fusions[0] if b.fusions else "")
        out.append(RunSpec("none-ft", "none", "none", fine_tune=True, match=controlled))
    if b.far_training:
        out.append(RunSpec("srf-far", "srf", "none", role="gibson_far", fine_tune=True))
    if b.gem_fusions:
        gem = ("model.aggregator=gem",)
        out.append(RunSpec("gem-none", "none", sets=gem))
        out += [RunSpec(f"gem-{f}", f, "gem-none", sets=gem, fine_tune=True) for f in b.gem_fusions if f != "none"]
    return out


def preset_path(name: str) -> Path:
    return Path(__file__).resolve().parents[1] / "configs" / f"bench_{name}.toml"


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
    except RecordsConfigError as e:  # the file's own errors name it already, and --set errors name --set
        raise ConfigError(str(e) if str(e).startswith((f"{path}:", "--set")) else f"{path}: {e}") from None
    preset = only_roles(preset, path)
    if not preset.datasets.gibson_like.enabled:
        raise ConfigError(f"{path}: datasets.gibson_like: give a spec or a path")
    if preset.bench.far_training and not preset.datasets.gibson_far.enabled:
        raise ConfigError(f"{path}: bench.far_training needs datasets.gibson_far (a spec or a path)")
    # every training config and its overrides must be valid before anything runs
    for spec in run_specs(preset):
        training_config(preset, spec, preset.bench.seeds[0], "x.pt" if spec.init else "")
    if preset.bench.single:
        single_checkpoint(preset)
    _check_endpoints(preset, path)
    return preset


def single_checkpoint(preset: BenchPreset):
    """``bench.single``'s checkpoint, checked to be the study's single-agent model (a "none" model of the
    training config's network at its image size); a ConfigError naming ``bench.single`` otherwise."""
    from ..models.checkpoint import CheckpointError, check_model_matches, load_checkpoint

    cfg = training_config(preset, RunSpec("none", "none"), preset.bench.seeds[0], "")
    try:
        ck = load_checkpoint(preset.bench.single)
        check_model_matches(ck, cfg)
    except (CheckpointError, UsageError) as e:
        raise ConfigError(f"bench.single: {e}") from None
    if ck.config.data.image_size != cfg.data.image_size or ck.config.train.fusion != "none":
        raise ConfigError(f"bench.single: {ck.path} is a {ck.config.train.fusion!r} model at "
                          f"{ck.config.data.image_size} px; the study's single-agent model is 'none' at "
                          f"{cfg.data.image_size} px")
    return ck


def only_roles(preset: BenchPreset, path: Path) -> BenchPreset:
    """The preset with only ``bench.roles`` on (module docstring of :class:`BenchSettings`)."""
    keep = preset.bench.roles
    if not keep:
        return preset
    bad = [r for r in keep if r not in ROLES]
    if bad:
        raise ConfigError(f"{path}: bench.roles: expected some of {', '.join(ROLES)}, got {bad[0]!r}")
    keep = tuple(dict.fromkeys(("gibson_like", *keep)))
    datasets = replace(preset.datasets, **{r: DatasetEntry() for r in ROLES if r not in keep})
    bench = replace(preset.bench, roles=keep, far_training=preset.bench.far_training and "gibson_far" in keep)
    return replace(preset, bench=bench, datasets=datasets,
                   endpoints=tuple(e for e in preset.endpoints if e.dataset in keep))


def _check_endpoints(preset: BenchPreset, path: Path) -> None:
    ks = training_config(preset, RunSpec("none", "none"), preset.bench.seeds[0], "").eval.ks
    names = [e.name for e in preset.endpoints]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: endpoints: names must be distinct, got {names}")
    for e in preset.endpoints:
        where = f"{path}: endpoints.{e.name}"
        if e.dataset not in TEST_ROLES:
            raise ConfigError(f"{where}.dataset: expected one of {', '.join(TEST_ROLES)}, got {e.dataset!r}")
        if e.k not in ks:
            raise ConfigError(f"{where}.k: expected one of the evaluated K {list(ks)}, got {e.k}")
        for which in ("method", "baseline"):
            _, m = e.series(which)
            if m not in EVAL_METHODS:
                raise ConfigError(f"{where}.{which}: expected one of {', '.join(EVAL_METHODS)}, got {m!r}")


def flatten_overrides(d: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Nested overrides -> ``a.b=value`` strings (values as TOML/JSON literals)."""
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out += flatten_overrides(v, key + ".")
        else:
            out.append(f"{key}={json.dumps(v)}")
    return out


def training_config(preset: BenchPreset, spec: RunSpec, seed: int, init_from: str,
                    match_epochs: int | None = None) -> RunConfig:
    """The resolved training config of one model; ``match_epochs``: the epochs of the run it matches
    (``spec.match``), trained exactly (no early stop)."""
    sets = flatten_overrides(preset.training)
    if spec.fine_tune:
        sets += flatten_overrides(preset.fusion_training)
    sets += list(spec.sets)
    if match_epochs is not None:
        sets += [f"train.epochs={match_epochs}", "train.patience=0"]
    sets += [f"train.fusion={spec.fusion}", f"train.seed={seed}", f"train.init_from={json.dumps(init_from)}"]
    try:
        return load_config(preset.bench.train_config, sets)
    except ConfigError as e:
        raise ConfigError(f"bench preset {preset.name!r}, training {spec.label}: {e}") from None


def default_specs_dir() -> Path:
    """``datasets/`` of the working directory, else of the source checkout this package lives in."""
    for cand in (Path.cwd() / "datasets", Path(__file__).resolve().parents[2] / "datasets"):
        if cand.is_dir():
            return cand
    return Path.cwd() / "datasets"


def spec_file(entry: DatasetEntry, specs_dir: Path) -> Path:
    s = entry.spec
    p = Path(s) if (s.endswith(".toml") or os.sep in s) else specs_dir / f"{s}.toml"
    if not p.is_file():
        raise UsageError(f"dataset spec {s!r}: no file {p} (pass --specs DIR with the datasets/*.toml files)")
    return p


def config_sha256(cfg: RunConfig, init_run: str = "", seed: bool = True) -> str:
    """sha256 of the resolved training config, with ``init_from`` named by run (no machine paths); with
    ``seed=False`` the training seed and the init run's seed are left out (the recipe shared by seeds)."""
    d = config_to_dict(cfg)
    d["train"]["init_from"] = f"runs/{init_run}/checkpoints/best.pt" if init_run else ""
    if not seed:
        d["train"].pop("seed", None)
        d["train"]["init_from"] = d["train"]["init_from"].rsplit("_s", 1)[0] if init_run else ""
    return hashlib.sha256(dumps(d).encode()).hexdigest()


__all__ = ["BENCH_PRESETS", "DEFAULT_ENDPOINTS", "EVAL_ROLES", "GATE_MODEL", "HEADLINE_MODEL", "ROLES", "TEST_ROLES", "BenchPreset",
           "BenchSettings", "DatasetEntry", "Endpoint", "RunSpec", "config_sha256", "flatten_overrides",
           "gate_calibration_roles", "load_bench_preset", "run_specs", "single_checkpoint", "spec_file",
           "training_config"]
