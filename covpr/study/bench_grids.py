"""The ``grids`` stage of ``covpr bench`` (:func:`grids_stage`): the qualitative and failure retrieval grids,
drawn from the main dataset's images and the first seed's evaluations, into ``OUT/plots/`` and
``OUT/grids.json`` for the report."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from covpr_sim.records import write_atomic

from .bench_folder import BenchFolder
from .layout import GRIDS_JSON, PLOTS_DIR, RANKED_NPZ
from .preset import RunSpec, training_config


def grids_stage(folder: BenchFolder) -> dict[str, Any]:
    """The qualitative and failure grids (images from the datasets) and grids.json, for the report."""
    from .. import plots

    qual, fails, fail_rows = grids(folder, plots)
    (folder.out / PLOTS_DIR).mkdir(exist_ok=True)
    plots.retrieval_grid(qual, folder.out / PLOTS_DIR / "qualitative.png")
    plots.retrieval_grid(fail_rows, folder.out / PLOTS_DIR / "failures.png",
                         title="failure cases: fusion wrong at R@1 (green = correct, red = wrong)")
    doc = {"plots": {"qualitative": f"{PLOTS_DIR}/qualitative.png", "failures": f"{PLOTS_DIR}/failures.png"},
           "failures": fails}
    write_atomic(folder.out / GRIDS_JSON, json.dumps(doc, indent=2) + "\n")
    return {"failures": len(fails)}


def grids(folder: BenchFolder, plots) -> tuple[list, list[dict[str, Any]], list]:
    """Qualitative rows (evenly spaced test queries) and failure rows (fusion wrong at R@1, largest
    error first) from the first seed's single-agent and fusion models on the main dataset."""
    from ..data.reader import open_split
    from ..data.torch_data import decode_rgb
    from ..evaluation.evaluate import read_per_query

    p = folder.preset
    seed = p.bench.seeds[0]
    fused = "srf" if "srf" in p.bench.fusions and "srf" in p.methods else \
        next((f for f in p.bench.fusions if f in p.methods), None)
    cfg = training_config(p, RunSpec("none", "none"), seed, "")
    thr, size = cfg.eval.threshold_m, min(cfg.data.image_size, 96)
    split = open_split(folder.data_dir("gibson_like"), "test")
    show = [("single", f"none_s{seed}")] + ([(fused, f"{fused}_s{seed}")] if fused else [])
    ranked = {}
    for m, run in show:
        with np.load(folder.eval_dir(run, "gibson_like") / RANKED_NPZ) as z:
            ranked[m] = z[m.replace("-", "_")]
    per = {(r["method"], r["query_id"]): r for r in
           read_per_query(folder.eval_dir(show[-1][1], "gibson_like") / "per_query.jsonl")}
    per_single = {r["query_id"]: r for r in
                  read_per_query(folder.eval_dir(f"none_s{seed}", "gibson_like") / "per_query.jsonl")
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


__all__ = ["grids", "grids_stage"]
