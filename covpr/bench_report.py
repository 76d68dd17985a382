"""The benchmark's report: ``results.json``, ``plots/`` and ``report.md`` from a run's (or several runs')
per-query files and ``study.json``, and ``covpr bench merge`` / ``covpr bench rebuild``.

A single run (the ``report`` stage of :class:`covpr.bench.Bench`), a merge of runs of different seeds and a
rebuild of a committed folder all go through :func:`finish_report`, so their numbers cannot disagree.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from covpr_sim.config_loader import from_mapping
from covpr_sim.records import write_atomic

from .bench import (
    FORMAT,
    PER_QUERY_DIR,
    PLOTS_DIR,
    RANKED_NPZ,
    REPORT_MD,
    RESULTS_JSON,
    STUDY_JSON,
    VERSION,
    Bench,
    BenchPreset,
)
from .errors import UsageError


def assemble_results(metas: Sequence[Mapping[str, Any]], per_query_dir: Path) -> dict[str, Any]:
    """results.json from the per-query files and the runs' study.json documents (one run or several)."""
    from .evaluation.study import Study, build_results

    m0 = metas[0]
    study = Study.load(per_query_dir, m0["ks"])
    want = sorted(s for m in metas for s in m["seeds"])
    if list(study.seeds) != want:
        raise UsageError(f"{per_query_dir}: hits for seeds {list(study.seeds)}, expected {want}")
    bootstrap = int(m0["preset_resolved"]["bench"]["bootstrap"])
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION, "preset": m0["preset"],
                           "study_sha256": m0["study_sha256"], "preset_resolved": m0["preset_resolved"],
                           "machines": sorted({m["machine"] for m in metas}), "model": m0["model"],
                           "threshold_m": m0["threshold_m"], "training_schedule": m0["training_schedule"]}
    doc.update(build_results(study, m0["methods"], bootstrap))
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
    doc["plots"] = {}
    doc["failures"] = []
    return doc


def _message_budget(doc: dict[str, Any], meta: Mapping[str, Any]) -> None:
    """Bytes per message of every share code and the messages a team sustains on the preset's link."""
    from .evaluation import compression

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


def make_plots(out: Path, doc: dict[str, Any]) -> None:
    """Every figure of the report from the results document (interval bounds from each record's ci95)."""
    from . import plots

    pdir = out / PLOTS_DIR
    pdir.mkdir(exist_ok=True)
    P = doc["plots"]
    ks = doc["ks"]

    def trio(recs: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        def g(r, i=None):
            v = r["mean"] if i is None else r["ci95"][i]
            return np.nan if v is None else v
        return (np.array([g(r) for r in recs], float), np.array([g(r, 0) for r in recs], float),
                np.array([g(r, 1) for r in recs], float))

    def stack(table: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]], kk: Sequence[int]):
        out_ = {}
        for m, byk in table.items():
            parts = [trio(byk[f"@{k}"]) for k in kk]
            out_[m] = tuple(np.stack([p[i] for p in parts], axis=1) for i in range(3))
        return out_

    if doc.get("methods"):
        series = {m: tuple(np.array(x) for x in zip(*[trio([r[f"recall@{k}"]]) for k in ks], strict=True))
                  for m, r in doc["methods"].items()}
        series = {m: (v[0][:, 0], v[1][:, 0], v[2][:, 0]) for m, v in series.items()}
        plots.error_bars(series, ks, pdir / "error_rates.png",
                         title=f"error rate per method, {doc['datasets']['gibson_like']['name']} test (95% intervals)")
        P["error_rates"] = f"{PLOTS_DIR}/error_rates.png"
    d = doc.get("distance_sweep")
    if d:
        if d["gain"]:
            plots.gain_heatmap(stack(d["gain"], ks), d["values"], ks, pdir / "gain_heatmap.png",
                               title="gain over single-agent recall (points), distance x K")
            P["gain_heatmap"] = f"{PLOTS_DIR}/gain_heatmap.png"
            plots.recall_vs_distance(stack(d["gain"], ks), d["values"], ks, pdir / "gain_vs_distance.png",
                                     ylabel="gain", title="gain over single against distance (bands: 95% intervals)")
            P["gain_vs_distance"] = f"{PLOTS_DIR}/gain_vs_distance.png"
        plots.recall_vs_distance(stack(d["recall"], ks), d["values"], ks, pdir / "recall_vs_distance.png")
        P["recall_vs_distance"] = f"{PLOTS_DIR}/recall_vs_distance.png"
    h = doc.get("heading")
    if h and h.get("gain"):
        plots.recall_vs_distance(stack(h["gain"], ks[:1]), h["values"], ks[:1], pdir / "gain_vs_heading.png",
                                 xlabel="yaw difference ego - collaborator (degrees)", ylabel="gain",
                                 title="gain over single against relative heading (95% intervals)")
        P["gain_vs_heading"] = f"{PLOTS_DIR}/gain_vs_heading.png"
    t = doc.get("team_size")
    if t and t.get("values"):
        nest = t.get("nested") or {}
        nested = {m: tuple(a[:, None] for a in trio(v["recall"][f"@{ks[0]}"])) for m, v in nest.items()}
        nvalues = next(iter(nest.values()))["values"] if nest else None
        plots.recall_vs_team(stack(t["recall"], ks[:1]), t["values"], ks, pdir / "team_size.png",
                             nested=nested or None, nested_values=nvalues)
        P["team_size"] = f"{PLOTS_DIR}/team_size.png"
    both = {name: {m: v for m, v in stack(g["recall"], ks[:1]).items() if m in ("single", "avg", "srf")}
            for name, g in (doc.get("conditions") or {}).items() if g["values"] == [False, True]}
    if both:
        plots.conditions_bars(both, ks, pdir / "conditions.png")
        P["conditions"] = f"{PLOTS_DIR}/conditions.png"
    c = doc.get("compression")
    if c and c.get("recall"):
        series = {}
        for m, byc in c["recall"].items():
            codes = list(byc)
            y, lo, hi = trio([byc[x] for x in codes])
            series[m] = (np.array([c["bytes"][x] for x in codes], float), y, lo, hi)
        s1 = doc["methods"]["single"][f"recall@{ks[0]}"]
        plots.recall_vs_bytes(series, pdir / "recall_vs_bytes.png", baseline=(s1["mean"], *s1["ci95"]), k=ks[0])
        P["recall_vs_bytes"] = f"{PLOTS_DIR}/recall_vs_bytes.png"


def _metas(run_dirs: Sequence[Path]) -> list[dict[str, Any]]:
    return [json.loads((Path(r) / STUDY_JSON).read_text()) for r in run_dirs]


def rebuild_report(folder: Path) -> Path:
    """Recompute results.json, plots and report.md of a merged (or committed) folder from its per_query/ files
    and the study.json of every run it merged (``folder/runs/study_<i>.json``)."""
    metas = sorted((folder / "runs").glob("study_*.json"), key=lambda p: int(p.stem.split("_")[1]))
    if not metas or not (folder / PER_QUERY_DIR).is_dir():
        raise UsageError(f"bench rebuild: {folder} holds no runs/study_*.json and per_query/ (is it a merged folder?)")
    previous = json.loads((folder / RESULTS_JSON).read_text()) if (folder / RESULTS_JSON).is_file() else {}
    finish_report(folder, [], metas=[json.loads(p.read_text()) for p in metas], previous=previous)
    return folder / REPORT_MD


def finish_report(out: Path, run_dirs: Sequence[Path], grids: Bench | None = None,
                  metas: Sequence[dict[str, Any]] | None = None,
                  previous: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """results.json, plots and report.md of ``out`` from ``out/per_query`` and the runs' study.json.
    Without ``grids`` (no datasets at hand), the qualitative and failure grids of a ``previous`` results
    document are kept when their images are still there (a rebuild of a committed folder)."""
    from .evaluation.report import render_report

    metas = list(metas) if metas is not None else _metas(run_dirs)
    doc = assemble_results(metas, out / PER_QUERY_DIR)
    make_plots(out, doc)
    if grids is not None:
        from . import plots

        qual, fails, fail_rows = grids._grids(plots)
        plots.retrieval_grid(qual, out / PLOTS_DIR / "qualitative.png")
        plots.retrieval_grid(fail_rows, out / PLOTS_DIR / "failures.png",
                             title="failure cases: fusion wrong at R@1 (green = correct, red = wrong)")
        doc["plots"].update(qualitative=f"{PLOTS_DIR}/qualitative.png", failures=f"{PLOTS_DIR}/failures.png")
        doc["failures"] = fails
    elif previous:
        kept = {k: v for k, v in (previous.get("plots") or {}).items()
                if k in ("qualitative", "failures") and (out / v).is_file()}
        if kept:
            doc["plots"].update(kept)
            doc["failures"] = previous.get("failures") or []
    write_atomic(out / RESULTS_JSON, json.dumps(doc, indent=2) + "\n")
    write_atomic(out / REPORT_MD, render_report(doc))
    return doc


def merge_runs(run_dirs: Sequence[str | os.PathLike], out: str | os.PathLike, force: bool = False,
               data_root: str | os.PathLike | None = None) -> Path:
    """``covpr bench merge``: one report from finished runs of different seeds of the same study. Refuses
    runs whose preset (seeds aside), dataset specs, test groups or training recipes differ, or that repeat
    a seed. The qualitative grids come from the first run when its evaluations and datasets (``data_root``,
    default ``RUN/data``) are still there."""
    from .evaluation.study import sha256_file

    runs = [Path(r) for r in run_dirs]
    if len(runs) < 1:
        raise UsageError("bench merge: give at least one run folder")
    metas = []
    for r in runs:
        p = r / STUDY_JSON
        if not p.is_file() or not (r / PER_QUERY_DIR).is_dir():
            raise UsageError(f"bench merge: {r} is not a finished covpr bench run (no {STUDY_JSON} / {PER_QUERY_DIR}/)")
        try:
            metas.append(json.loads(p.read_text()))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise UsageError(f"bench merge: {p}: unreadable ({e})") from None
    m0 = metas[0]
    seen: dict[int, Path] = {}
    for r, m in zip(runs, metas, strict=True):
        if m.get("format") != FORMAT or m.get("version") != VERSION:
            raise UsageError(f"bench merge: {r}: format {m.get('format')} v{m.get('version')}, expected {FORMAT} v{VERSION}")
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
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not force:
            raise UsageError(f"--out: {out} is not empty; pass --force to overwrite")
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    pq = out / PER_QUERY_DIR
    pq.mkdir(parents=True, exist_ok=True)
    for f in sorted((runs[0] / PER_QUERY_DIR).glob("groups_*.jsonl.gz")):
        shutil.copyfile(f, pq / f.name)
    for r, m in zip(runs, metas, strict=True):
        for s in m["seeds"]:
            src = r / PER_QUERY_DIR / f"hits_s{s}.jsonl.gz"
            if not src.is_file():
                raise UsageError(f"bench merge: {r}: missing {PER_QUERY_DIR}/{src.name}")
            shutil.copyfile(src, pq / src.name)
    for role, d in m0["datasets"].items():
        if d["test"] and sha256_file(pq / f"groups_{role}.jsonl.gz") != d["groups_sha256"]:
            raise UsageError(f"bench merge: {runs[0]}: {PER_QUERY_DIR}/groups_{role}.jsonl.gz does not match its study.json")
    metas_dir = out / "runs"
    metas_dir.mkdir(exist_ok=True)
    for i, m in enumerate(metas):
        write_atomic(metas_dir / f"study_{i}.json", json.dumps(m, indent=2, sort_keys=True) + "\n")
    grids = None
    try:
        preset = from_mapping(BenchPreset, m0["preset_resolved"])
        b = Bench(preset, runs[0], progress=False)
        b.data_root = Path(data_root) if data_root else runs[0] / "data"
        if all(b.data_dir(r).is_dir() for r in ("gibson_like",)) and (b.eval_dir(f"none_s{metas[0]['seeds'][0]}", "gibson_like") / RANKED_NPZ).is_file():
            grids = b
    except Exception:  # the grids are optional: a merge of committed files has no datasets to show
        grids = None
    finish_report(out, runs, grids=grids, metas=metas)
    return out / REPORT_MD


__all__ = ["assemble_results", "finish_report", "make_plots", "merge_runs", "rebuild_report"]
