"""The shipped model against its targets: single-agent R@1 on a test split, overall and by condition.

    python benchmarks/indoor_targets.py --data out/gibson_like_128 [--checkpoint covpr-indoor] [--json PATH]

Evaluates the checkpoint as it is (no training) with ``single`` on the test split (``covpr eval``'s code,
:func:`covpr.evaluation.evaluate.evaluate_checkpoint` without the files), and reports R@1/5/10 with 95%
building-level bootstrap intervals (:mod:`covpr.evaluation.stats`), overall and where the light changed
between database and query, where furniture moved, where an occluder stood in front of the ego, and where the
ego faced a surface closer than 1 m (median depth), against the targets of the descriptors issue: R@1 >= 0.85
overall and >= 0.75 where the light changed (moonshots 0.90 and 0.85). A target is "met" only when the
interval's lower end clears it, "missed" when its upper end is below it, else "not decided at this size".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TARGETS = {"all": (0.85, 0.90), "light changed": (0.75, 0.85)}
"""Condition -> (target, moonshot) single-agent R@1."""


def verdict(ci: tuple[float, float], target: float) -> str:
    if ci[0] >= target:
        return "met"
    if ci[1] < target:
        return "missed"
    return "not decided at this size"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default="covpr-indoor")
    ap.add_argument("--split", default="test")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from covpr.data.reader import open_split
    from covpr.evaluation.evaluate import evaluate_model
    from covpr.evaluation.stats import Resample, recall_estimate
    from covpr.machine import machine_info
    from covpr.models.checkpoint import load_checkpoint, load_model_state
    from covpr.models.placenet import model_from_config

    ck = load_checkpoint(a.checkpoint)
    model = model_from_config(ck.config)
    load_model_state(model, ck)
    split = open_split(a.data, a.split)
    res, _ = evaluate_model(model, split, ["single"], ck.config.data.image_size, (1, 5, 10), 1.5, 64)
    rows = {r.query_id: r for r in res.per_query if r.method == "single"}
    groups = list(split.queries)
    hits = np.array([[rows[q.query_id].hits[i] for q in groups] for i in range(3)], float)  # (3 K, Q)
    rs = Resample.draw(1, [q.scene_id for q in groups], rng=0)
    cond = [q.condition or {} for q in groups]
    masks = {"all": np.ones(len(groups), bool),
             "light changed": np.array([bool(c.get("light_changed")) for c in cond]),
             "light unchanged": np.array([not c.get("light_changed") for c in cond]),
             "furniture moved": np.array([bool(c.get("moved")) for c in cond]),
             "occluder": np.array([bool(c.get("occluder")) for c in cond]),
             "ego faces a surface < 1 m": np.array([float(c.get("ego_view_depth_m", np.inf)) < 1.0 for c in cond])}
    out = {"checkpoint": str(ck.path), "epoch": ck.epoch, "data": str(a.data), "split": a.split,
           "image_size": ck.config.data.image_size, "machine": machine_info(with_torch=True), "rows": []}
    print("| condition | groups | buildings | R@1 [95% CI] | R@5 | R@10 | target | verdict |")
    print("|---|---|---|---|---|---|---|---|")
    for name, m in masks.items():
        if not m.any():
            continue
        est = [recall_estimate(hits[i:i + 1], rs, m) for i in range(3)]
        tgt = TARGETS.get(name)
        v = verdict(est[0].ci95, tgt[0]) if tgt else "-"
        row = {"condition": name, "groups": int(m.sum()), "buildings": est[0].buildings,
               **{f"recall@{k}": {"mean": e.value, "ci95": list(e.ci95)} for k, e in zip((1, 5, 10), est, strict=True)},
               "target": tgt[0] if tgt else None, "moonshot": tgt[1] if tgt else None, "verdict": v}
        out["rows"].append(row)
        print(f"| {name} | {row['groups']} | {row['buildings']} | {est[0].value:.3f} [{est[0].ci95[0]:.2f}, "
              f"{est[0].ci95[1]:.2f}] | {est[1].value:.3f} | {est[2].value:.3f} | {tgt[0] if tgt else '-'} | {v} |")
    print(f"\n{out['machine']}; checkpoint {a.checkpoint} (epoch {ck.epoch}), {ck.config.data.image_size} px")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
