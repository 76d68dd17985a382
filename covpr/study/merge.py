"""``results.json`` and ``report.md`` of a study folder from its per-query files and the runs' ``study.json``
(:func:`finish_report`), and the two other ways in: ``covpr bench merge`` (runs of different seeds, any
machines) and ``covpr bench rebuild`` (a merged or committed folder, from its files alone).

A single run's ``report`` stage, a merge and a rebuild all call :func:`finish_report`, so their numbers
cannot disagree. What a merge accepts is checked before anything is written: the runs' presets (seeds
aside), dataset specs, test groups and training recipes must agree, no seed may repeat, every per-query file
must be complete and consistent (:meth:`~covpr.study.per_query.Study.load`) and be the file its run recorded
(the sha256 table of its ``study.json``, :func:`~covpr.study.per_query.check_recorded`), and ``--out`` may be
none of the runs (nor inside one, nor hold one). Only recorded files are copied, from the bytes that were
checked; the retrieval grids only under the grids stage's own names, as plain files (never through a link).
A rebuild checks the same (and the sha256 of every ``runs/study_<i>.json``, recorded by the merge in
``runs/index.json``) before it computes anything. A run recorded before the hashes were is merged with a
warning that its files cannot be checked.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import sys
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
    RUNS_INDEX,
    STUDY_JSON,
    VALUES_FILE,
    VERSION,
)
from .per_query import RECORD_KEY, Study, check_recorded, read_plain, sha256_file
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
    single = [v.get("optimizer_steps") for v in sorted(runs, key=lambda v: v.get("seed", 0)) if v.get("label") == "none"]
    steps = float(sum(single) / len(single)) if single and all(s is not None for s in single) else None
    # an equal-training control runs exactly its fusion model's epochs by design: its plateau is that model's
    plateau = bool(runs) and all(v.get("stop_reason") == "plateau" for v in runs if not v.get("matches"))
    return Regime(str(weights), int(size), steps, plateau, tuple(int(s) for s in single) if steps is not None else (),
                  r.get("pretraining_steps"))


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
    check_groups(per_query_dir, metas)
    check_recorded(per_query_dir, metas, "")  # nothing is computed from a file that is not what a run recorded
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
    kept = {k: v for k, v in (grids.get("plots") or {}).items() if k in GRID_PLOTS and v == _grid_name(k)
            and (out / v).is_file()}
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
    rec = meta.get(RECORD_KEY)
    if rec is not None and (not isinstance(rec, dict) or not all(
            isinstance(k, str) and isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v) for k, v in rec.items())):
        raise UsageError(f"{where}: {RECORD_KEY} must be a table of per_query/ file name -> sha256 (64 hex digits)")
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


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


def _read_plain_json(path: Path, what: str) -> tuple[bytes, dict[str, Any]]:
    """The bytes of a plain JSON file (no link at its name) and the object they hold."""
    raw = read_plain(path) if path.exists() or path.is_symlink() else None
    if raw is None:
        raise UsageError(f"{what}{path}: no such file")
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise UsageError(f"{what}{path}: unreadable ({type(e).__name__})") from None
    if not isinstance(doc, dict):
        raise UsageError(f"{what}{path}: expected a JSON object, got a {type(doc).__name__}")
    return raw, doc


def check_groups(per_query_dir: Path, metas: Sequence[Mapping[str, Any]], what: str = "") -> None:
    """Every test dataset's groups file is the one each run recorded (``groups_sha256``)."""
    for m in metas:
        for role, d in m["datasets"].items():
            g = per_query_dir / GROUPS_FILE.format(role=role)
            if d["test"] and (not g.is_file() or sha256_file(g) != d["groups_sha256"]):
                raise UsageError(f"{what}{g}: not the groups file of its {STUDY_JSON} (groups_sha256 "
                                 f"{str(d['groups_sha256'])[:12]}): edited, replaced or missing")


def check_agree(names: Sequence[str | Path], metas: Sequence[Mapping[str, Any]], what: str) -> None:
    """The runs are seeds of one study: one preset hash, the same datasets (spec and test groups hashes) and
    training recipes (config hashes), and no seed twice. ``names`` name the runs in the messages."""
    m0, n0 = metas[0], names[0]
    seen: dict[int, str | Path] = {}
    for r, m in zip(names, metas, strict=True):
        if m["study_sha256"] != m0["study_sha256"]:
            raise UsageError(f"{what}: {r}: preset hash {m['study_sha256'][:12]} differs from {n0}'s "
                             f"{m0['study_sha256'][:12]} (another preset or other --set values)")
        for role, d in m0["datasets"].items():
            o = m["datasets"].get(role)
            if o is None or o["spec_sha256"] != d["spec_sha256"] or o.get("groups_sha256") != d.get("groups_sha256"):
                raise UsageError(f"{what}: {r}: dataset {role} differs from {n0}'s (spec or test groups hash)")
        recipes0 = {v["label"]: v["recipe_sha256"] for v in m0["training"].values()}
        for v in m["training"].values():
            if recipes0.get(v["label"]) != v["recipe_sha256"]:
                raise UsageError(f"{what}: {r}: training config of {v['label']} differs from {n0}'s "
                                 f"(config hash {str(v['recipe_sha256'])[:12]})")
        for s in m["seeds"]:
            if s in seen:
                raise UsageError(f"{what}: seed {s} is in both {seen[s]} and {r}")
            seen[s] = r


STUDY_NAME = re.compile(r"study_(\d+)\.json")


def rebuild_report(folder: Path, readme: Path | None = None) -> Path:
    """Recompute results.json, plots and report.md of a merged (or committed) folder from its per_query/
    files and the study.json of every run it merged (``folder/runs/study_<i>.json``); with ``readme``, also
    rewrite that file's results blocks of this folder (:func:`~covpr.study.report.replace_results_blocks`), in the
    file a link names (the link stays). Holds the folder's writer lock (and the README's) throughout; checks
    what the merge recorded (module docstring) before computing anything."""
    from covpr_sim.commands._common import file_lock, writer_lock

    if readme is not None and not readme.is_file():
        raise UsageError(f"--readme: {readme} is not a file")
    if not folder.is_dir():
        raise UsageError(f"bench rebuild: {folder} is not a folder")
    with writer_lock(folder, "bench rebuild"), file_lock(readme, "--readme") if readme else contextlib.nullcontext():
        return _rebuild(folder, readme)


def _rebuild(folder: Path, readme: Path | None) -> Path:
    from .report import README_BEGIN, check_results_blocks, replace_results_blocks

    runs = folder / RUNS_DIR
    found = sorted(runs.glob("study_*.json")) if runs.is_dir() else []
    if not found or not (folder / PER_QUERY_DIR).is_dir():
        raise UsageError(f"bench rebuild: {folder} holds no runs/study_*.json and per_query/ (is it a merged folder?)")
    odd = [p for p in found if not STUDY_NAME.fullmatch(p.name)]
    if odd:
        raise UsageError(f"bench rebuild: {odd[0]}: not a study file of a merge (expected study_<i>.json)")
    paths = sorted(found, key=lambda p: int(STUDY_NAME.fullmatch(p.name).group(1)))
    read = [_read_plain_json(p, "bench rebuild: ") for p in paths]
    docs = [d for _, d in read]
    for p, m in zip(paths, docs, strict=True):
        _check_meta(m, f"bench rebuild: {p}")
    index = runs / RUNS_INDEX
    if index.exists() or index.is_symlink():
        _, idx = _read_plain_json(index, "bench rebuild: ")
        want = idx.get("studies")
        if not isinstance(want, dict) or set(want) != {p.name for p in paths}:
            raise UsageError(f"bench rebuild: {index} lists other study files than {runs} holds "
                             f"({sorted(want) if isinstance(want, dict) else want!r} against "
                             f"{[p.name for p in paths]})")
        for p, (raw, _) in zip(paths, read, strict=True):
            if hashlib.sha256(raw).hexdigest() != want[p.name]:
                raise UsageError(f"bench rebuild: {p} is not the file the merge wrote (its sha256 in {index} "
                                 "differs): edited or replaced after the merge")
    else:
        _warn(f"{runs} has no {RUNS_INDEX} (merged before it was written): its study files are not checked")
    check_agree([p.name for p in paths], docs, "bench rebuild")
    check_groups(folder / PER_QUERY_DIR, docs, "bench rebuild: ")
    for p, m in zip(paths, docs, strict=True):
        if RECORD_KEY not in m:
            _warn(f"{p} records no per-query hashes (a run from before they were): its per_query/ files are "
                  "not checked")
    check_recorded(folder / PER_QUERY_DIR, docs, "bench rebuild: ")
    text = None
    if readme is not None:  # checked before anything is computed or written
        text = readme.read_text(encoding="utf-8")
        begin = README_BEGIN.format(folder=folder.as_posix())
        if text.count(begin) > 1:
            raise UsageError(f"--readme: {readme} holds the results block of {folder.as_posix()} "
                             f"{text.count(begin)} times; keep one")
        try:
            check_results_blocks(text, folder.as_posix())
        except ValueError as e:
            raise UsageError(f"--readme: {readme}: {e}") from None
    doc = _report_of(f"bench rebuild: {folder}", folder, docs)
    if readme is not None and text is not None:
        # a README reached through a link is rewritten where it lies: the link stays
        write_atomic(Path(os.path.realpath(readme)), replace_results_blocks(text, folder.as_posix(), doc))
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
    check_agree(runs, metas, "bench merge")
    for r, m in zip(runs, metas, strict=True):
        for role, d in m["datasets"].items():
            g = r / PER_QUERY_DIR / GROUPS_FILE.format(role=role)
            if d["test"] and (not g.is_file() or sha256_file(g) != d["groups_sha256"]):
                raise UsageError(f"bench merge: {r}: {PER_QUERY_DIR}/{g.name} does not match its {STUDY_JSON}")
        for s in m["seeds"]:
            if not (r / PER_QUERY_DIR / HITS_FILE.format(seed=s)).is_file():
                raise UsageError(f"bench merge: {r}: missing {PER_QUERY_DIR}/{HITS_FILE.format(seed=s)}")
        Study.load(r / PER_QUERY_DIR, m["ks"], seeds=m["seeds"])   # complete and consistent, or refused
        if not check_recorded(r / PER_QUERY_DIR, [m], "bench merge: "):  # and what the run recorded
            _warn(f"{r / STUDY_JSON} records no per-query hashes (a run from before they were): its "
                  f"{PER_QUERY_DIR}/ files are not checked")
    from covpr_sim.commands._common import writer_lock

    with writer_lock(out):
        return _write_merge(runs, metas, out, force)


def _empty(folder: Path) -> None:
    """Remove what ``folder`` holds (not the folder: its writer lock is held on it)."""
    for p in list(folder.iterdir()):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)


def _write_merge(runs: Sequence[Path], metas: Sequence[Mapping[str, Any]], out: Path, force: bool) -> Path:
    if any(out.iterdir()):  # the lock made the folder when it was missing
        if not force:
            raise UsageError(f"--out: {out} is not empty; pass --force to overwrite")
        _empty(out)
    try:
        return _merge_into(runs, metas, out)
    except BaseException:  # a merge refused while writing leaves nothing: the rerun needs no --force
        _empty(out)
        raise


def _copy_checked(src: Path, dst: Path, record: Mapping[str, Any]) -> None:
    """Copy the bytes of the plain file ``src`` that were checked against the run's record to ``dst``."""
    data = read_plain(src)
    want = (record.get(RECORD_KEY) or {}).get(src.name)
    if want is not None and hashlib.sha256(data).hexdigest() != want:
        raise UsageError(f"bench merge: {src} is not the file its run recorded (changed during the merge?)")
    write_atomic(dst, data)


def _merge_into(runs: Sequence[Path], metas: Sequence[Mapping[str, Any]], out: Path) -> Path:
    pq = out / PER_QUERY_DIR
    pq.mkdir(parents=True, exist_ok=True)
    for f in sorted((runs[0] / PER_QUERY_DIR).glob(GROUPS_FILE.format(role="*"))):
        _copy_checked(f, pq / f.name, metas[0])
    for r, m in zip(runs, metas, strict=True):
        for s in m["seeds"]:
            for name in (HITS_FILE.format(seed=s), VALUES_FILE.format(seed=s)):
                if (r / PER_QUERY_DIR / name).is_file():
                    _copy_checked(r / PER_QUERY_DIR / name, pq / name, m)
    (out / RUNS_DIR).mkdir(exist_ok=True)
    index = {}
    for i, m in enumerate(metas):
        raw = (json.dumps(m, indent=2, sort_keys=True) + "\n").encode()
        write_atomic(out / RUNS_DIR / f"study_{i}.json", raw)
        index[f"study_{i}.json"] = hashlib.sha256(raw).hexdigest()
    write_atomic(out / RUNS_DIR / RUNS_INDEX, json.dumps({"studies": index}, indent=2, sort_keys=True) + "\n")
    _copy_grids(runs, out)
    _report_of("bench merge", out, metas)
    return out / REPORT_MD


def _grid_name(key: str) -> str:
    """Where the grids stage writes the grid ``key``: the only name a grids.json may give it."""
    return f"{PLOTS_DIR}/{key}.png"


def _copy_grids(runs: Sequence[Path], out: Path) -> None:
    """grids.json and its images from the first run whose grids.json names them where the grids stage writes
    them (:func:`_grid_name`) and holds them as plain files (no link, at the file or its plots/ folder): a
    grids.json cannot bring any other file of a run (nor one outside it) into the merge."""
    for r in runs:
        g = r / GRIDS_JSON
        if not g.exists() and not g.is_symlink():
            continue
        try:
            raw, doc = _read_plain_json(g, "")
        except UsageError as e:
            _warn(f"the retrieval grids of {r} are not used: {e}")
            continue
        plots = doc.get("plots") if isinstance(doc.get("plots"), dict) else {}
        keys = [k for k in GRID_PLOTS if k in plots]
        bad = [k for k in keys if plots[k] != _grid_name(k)]
        if not keys or bad or (r / PLOTS_DIR).is_symlink():
            if bad or (r / PLOTS_DIR).is_symlink():
                _warn(f"the retrieval grids of {r} are not used: {GRIDS_JSON} must name them "
                      f"{', '.join(_grid_name(k) for k in GRID_PLOTS)} in a plain {PLOTS_DIR}/ folder")
            continue
        try:
            images = {k: read_plain(r / _grid_name(k)) for k in keys}
        except UsageError as e:
            _warn(f"the retrieval grids of {r} are not used: {e}")
            continue
        (out / PLOTS_DIR).mkdir(exist_ok=True)
        for k, data in images.items():
            write_atomic(out / _grid_name(k), data)
        write_atomic(out / GRIDS_JSON, raw)
        return


__all__ = ["assemble_results", "check_agree", "check_groups", "finish_report", "merge_runs", "rebuild_report",
           "regime_of"]
