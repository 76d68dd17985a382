"""What caps the descriptors: one-factor ablations from random weights at equal CPU budgets.

Every arm trains a single-agent PlaceNet (ResNet18 to layer3 + NetVLAD K = 32 unless the arm says otherwise)
from random weights on ``datasets/pretrain_v2.toml`` with the real trainer (:class:`covpr.training.trainer.
Trainer`), one thread, and evaluates val recall@1/5/10 on the spec's 6 held-out buildings (600 groups) every
``--eval-every`` CPU seconds of training (validation's own CPU time is not counted), until ``--budget`` CPU
seconds. The base arm is the place-batched multi-similarity recipe (32 places x 4 real views, light
augmentation) at 64 px on the first 60 training buildings; each other arm changes one thing:

- ``triplet``: the project's NetVLAD protocol (cache, 10 hard negatives, margin 0.1; no augmentation);
- ``views2``: 2 views per place instead of 4; ``no_aug``: no light augmentation;
- ``bld20`` / ``bld180``: the first 20 / all 180 training buildings; ``px128``: 128 px; ``layer4``: ResNet18 to
  layer4 (512 channels, stride 32);
- ``upper``: the **upper bound**: trained on the *validation* buildings' own database views (places around
  database frames, never a validation query), so its val recall says how far the data itself lets a
  descriptor of this size go (``data``) and how far the base arm is from it (``descriptor``).

The ``ft_*`` arms ask the same question at the other end of the curve: what lifts the shipped model once its
training has flattened. Each starts from the committed ``covpr-indoor`` (its sha256 in the arm's JSON) with
the triplet protocol it was trained with (:data:`FINETUNE`: 64 px, 60 buildings, Adam at 3e-5, one cache
refresh from the starting model) and changes one thing: ``ft_light`` light augmentation of every training
image, ``ft_bld180`` all 180 training buildings, ``ft_px128`` 128 px. Run them into their own folder
(``--out docs/results/ablation_finetune --arms ft_base,ft_light,ft_bld180,ft_px128``).

Each arm runs in its own process (one thread pinned: the arms can run two at a time on 2 cores without
disturbing each other's count of CPU seconds) and writes ``OUT/<arm>.json``: the curve (training CPU s, wall s,
steps, val R@1/5/10) and, at its last point, R@1 with a 95% building-level bootstrap interval (6 buildings;
covpr.evaluation.stats) and the per-query hits broken down by condition (light changed, furniture moved,
occluder, ego facing a wall closer than 1 m). An arm whose JSON exists is skipped, so rerunning resumes.
``--report`` merges the arms into ``OUT/ablation.md`` and ``OUT/ablation.png``.

Usage::

    .venv/bin/python benchmarks/descriptor_ablation.py --data out/pretrain_v2 --out docs/results/ablation \\
        [--arms base,triplet,...] [--budget 420] [--eval-every 140] [--parallel 2] [--report]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BASE = {
    "model.layer": "layer3", "model.num_clusters": 32, "model.weights": "none",
    "data.image_size": 64, "data.pos_radius_m": 1.5, "data.neg_radius_m": 3.0, "data.train_scenes": 60,
    "train.recipe": "multisimilarity", "train.places_per_batch": 32, "train.views_per_place": 4,
    "train.augment": "light", "train.lr": 3e-4, "train.lr_step_epochs": 1000, "train.epochs": 1000,
    "train.num_threads": 1, "train.precision": "fp32", "train.kmeans_images": 400,
    "train.kmeans_features_per_image": 16, "train.seed": 0, "train.steps_per_epoch": 1_000_000,
    "eval.batch_size": 64,
}
"""The base arm's config (``covpr train --set`` keys)."""
FINETUNE = {
    "train.init_from": "covpr-indoor", "train.recipe": "triplet", "train.augment": "none", "train.lr": 3e-5,
    "train.batch_size": 8, "train.fill_steps": True, "train.num_negatives": 10, "train.neg_pool_size": 1000,
    "train.margin": 0.1, "train.cache_refresh_queries": 1_000_000, "train.max_queries_per_epoch": 1_000_000,
}
"""The ``ft_*`` arms' changes to :data:`BASE`: the shipped model and the protocol it was trained with."""


@dataclass(frozen=True)
class Arm:
    """One ablation arm: ``changes`` to :data:`BASE`, and whether it is the upper bound (trained on the
    validation buildings' database)."""

    name: str
    what: str
    changes: dict = field(default_factory=dict)
    upper: bool = False
    finetune: bool = False

    @property
    def config(self) -> dict:
        return {**BASE, **(FINETUNE if self.finetune else {}), **self.changes}


ARMS = (
    Arm("base", "multi-similarity, 32 places x 4 views, light augmentation, 64 px, 60 buildings, layer3"),
    Arm("triplet", "recipe: the NetVLAD triplet protocol (cache, hard negatives; no augmentation)",
        {"train.recipe": "triplet", "train.augment": "none", "train.batch_size": 8, "train.fill_steps": True,
         "train.num_negatives": 10, "train.neg_pool_size": 1000, "train.margin": 0.1,
         "train.cache_refresh_queries": 1_000_000, "train.max_queries_per_epoch": 1_000_000}),
    Arm("views2", "views per place: 2 (the anchor and one database view)", {"train.views_per_place": 2,
                                                                              "train.places_per_batch": 64}),
    Arm("no_aug", "augmentation: none", {"train.augment": "none"}),
    Arm("bld20", "buildings: the first 20", {"data.train_scenes": 20}),
    Arm("bld180", "buildings: all 180", {"data.train_scenes": 0}),
    Arm("px128", "resolution: 128 px", {"data.image_size": 128}),
    Arm("layer4", "backbone depth: to layer4 (512 channels)", {"model.layer": "layer4"}),
    Arm("same_bld", "multi-similarity with hard in-batch negatives: 4 buildings x 8 places per batch",
        {"train.places_per_scene": 8}),
    Arm("lr1e-4", "learning rate: 1e-4 (Adam)", {"train.lr": 1e-4}),
    Arm("lr1e-3", "learning rate: 1e-3 (Adam)", {"train.lr": 1e-3}),
    Arm("upper", "upper bound: trained on the val buildings' own database views (never their queries)",
        {"train.place_anchors": "database", "data.pos_radius_m": 1.51}, upper=True),
    Arm("upper_no_aug", "upper bound without light augmentation", {"train.place_anchors": "database",
                                                                   "data.pos_radius_m": 1.51, "train.augment": "none"},
        upper=True),
    Arm("ft_base", "from covpr-indoor: the triplet protocol at lr 3e-5 (the plain continuation)", finetune=True),
    Arm("ft_light", "from covpr-indoor: light augmentation of every training image", {"train.augment": "light"},
        finetune=True),
    Arm("ft_bld180", "from covpr-indoor: all 180 training buildings", {"data.train_scenes": 0}, finetune=True),
    Arm("ft_px128", "from covpr-indoor: 128 px", {"data.image_size": 128}, finetune=True),
)
ARM_BY_NAME = {a.name: a for a in ARMS}


def _config(arm: Arm):
    from covpr.config import load_config

    sets = arm.config
    return load_config("smoke", [f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in sets.items()])


def _conditions(split, wall_m: float = 1.0) -> dict[str, np.ndarray]:
    """(Q,) bool masks of the val groups' conditions (from the groups' records)."""
    cond = [q.condition or {} for q in split.queries]
    light = np.array([bool(c.get("light_changed", False)) for c in cond])
    moved = np.array([bool(c.get("moved", False)) for c in cond])
    occl = np.array([bool(c.get("occluder", False)) for c in cond])
    depth = np.array([float(c.get("ego_view_depth_m", np.inf)) for c in cond])
    return {"light changed": light, "furniture moved": moved, "occluder": occl,
            f"ego faces a wall (median depth < {wall_m:g} m)": depth < wall_m,
            "none of these": ~(light | moved | occl | (depth < wall_m))}


def run_arm(arm: Arm, data: Path, out: Path, budget_s: float, every_s: float) -> dict:
    """Train one arm to ``budget_s`` CPU seconds, evaluating every ``every_s``; returns its record."""
    from covpr.data.reader import open_split
    from covpr.evaluation.stats import Resample, recall_estimate
    from covpr.training.trainer import Trainer

    cfg = _config(arm)

    class ArmTrainer(Trainer):
        def select_splits(self):
            if arm.upper:
                val = open_split(self.root, "val")
                return val, val
            return super().select_splits()

        def validate(self):
            t0 = time.process_time()
            try:
                return super().validate()
            finally:
                self.val_cpu += time.process_time() - t0

    ArmTrainer.val_cpu = 0.0
    run_dir = out / "runs" / arm.name
    if run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    tr = ArmTrainer(cfg, data, run_dir, progress=False)
    setup_cpu = time.process_time() - cpu0
    curve, steps = [], 0
    t = cfg.train
    order, pos = None, 0

    def train_cpu() -> float:
        return time.process_time() - cpu0 - setup_cpu - tr.val_cpu

    def point() -> dict:
        r1 = tr.validate()
        rec = tr.last_val.recall["single"]
        return {"train_cpu_s": train_cpu(), "wall_s": time.perf_counter() - wall0, "steps": steps,
                "val_recall@1": r1, "val_recall@5": rec[5], "val_recall@10": rec[10]}

    curve.append(point())
    print(f"[{arm.name}] {curve[-1]}", flush=True)
    next_eval = every_s
    db_cache = q_cache = None
    while train_cpu() < budget_s:
        if t.recipe == "multisimilarity":
            if order is None or pos >= len(order) - 1:
                order, pos = tr.rng.permutation(len(tr.places)), 0
            pos, _ = tr.places_step(order, pos)
        else:
            if order is None or pos >= len(order):
                order, pos = tr.rng.permutation(len(tr.targets)), 0
                db_cache, q_cache = tr.refresh_cache()  # the protocol's cache refresh, once per pass
            n, _ = tr.filled_step(order[pos:], db_cache, q_cache)
            pos += n
        steps += 1
        if train_cpu() >= next_eval:
            curve.append(point())
            print(f"[{arm.name}] {curve[-1]}", flush=True)
            next_eval += every_s
    if curve[-1]["steps"] != steps:
        curve.append(point())
    res = tr.last_val
    hits = np.array([[r.hits[0] for r in res.per_query if r.method == "single"]], float)  # (1, Q)
    scenes = [r.scene_id for r in res.per_query if r.method == "single"]
    rs = Resample.draw(1, scenes, rng=0)
    est = recall_estimate(hits, rs)
    breakdown = {}
    for name, mask in _conditions(tr.val_split).items():
        if mask.sum():
            e = recall_estimate(hits, rs, mask)
            breakdown[name] = {"groups": int(mask.sum()), "recall@1": e.value, "ci95": list(e.ci95)}
    from covpr.machine import machine_info

    init = None
    if arm.finetune:
        from covpr.models.backbone import INDOOR_SHA256

        init = {"checkpoint": "covpr-indoor", "sha256": INDOOR_SHA256}
    return {"arm": arm.name, "what": arm.what, "config": arm.config, "init_from": init,
            "buildings": len(tr.train_split.scene_ids), "upper_bound": arm.upper,
            "train_images": int(len(tr.images.database) + len(tr.images.agents)),
            "places": len(tr.places) if tr.places is not None else None, "setup_cpu_s": setup_cpu,
            "val_groups": len(scenes), "val_buildings": len(set(scenes)), "curve": curve,
            "hits@1": [int(h) for h in hits[0]], "scenes": scenes,
            "final": {"recall@1": est.value, "ci95": list(est.ci95), "buildings": est.buildings}, "by_condition": breakdown,
            "machine": machine_info(with_torch=True), "load_average_end": list(os.getloadavg())}


def paired_lines(recs: list[dict], data: Path) -> list[str]:
    """Each arm minus the first arm (``base`` or ``ft_base``) on the same val groups, overall and by condition:
    the paired gain with its 95% building-level interval and sign-flip p (covpr.evaluation.stats)."""
    from covpr.data.reader import open_split
    from covpr.evaluation.stats import Resample, format_p, gain_estimate

    if len(recs) < 2 or not (data / "manifest.json").is_file():
        return []
    ref = recs[0]
    masks = _conditions(open_split(data, "val"))
    conds = {"all": None, "light changed": masks["light changed"], "light unchanged": ~masks["light changed"],
             **{k: v for k, v in masks.items() if k != "light changed"}}
    rs = Resample.draw(1, ref["scenes"], rng=0)
    lines = ["", f"Paired against `{ref['arm']}` on the same val groups (gain, 95% building-level interval, "
             "sign-flip p; decided when both agree):", "",
             "| arm | condition | groups | gain in R@1 | p |", "|---|---|---|---|---|"]
    base = np.array([ref["hits@1"]], float)
    for r in recs[1:]:
        if r["scenes"] != ref["scenes"]:
            continue
        hits = np.array([r["hits@1"]], float)
        for name, mask in conds.items():
            if mask is not None and not mask.sum():
                continue
            e = gain_estimate(hits, base, rs, mask)
            lines.append(f"| `{r['arm']}` | {name} | {len(base[0]) if mask is None else int(mask.sum())} | "
                         f"{e.value:+.3f} [{e.ci95[0]:+.3f}, {e.ci95[1]:+.3f}] | {format_p(e.p_value)} |")
    return lines


def report(out: Path, data: Path | None = None) -> str:
    """ablation.md (table, condition breakdown, paired differences against the first arm when ``data`` is
    given) and ablation.png (curves) from the arms' JSON."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [json.loads((out / f"{a.name}.json").read_text()) for a in ARMS if (out / f"{a.name}.json").is_file()]
    lines = ["| arm | what changes | val R@1 at the budget [95% CI] | best val R@1 on the curve | CPU s | steps |",
             "|---|---|---|---|---|---|"]
    for r in recs:
        c, f = r["curve"], r["final"]
        best = max(p["val_recall@1"] for p in c)
        lines.append(f"| `{r['arm']}` | {r['what']} | {f['recall@1']:.3f} [{f['ci95'][0]:.2f}, {f['ci95'][1]:.2f}] "
                     f"| {best:.3f} | {c[-1]['train_cpu_s']:.0f} | {c[-1]['steps']} |")
    conds = sorted({k for r in recs for k in r["by_condition"]})
    lines += ["", "Val R@1 at the budget by condition (groups; 95% building-level interval):", "",
              "| arm | condition | groups | R@1 [95% CI] |", "|---|---|---|---|"]
    for r in recs:
        for k in conds:
            b = r["by_condition"].get(k)
            if b:
                lines.append(f"| `{r['arm']}` | {k} | {b['groups']} | {b['recall@1']:.3f} "
                             f"[{b['ci95'][0]:.2f}, {b['ci95'][1]:.2f}] |")
    if data is not None:
        lines += paired_lines(recs, data)
    text = "\n".join(lines) + "\n"
    (out / "ablation.md").write_text(text)
    fig, ax = plt.subplots(figsize=(8, 5))
    colours = plt.get_cmap("tab20").colors  # one colour per arm (more arms than the default cycle's ten)
    for i, r in enumerate(recs):
        c = r["curve"]
        ax.plot([p["train_cpu_s"] for p in c], [p["val_recall@1"] for p in c], marker="os^Dv"[i % 5],
                color=colours[(2 * i) % 20 if i < 10 else (2 * i + 1) % 20], label=r["arm"])
    ax.set_xlabel("training CPU seconds (one thread)")
    ax.set_ylabel("val R@1 (600 groups, 6 buildings)")
    ax.set_title("Descriptor ablation from covpr-indoor (fine-tuning)" if recs and all(r.get("init_from") for r in recs)
                 else "Descriptor ablation from random weights")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "ablation.png", dpi=110)
    plt.close(fig)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / "out" / "pretrain_v2"))
    ap.add_argument("--out", default=str(REPO / "docs" / "results" / "ablation"))
    ap.add_argument("--arms", default=",".join(a.name for a in ARMS))
    ap.add_argument("--budget", type=float, default=420.0, help="training CPU seconds per arm")
    ap.add_argument("--eval-every", type=float, default=140.0, help="CPU seconds between validations")
    ap.add_argument("--parallel", type=int, default=2, help="arms at once (one thread each)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: run this arm in this process
    ap.add_argument("--report", action="store_true", help="only merge the arms' JSON into ablation.md/png")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.report:
        print(report(out, Path(a.data)))
        return 0
    if a.one:
        rec = run_arm(ARM_BY_NAME[a.one], Path(a.data), out, a.budget, a.eval_every)
        tmp = out / f".{a.one}.json.tmp"
        tmp.write_text(json.dumps(rec, indent=1) + "\n")
        tmp.replace(out / f"{a.one}.json")
        return 0
    names = [n for n in a.arms.split(",") if n]
    unknown = [n for n in names if n not in ARM_BY_NAME]
    if unknown:
        print(f"error: --arms: unknown arm {unknown[0]!r}; expected some of {', '.join(ARM_BY_NAME)}", file=sys.stderr)
        return 2
    todo = [n for n in names if not (out / f"{n}.json").is_file()]
    running: list[subprocess.Popen] = []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    while todo or running:
        while todo and len(running) < a.parallel:
            n = todo.pop(0)
            log = open(out / f"{n}.log", "w")
            running.append(subprocess.Popen([sys.executable, __file__, "--one", n, "--data", a.data, "--out", str(out),
                                             "--budget", str(a.budget), "--eval-every", str(a.eval_every)],
                                            stdout=log, stderr=subprocess.STDOUT, env=env))
        time.sleep(2)
        running = [p for p in running if p.poll() is None]
    print(report(out, Path(a.data)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
