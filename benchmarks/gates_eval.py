"""The gated fusions of one trained single-agent model against their targets, as a one-model study:

    python benchmarks/gates_eval.py --checkpoint RUN/checkpoints/best.pt --out OUT [--data DIR] [--size 128]

Generates (once, into ``--data``, default ``OUT/data``) the test splits of ``sweep``, ``heading`` and
``gibson_like``, its val split, and the val split of ``gibson_far`` (gibson_like's 3 val apartments with
collaborators 0.5 to 8 m away) at ``--size`` px; calibrates the gates on both val splits together (near and
far collaborators, as the study does); evaluates single, query-time SRF and
every gated SRF on each test split with the model; writes the study's per-query files and
``runs/study_0.json`` and builds ``results.json`` and ``report.md`` with the study's own analysis
(:func:`covpr.study.merge.finish_report`): per-bin gains with building-level intervals, the gates' targets,
how often each gate fuses. One model and one training seed: the intervals cover buildings and groups, not
training seeds (``seeds = 1`` in the report). ``--quick`` runs the same on tiny datasets (32 px) in about a
minute: it checks the machinery, not the gates.

The committed run is ``docs/results/gates_covpr_indoor/`` (the shipped indoor backbone).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from covpr.config import GATED_METHODS  # noqa: E402

METHODS = ("single", "srf", *GATED_METHODS)


def dataset_args(size: int, quick: bool) -> dict[str, tuple[str, list[str]]]:
    """role -> (spec, --set overrides)."""
    cam = [f"camera.width={size}", f"camera.height={size}"]
    test_only = ["scenes.train=0", "scenes.val=0", "queries.train=0", "queries.val=0"]
    val_only = ["scenes.train=0", "scenes.test=0", "queries.train=0", "queries.test=0"]
    out = {"gibson_like": ("gibson_like", cam + test_only),
           "gibson_like_val": ("gibson_like", cam + val_only),
           "sweep": ("sweep", cam + ["database.spacing_m=1.5"]),
           "heading": ("heading", cam),
           "gibson_far": ("gibson_like", cam + ["name=gibson_far", "scenes.train=0", "scenes.test=0",
                                                "queries.train=0", "queries.test=0", "queries.distance_m=[0.5, 8.0]"])}
    if quick:
        small = ["database.spacing_m=2.5", "database.headings=2"]
        out = {"gibson_like": ("gibson_like", cam + test_only + small + ["scenes.test=5", "queries.test=25"]),
               "gibson_like_val": ("gibson_like", cam + val_only + small + ["scenes.val=2", "queries.val=30"]),
               "sweep": ("sweep", cam + small + ["scenes.test=5", "queries.test=30", "queries.distance_bins_m=[1, 3, 8]"]),
               "heading": ("heading", cam + small + ["scenes.test=5", "queries.test=24"]),
               "gibson_far": ("gibson_like", cam + small + [
                   "name=gibson_far", "scenes.train=0", "scenes.test=0", "scenes.val=2", "queries.train=0",
                   "queries.test=0", "queries.val=30", "queries.distance_m=[0.5, 8.0]"])}
    return out


def generate(root: Path, size: int, quick: bool, workers: int) -> dict[str, float]:
    times = {}
    for role, (spec, sets) in dataset_args(size, quick).items():
        out = root / role
        if (out / "manifest.json").is_file():
            continue
        cmd = [str(Path(sys.executable).parent / "covpr-sim"), "generate", str(REPO / "datasets" / f"{spec}.toml"),
               "--out", str(out), "--workers", str(workers), "--quiet"]
        cmd += ["--resume"] if out.exists() else []
        for s in sets:
            cmd += ["--set", s]
        t = time.perf_counter()
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        times[role] = time.perf_counter() - t
    return times


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--data", default=None, help="dataset folder (default OUT/data)")
    ap.add_argument("--size", type=int, default=128, help="image size of the datasets (the model's own)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--bootstrap", type=int, default=2000)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)

    import numpy as np

    from covpr.data.reader import open_split
    from covpr.evaluation.evaluate import evaluate_model
    from covpr.evaluation.gates import calibrate_model, describe
    from covpr.machine import machine_info
    from covpr.models.checkpoint import load_checkpoint, load_model_state
    from covpr.models.placenet import model_from_config
    from covpr.study.layout import FORMAT, VERSION
    from covpr.study.merge import finish_report
    from covpr.study.per_query import groups_of_split, hit_rows, sha256_file, write_jsonl_gz
    from covpr.study.preset import BenchPreset
    from covpr.study.stages import dataset_meta
    from covpr_sim.config_loader import to_mapping

    out = Path(a.out)
    data = Path(a.data) if a.data else out / "data"
    (out / "per_query").mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    gen_s = generate(data, 32 if a.quick else a.size, a.quick, a.workers)

    ck = load_checkpoint(a.checkpoint)
    summary_file = Path(a.checkpoint).resolve().parent.parent / "summary.json"  # RUN/checkpoints/best.pt
    summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
    cfg = ck.config
    model = model_from_config(cfg)
    load_model_state(model, ck)
    model.eval()
    e = cfg.eval
    t0 = time.perf_counter()
    cal = calibrate_model(model, [data / "gibson_like_val", data / "gibson_far"], "val", cfg.data.image_size,
                          e.batch_size, e.threshold_m, e.range_noise_m)
    print("gates:", describe(cal), flush=True)
    wall = {"calibrate_s": time.perf_counter() - t0}
    rows, values, datasets = [], [], {}
    for role in ("gibson_like", "sweep", "heading"):
        t0 = time.perf_counter()
        split = open_split(data / role, "test")
        res, _ = evaluate_model(model, split, METHODS, cfg.data.image_size, e.ks, e.threshold_m, e.batch_size,
                                e.reorder_depth, calibration=cal)
        ids = [q.query_id for q in split.queries]
        for m in METHODS:
            hits = np.array([r.hits for r in res.per_query if r.method == m], bool)
            rows += hit_rows(role, 0, "none", m, ids, hits, e.ks)
        values += [{"dataset": role, "seed": 0, "trained": "none", "group": r.query_id, "name": f"fused:{r.method}",
                    "value": r.fused} for r in res.per_query if r.fused is not None]
        write_jsonl_gz(out / "per_query" / f"groups_{role}.jsonl.gz", groups_of_split(split))
        datasets[role] = {**dataset_meta(split, e.threshold_m, test=True),
                          "groups_sha256": sha256_file(out / "per_query" / f"groups_{role}.jsonl.gz")}
        wall[f"eval_{role}_s"] = time.perf_counter() - t0
        print(f"{role}: " + ", ".join(f"{m} {r[e.ks[0]]:.3f}" for m, r in res.recall.items()), flush=True)
    rows.sort(key=lambda r: (r["dataset"], r["trained"], r["method"], r["group"]))
    values.sort(key=lambda r: (r["dataset"], r["trained"], r["name"], r["group"]))
    write_jsonl_gz(out / "per_query" / "hits_s0.jsonl.gz", rows)
    write_jsonl_gz(out / "per_query" / "values_s0.jsonl.gz", values)

    preset = to_mapping(BenchPreset(name="gates_eval"))
    preset["bench"]["bootstrap"] = a.bootstrap
    preset["endpoints"] = []
    m = cfg.model
    dim = m.num_clusters * (256 if m.layer == "layer3" else 512) if m.aggregator == "netvlad" else m.gem_dim
    meta = {"format": FORMAT, "version": VERSION, "preset": "gates_eval", "study_sha256": "0" * 64,
            "preset_resolved": preset, "seeds": [0], "methods": list(METHODS), "ks": list(e.ks),
            "threshold_m": e.threshold_m, "machine": machine_info(with_torch=True),
            "model": f"ResNet18 to {m.layer} + NetVLAD K={m.num_clusters}, {cfg.data.image_size} px, weights "
                     f"{m.weights} ({Path(a.checkpoint).as_posix()})",
            "regime": {"weights": m.weights, "image_size": cfg.data.image_size, "layer": m.layer,
                       "precision": cfg.train.precision},
            "training_schedule": {"single_epochs": cfg.train.epochs, "fine_tune_epochs": 0, "lr": cfg.train.lr},
            "descriptor_dim": dim, "gates": {"none_s0": cal.to_dict()},
            "datasets": datasets,
            "training": {"none_s0": {"label": "none", "seed": 0, "fusion": "none", "data": "(the checkpoint's)",
                                     "epochs": summary.get("epochs_run", ck.epoch),
                                     "best_val_recall@1": summary.get("best_val_recall@1"),
                                     "images_per_s": float("nan"), "recipe_sha256": "0" * 64, "wall_s": 0.0,
                                     "optimizer_steps": None, "stop_reason": summary.get("stopped")}},
            "stages": {k: {"wall_s": v, "skipped": False} for k, v in {**{f"generate_{r}_s": t for r, t in
                                                                          gen_s.items()}, **wall}.items()},
            "wall_time_s": float(sum(gen_s.values()) + sum(wall.values()))}
    (out / "runs" / "study_0.json").write_text(json.dumps(meta, indent=2) + "\n")
    doc = finish_report(out, [meta])
    for g, r in doc["gated"]["methods"].items():
        print(g, {k: v for k, v in r["targets"].items()}, flush=True)
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
