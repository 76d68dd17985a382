"""``results.json`` and ``report.md`` of a study folder from its per-query files and the runs' ``study.json``
(:func:`finish_report`), and the two other ways in: ``covpr bench merge`` (runs of different seeds, any
machines) and ``covpr bench rebuild`` (a merged or committed folder, from its files alone).

A single run's ``report`` stage, a merge and a rebuild all call :func:`finish_report`, so their numbers
cannot disagree. What a merge accepts is checked before anything is written: the runs' presets (seeds
aside), dataset specs, test groups and training recipes must agree, no seed may repeat, every per-query file
must be complete and consistent (:meth:`~covpr.study.per_query.Study.load`), and ``--out`` may be none of
the runs (nor inside one, nor hold one).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from covpr_sim.config_loader import ConfigError as RecordsConfigError
from covpr_sim.config_loader import from_mapping
from covpr_sim.records import write_atomic

from ..errors import UsageError
from .analysis import Regime, build_results
from .layout import (
    FORMAT,
    GRID_PLOTS,
    GRIDS_JSON,
    GROUPS_FILE,
    HITS_FILE,
    PER_QUERY_DIR,
    PLOTS_DIR,
    REPORT_MD,
    RESULTS_JSON,
    RUNS_DIR,
    STUDY_JSON,
    VALUES_FILE,
    VERSION,
)
from .per_query import Study, sha256_file
from .preset import DEFAULT_ENDPOINTS, BenchPreset, Endpoint


def regime_of(metas: Sequence[Mapping[str, Any]]) -> Regime:
    """The regime of a study from its runs' study.json (older runs: parsed from the model line; optimizer
    steps not recorded)."""
    m0 = metas[0]
    r = m0.get("regime") or {}
    weights, size = r.get("weights"), r.get("image_size")
    if weights is None or size is None:
        m = re.search(r"(\d+) px, weights (\S+)", m0.get("model", ""))
        size, weights = (int(m.group(1)), m.group(2)) if m else (0, "unknown")
    runs = [v for meta in metas for v in meta["training"].values()]
    single = [v.get("optimizer_steps") for v in runs if v.get("label") == "none"]
    steps = float(sum(single) / len(single)) if single and all(s is not None for s in single) else None
    # an equal-training control runs exactly its fusion model's epochs by design: its plateau is that model's
    plateau = bool(runs) and all(v.get("stop_reason") == "plateau" for v in runs if not v.get("matches"))
    return Regime(str(weights), int(size), steps, plateau)


def _endpoints(meta: Mapping[str, Any]) -> tuple[Endpoint, ...]:
    raw = (meta.get("preset_resolved") or {}).get("endpoints")
    if raw is None:   # a study from before declared endpoints: the defaults of this code
        return DEFAULT_ENDPOINTS
    try:
        return tuple(from_mapping(Endpoint, e, f"endpoints[{i}]") for i, e in enumerate(raw))
    except RecordsConfigError as e:
        raise UsageError(f"{STUDY_JSON}: {e}") from None


def assemble_results(metas: Sequence[Mapping[str, Any]], per_query_dir: Path) -> dict[str, Any]:
    """results.json from the per-query files and the runs' study.json documents (one run or several)."""
    m0 = metas[0]
    study = Study.load(per_query_dir, m0["ks"])
    want = sorted(s for m in metas for s in m["seeds"])
    if list(study.seeds) != want:
        raise UsageError(f"{per_query_dir}: hits for seeds {list(study.seeds)}, expected {want}")
    bench = m0["preset_resolved"]["bench"]
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION, "preset": m0["preset"],
                           "study_sha256": m0["study_sha256"], "preset_resolved": m0["preset_resolved"],
                           "machines": sorted({m["machine"] for m in metas}), "model": m0["model"],
                           "threshold_m": m0["threshold_m"], "training_schedule": m0["training_schedule"],
                           "endpoints_declared": "endpoints" in m0["preset_resolved"]}
    doc.update(build_results(study, m0["methods"], int(bench["bootstrap"]),
                             adjustment=bench.get("multiplicity", "holm"), endpoints=_endpoints(m0),
                             regime=regime_of(metas)))
    for role, d in doc.get("datasets", {}).items():
        meta = {k: v for k, v in m0["datasets"][role].items() if k not in ("groups_sha256", "test")}
        doc["datasets"][role] = {**meta, **d}
    doc["training_data"] = {r: {k: v for k, v in d.items() if k not in ("groups_sha256", "test", "chance_recall@1")}
                            for r, d in m0["datasets"].items() if not d["test"]}
    doc["training"] = {k: v for m in metas for k, v in m["training"].items()}
    doc["stages"] = {f"{st}" + (f" (run {i + 1})" if len(metas) > 1 else ""): v
                     for i, m in enumerate(metas) for st, v in m["stages"].items()}
    doc["wall_time_s"] = float(sum(m["wall_time_s"] for m in metas))
    if doc.get("compression"):
        _message_budget(doc, m0)
    if doc.get("gated"):
        doc["gated"]["calibration"] = {k: v for m in metas for k, v in (m.get("gates") or {}).items()}
        _gate_messages(doc, m0)
    doc["plots"] = {}
    doc["failures"] = []
    return doc


def _gate_messages(doc: dict[str, Any], meta: Mapping[str, Any]) -> None:
    """Bytes a collaborator sends per query under the gates decided before sending (fp32 descriptors)."""
    from .gates import DECIDE_BEFORE_SENDING

    full = 4 * int(meta.get("descriptor_dim") or 0)
    out = {}
    for m, r in doc["gated"]["methods"].items():
        rate = ((r.get("fused_by_distance") or {}).get("overall") or {}).get("mean")
        if m in DECIDE_BEFORE_SENDING and rate is not None and full:
            out[m] = {"sent_share": rate, "mean_bytes": rate * full, "full_bytes": full}
    if out:
        doc["gate_messages"] = out


def _message_budget(doc: dict[str, Any], meta: Mapping[str, Any]) -> None:
    """Bytes per message of every share code and the messages a team sustains on the preset's link."""
    from ..evaluation import compression

    b = meta["preset_resolved"]["bench"]
    dim = int(meta.get("descriptor_dim") or 0)
    c = doc["compression"]
    c["descriptor_dim"] = dim
    c["bytes"] = {code: compression.message_bytes(code, dim) for code in c["codes"]}
    c["bytes"]["none"] = compression.message_bytes("none", dim)
    c["not_evaluated"] = {code: "its PCA keeps more components than the training database has descriptors"
                          for code in b["share"] if code not in c["codes"]}
    c["link"] = {"link_bit_s": b["link_bit_s"], "rate_hz": b["rate_hz"],
                 "rows": compression.link_budget(c["bytes"], b["link_bit_s"], b["rate_hz"], team_sizes=(2, 3, 5))}


def finish_report(out: Path, metas: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """results.json, plots and report.md of ``out`` from ``out/per_query`` and the runs' study.json; the
    retrieval grids of ``out/grids.json`` (drawn by the ``grids`` stage) are embedded when their images are
    there."""
    from .report import make_plots, render_report

    doc = assemble_results(metas, out / PER_QUERY_DIR)
    make_plots(out, doc)
    grids = _read_json(out / GRIDS_JSON) if (out / GRIDS_JSON).is_file() else {}
    kept = {k: v for k, v in (grids.get("plots") or {}).items() if k in GRID_PLOTS and (out / v).is_file()}
    if kept:
        doc["plots"].update(kept)
        doc["failures"] = grids.get("failures") or []
    write_atomic(out / RESULTS_JSON, json.dumps(doc, indent=2) + "\n")
    write_atomic(out / REPORT_MD, render_report(doc))
    return doc


def _read_json(path: Path, what: str = "") -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise UsageError(f"{what}{path}: unreadable ({type(e).__name__})") from None
    if not isinstance(doc, dict):
        raise UsageError(f"{what}{path}: expected a JSON object, got a {type(doc).__name__}")
    return doc


META_KEYS = {"format": str, "version": int, "study_sha256": str, "preset": str, "preset_resolved": dict,
             "seeds": list, "methods": list, "ks": list, "threshold_m": (int, float), "machine": str, "model": str,
             "training_schedule": dict, "datasets": dict, "training": dict, "stages": dict,
             "wall_time_s": (int, float)}


def _check_meta(meta: Mapping[str, Any], where: str) -> None:
    for key, tp in META_KEYS.items():
        if key not in meta:
            raise UsageError(f"{where}: no field {key!r}")
        if not isinstance(meta[key], tp) or isinstance(meta[key], bool):
            raise UsageError(f"{where}: field {key!r} has the wrong type ({type(meta[key]).__name__})")
    if meta["format"] != FORMAT or meta["version"] != VERSION:
        raise UsageError(f"{where}: format {meta['format']} v{meta['version']}, expected {FORMAT} v{VERSION}")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in meta["seeds"]) or not meta["seeds"]:
        raise UsageError(f"{where}: seeds must be a list of integers >= 0")
    for name, run in meta["training"].items():
        if not isinstance(run, dict) or not isinstance(run.get("label"), str) or "recipe_sha256" not in run:
            raise UsageError(f"{where}: training run {name!r} lacks its label or recipe_sha256")
    for role, d in meta["datasets"].items():
        if not isinstance(d, dict) or "spec_sha256" not in d or "test" not in d:
            raise UsageError(f"{where}: dataset {role!r} lacks spec_sha256 or test")
        if not isinstance(d["spec_sha256"], str) or not isinstance(d["test"], bool) or (
                d["test"] and not isinstance(d.get("groups_sha256"), str)):
            raise UsageError(f"{where}: dataset {role!r}: spec_sha256 (and groups_sha256 of a test dataset) must be "
                             "strings, test true or false")
    # what the analysis and the report read, with the types they read it as: a crafted or damaged study.json
    # is one line naming the field, never a KeyError or TypeError from deep inside the report
    if not meta["ks"] or not all(_count(k, 1) for k in meta["ks"]):
        raise UsageError(f"{where}: ks must be a non-empty list of integers >= 1, got {meta['ks'][:5]}")
    if not meta["methods"] or not all(isinstance(m, str) for m in meta["methods"]):
        raise UsageError(f"{where}: methods must be a non-empty list of method names")
    if not isinstance(meta["preset_resolved"].get("bench"), dict):
        raise UsageError(f"{where}: preset_resolved.bench: expected the resolved preset's bench table")
    try:
        from_mapping(BenchPreset, meta["preset_resolved"], "preset_resolved")
    except (RecordsConfigError, UsageError) as e:
        raise UsageError(f"{where}: {str(e).splitlines()[0]}") from None
    for key in ("single_epochs", "fine_tune_epochs"):
        if not _count(meta["training_schedule"].get(key), 0):
            raise UsageError(f"{where}: training_schedule.{key} must be an integer >= 0")
    if meta.get("regime") is not None and not isinstance(meta["regime"], dict):
        raise UsageError(f"{where}: regime must be a table")
    if meta.get("descriptor_dim") is not None and not _count(meta["descriptor_dim"], 0):
        raise UsageError(f"{where}: descriptor_dim must be an integer >= 0")
    for name, st in meta["stages"].items():
        if not isinstance(st, dict) or not isinstance(st.get("wall_s"), (int, float)) or isinstance(st["wall_s"], bool):
            raise UsageError(f"{where}: stage {name!r} must be a table with its wall_s (seconds)")


def _count(v: Any, low: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


def _report_of(where: str, out: Path, metas: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """:func:`finish_report` on study.json documents read from files: a structure the checks above let through
    but the analysis cannot use is still one line naming them."""
    try:
        return finish_report(out, metas)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        if isinstance(e, UsageError):
            raise
        raise UsageError(f"{where}: the runs' {STUDY_JSON} do not hold what the report needs ({type(e).__name__}: "
                         f"{str(e)[:120]})") from None


def rebuild_report(folder: Path, readme: Path | None = None) -> Path:
    """Recompute results.json, plots and report.md of a merged (or committed) folder from its per_query/
    files and the study.json of every run it merged (``folder/runs/study_<i>.json``); with ``readme``, also
    rewrite that file's results block of this folder (:func:`~covpr.study.report.readme_summary`)."""
    from .report import readme_summary, replace_readme_block

    if readme is not None and not readme.is_file():
        raise UsageError(f"--readme: {readme} is not a file")
    metas = sorted((folder / RUNS_DIR).glob("study_*.json"), key=lambda p: int(p.stem.split("_")[1])) \
        if (folder / RUNS_DIR).is_dir() else []
    if not metas or not (folder / PER_QUERY_DIR).is_dir():
        raise UsageError(f"bench rebuild: {folder} holds no runs/study_*.json and per_query/ (is it a merged folder?)")
    docs = [_read_json(p, "bench rebuild: ") for p in metas]
    for p, m in zip(metas, docs, strict=True):
        _check_meta(m, f"bench rebuild: {p}")
    doc = _report_of(f"bench rebuild: {folder}", folder, docs)
    if readme is not None:
        try:
            text = replace_readme_block(readme.read_text(encoding="utf-8"), folder.as_posix(), readme_summary(doc))
        except ValueError as e:
            raise UsageError(f"--readme: {readme}: {e}") from None
        write_atomic(readme, text)
    return folder / REPORT_MD


def _inside(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies inside it."""
    return a == b or b in a.parents


def merge_runs(run_dirs: Sequence[str | os.PathLike], out: str | os.PathLike, force: bool = False) -> Path:
    """``covpr bench merge``: one report from finished runs of different seeds of the same study (see the
    module docstring for what is refused). The retrieval grids come from the first run that has them."""
    runs = [Path(r) for r in run_dirs]
    if not runs:
        raise UsageError("bench merge: give at least one run folder")
    out = Path(out)
    for r in runs:
        if _inside(out.resolve(), r.resolve()) or _inside(r.resolve(), out.resolve()):
            raise UsageError(f"bench merge: --out {out} is (or holds, or lies in) the input run {r}; choose another "
                             "folder")
    metas = []
    for r in runs:
        p = r / STUDY_JSON
        if not p.is_file() or not (r / PER_QUERY_DIR).is_dir():
            raise UsageError(f"bench merge: {r} is not a finished covpr bench run (no {STUDY_JSON} / {PER_QUERY_DIR}/)")
        m = _read_json(p, "bench merge: ")
        _check_meta(m, f"bench merge: {p}")
        metas.append(m)
    m0 = metas[0]
    seen: dict[int, Path] = {}
    for r, m in zip(runs, metas, strict=True):
        if m["study_sha256"] != m0["study_sha256"]:
            raise UsageError(f"bench merge: {r}: preset hash {m['study_sha256'][:12]} differs from {runs[0]}'s "
                             f"{m0['study_sha256'][:12]} (another preset or other --set values)")
        for role, d in m0["datasets"].items():
            o = m["datasets"].get(role)
            if o is None or o["spec_sha256"] != d["spec_sha256"] or o.get("groups_sha256") != d.get("groups_sha256"):
                raise UsageError(f"bench merge: {r}: dataset {role} differs from {runs[0]}'s (spec or test groups hash)")
        recipes0 = {v["label"]: v["recipe_sha256"] for v in m0["training"].values()}
        for v in m["training"].values():
            if recipes0.get(v["label"]) != v["recipe_sha256"]:
                raise UsageError(f"bench merge: {r}: training config of {v['label']} differs from {runs[0]}'s "
                                 f"(config hash {v['recipe_sha256'][:12]})")
        for s in m["seeds"]:
            if s in seen:
                raise UsageError(f"bench merge: seed {s} is in both {seen[s]} and {r}")
            seen[s] = r
        for role, d in m["datasets"].items():
            g = r / PER_QUERY_DIR / GROUPS_FILE.format(role=role)
            if d["test"] and (not g.is_file() or sha256_file(g) != d["groups_sha256"]):
                raise UsageError(f"bench merge: {r}: {PER_QUERY_DIR}/{g.name} does not match its {STUDY_JSON}")
        for s in m["seeds"]:
            if not (r / PER_QUERY_DIR / HITS_FILE.format(seed=s)).is_file():
                raise UsageError(f"bench merge: {r}: missing {PER_QUERY_DIR}/{HITS_FILE.format(seed=s)}")
        Study.load(r / PER_QUERY_DIR, m["ks"], seeds=m["seeds"])   # complete and consistent, or refused
    from covpr_sim.commands._common import writer_lock

    with writer_lock(out):
        return _write_merge(runs, metas, out, force)


def _write_merge(runs: Sequence[Path], metas: Sequence[Mapping[str, Any]], out: Path, force: bool) -> Path:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not force:
            raise UsageError(f"--out: {out} is not empty; pass --force to overwrite")
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    existed = out.is_dir()  # empty here
    try:
        return _merge_into(runs, metas, out)
    except BaseException:  # a merge refused while writing leaves nothing: the rerun needs no --force
        if existed:
            for p in list(out.iterdir()):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink()
        else:
            shutil.rmtree(out, ignore_errors=True)
        raise


def _merge_into(runs: Sequence[Path], metas: Sequence[Mapping[str, Any]], out: Path) -> Path:
    pq = out / PER_QUERY_DIR
    pq.mkdir(parents=True, exist_ok=True)
    for f in sorted((runs[0] / PER_QUERY_DIR).glob(GROUPS_FILE.format(role="*"))):
        shutil.copyfile(f, pq / f.name)
    for r, m in zip(runs, metas, strict=True):
        for s in m["seeds"]:
            for name in (HITS_FILE.format(seed=s), VALUES_FILE.format(seed=s)):
                if (r / PER_QUERY_DIR / name).is_file():
                    shutil.copyfile(r / PER_QUERY_DIR / name, pq / name)
    (out / RUNS_DIR).mkdir(exist_ok=True)
    for i, m in enumerate(metas):
        write_atomic(out / RUNS_DIR / f"study_{i}.json", json.dumps(m, indent=2, sort_keys=True) + "\n")
    _copy_grids(runs, out)
    _report_of("bench merge", out, metas)
    return out / REPORT_MD


def _copy_grids(runs: Sequence[Path], out: Path) -> None:
    for r in runs:
        g = r / GRIDS_JSON
        if not g.is_file():
            continue
        doc = _read_json(g, "bench merge: ")
        files = [v for k, v in (doc.get("plots") or {}).items() if k in GRID_PLOTS and isinstance(v, str)]
        if not all((r / f).is_file() and not Path(f).is_absolute() and ".." not in Path(f).parts for f in files):
            continue
        (out / PLOTS_DIR).mkdir(exist_ok=True)
        for f in files:
            shutil.copyfile(r / f, out / f)
        shutil.copyfile(g, out / GRIDS_JSON)
        return


__all__ = ["assemble_results", "finish_report", "merge_runs", "rebuild_report", "regime_of"]
