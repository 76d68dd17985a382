"""Train and ship covpr-indoor v2, the whole indoor model (backbone + NetVLAD head), resumable at every step:

    python scripts/pretrain_indoor.py [--data out/pretrain_v2] [--run out/pretrain_v2_run] [--workers 2]

1. generate ``datasets/pretrain_v2.toml`` into ``--data`` (resumes an interrupted generation);
2. train ``covpr/configs/pretrain_v2.toml`` on it into ``--run``: resumes from the run's ``last.pt``; a new run
   (a new session, whose ``out/`` is empty) starts a new *segment* from the committed model
   (``train.init_from = covpr-indoor``) unless ``--from-scratch``; stops on the config's plateau rule;
3. export ``best.pt`` in fp16 to ``covpr/weights/covpr_indoor.pt`` (a covpr checkpoint without training
   state: ``covpr eval --checkpoint covpr-indoor`` reads it), set its sha256 in ``covpr/models/backbone.py``
   (``INDOOR_SHA256``) and record the segment in ``docs/results/covpr_indoor/training.json``: its val curve
   (loss, val R@1/5/10 and wall seconds per epoch), CPU seconds, machine, and whether it stopped on the
   plateau. The card's JSON keeps every segment, so the model's whole history accumulates across sessions.

``--export-now`` exports the run's best checkpoint as it stands (a run stopped by a session's time budget:
the segment's ``stopped`` is then null) and is safe to run while the training goes on (it reads ``best.pt``,
which the trainer replaces atomically). The export only writes files; committing them is the caller's job.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SPEC = REPO / "datasets" / "pretrain_v2.toml"
CONFIG = REPO / "covpr" / "configs" / "pretrain_v2.toml"
CARD_JSON = REPO / "docs" / "results" / "covpr_indoor" / "training.json"
BACKBONE_PY = REPO / "covpr" / "models" / "backbone.py"


def _run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    if subprocess.run(cmd, cwd=REPO).returncode != 0:
        raise SystemExit(f"error: {' '.join(cmd[:2])} failed")


def run_id(run: Path) -> str:
    """A run's identity across its resumes (a resume rewrites config.toml and trims the log after the last
    finished epoch, never its head): the sha256 of the log's first three records, its start, its
    initialisation (k-means or init_from) and its first step's numbers."""
    head = "\n".join((run / "log.jsonl").read_text().split("\n")[:3])
    return hashlib.sha256(head.encode()).hexdigest()[:12]


def _segment(run: Path) -> dict:
    """The run folder as one segment of the card: its per-epoch curve, CPU seconds, init and stop reason."""
    from covpr.training.trainer import read_log

    summary = json.loads((run / "summary.json").read_text())
    log = [r for r, _ in read_log(run / "log.jsonl")]
    timing = {r["epoch"]: r for r in log if r.get("event") == "epoch"}
    steps = epoch_steps(log)
    start = next((r for r in log if r.get("event") == "start"), {})
    init = next((r.get("checkpoint") for r in log if r.get("event") == "init_from"), None)
    epochs = [{"epoch": e["epoch"], "loss": e["loss"], **{k: e.get(k) for k in ("val_recall@1", "val_recall@5",
                                                                               "val_recall@10")},
               **{k: timing.get(e["epoch"], {}).get(v) for k, v in (("wall_s", "seconds"), ("cpu_s", "cpu_seconds"),
                                                                     ("images", "images"))},
               "steps": steps.get(e["epoch"], 0)}
              for e in summary["epochs"]]
    started = time.strftime("%Y-%m-%d", time.gmtime((run / "config.toml").stat().st_mtime))
    import tomllib

    train = tomllib.loads((run / "config.toml").read_text()).get("train", {})
    return {"run_id": run_id(run),
            "started": started, "init_from": init, "precision": start.get("precision"),
            "lr": train.get("lr"), "augment": train.get("augment", "none"),
            "threads": start.get("threads"),
            "train_cpu_s": sum(timing.get(e["epoch"], {}).get("cpu_seconds") or 0.0 for e in summary["epochs"]),
            "epochs_run": summary["epochs_run"], "best_epoch": summary["best_epoch"],
            "best_val_recall@1": summary["best_val_recall@1"], "stopped": summary["stopped"], "epochs": epochs}


def epoch_steps(log: list[dict]) -> dict[int, int]:
    """Optimizer steps of each epoch of a run, counted from its log records (a resumed run's log keeps them)."""
    out: dict[int, int] = {}
    for r in log:
        if r.get("event") == "step":
            out[r["epoch"]] = out.get(r["epoch"], 0) + 1
    return out


def lineage_steps(card: dict) -> int | None:
    """Optimizer steps that made the shipped model: its segment's steps up to the shipped epoch, plus those
    of the model each segment started from (the shipped model of its day: the first segment before it with
    the best val R@1, as the export guard keeps). None when a segment of the chain has no step counts."""
    segs, shipped = card.get("segments", []), card.get("shipped")
    i = next((j for j, s in enumerate(segs) if shipped and s.get("run_id") == shipped["run_id"]), None)
    total, last = 0, None if shipped is None else shipped["epoch"]
    while i is not None:
        seg = segs[i]
        steps = [e.get("steps") for e in seg["epochs"] if e["epoch"] <= last]
        if any(n is None for n in steps):
            return None
        total += sum(steps)
        if seg.get("init_from") is None:  # from random weights: the chain's start
            return total
        if i == 0:  # started from a model the card does not hold
            return None
        i = max(range(i), key=lambda j: segs[j]["best_val_recall@1"])
        last = segs[i]["best_epoch"]
    return None


def recount(runs: list[Path]) -> None:
    """Fill the per-epoch step counts of the card's segments from their run folders (matched by run id)."""
    from covpr.training.trainer import read_log

    card = json.loads(CARD_JSON.read_text())
    by_id = {run_id(r): epoch_steps([rec for rec, _ in read_log(r / "log.jsonl")]) for r in runs}
    for seg in card["segments"]:
        for e in seg["epochs"] if seg["run_id"] in by_id else ():
            e["steps"] = by_id[seg["run_id"]].get(e["epoch"], 0)
    _write_card(card)
    print(f"covpr-indoor: {lineage_steps(card)} optimizer steps made the shipped model")


CARD_MD = REPO / "docs" / "covpr_indoor.md"
BEGIN, END = "<!-- card:begin (generated by scripts/pretrain_indoor.py) -->", "<!-- card:end -->"


def card_block(card: dict) -> str:
    """The model card's generated part: every segment's val curve and the shipped checkpoint's interval."""
    lines = [BEGIN, "", f"File `{card['file']}`, {card['bytes']:,} bytes, sha256 `{card['sha256']}`; "
             f"{card['layer']} + NetVLAD K = {card['num_clusters']}, {card['image_size']} px, recipe "
             f"`{card['recipe']}`; {card['total_train_cpu_s'] / 3600:.2f} CPU hours of training in "
             f"{len(card['segments'])} segment(s){_shipped_line(card)}.", ""]
    for i, seg in enumerate(card["segments"], 1):
        v = seg["val"]
        r1 = v["recall@1"]
        lines += [f"Segment {i} (started {seg['started']}, from "
                  f"{ {None: 'random weights', 'covpr-indoor': 'the committed model'}.get(seg['init_from'], seg['init_from'])}, "
                  f"{_recipe(seg)}{seg['precision']}, {seg['threads']} thread(s), {seg['machine']}): "
                  f"{seg['epochs_run']} epochs, {seg['train_cpu_s'] / 3600:.2f} CPU hours, stopped: "
                  f"{seg['stopped'] or 'not yet (the session ended first; the next segment goes on)'}; best epoch "
                  f"{seg['best_epoch']}: val R@1 {r1['mean']:.3f} [{r1['ci95'][0]:.2f}, {r1['ci95'][1]:.2f}] "
                  f"({v['groups']} groups, {v['buildings']} buildings, building-level bootstrap).", "",
                  "| epoch | train loss | val R@1 | val R@5 | val R@10 | wall s | CPU s |", "|---|---|---|---|---|---|---|"]
        for e in seg["epochs"]:
            def f(x, d=3):
                return "-" if x is None else f"{x:.{d}f}"
            lines.append(f"| {e['epoch']} | {f(e['loss'], 4)} | {f(e['val_recall@1'])} | {f(e['val_recall@5'])} | "
                         f"{f(e['val_recall@10'])} | {f(e.get('wall_s'), 0)} | {f(e.get('cpu_s'), 0)} |")
        lines.append("")
    return "\n".join([*lines, END])


def _recipe(seg: dict) -> str:
    """"Adam 3e-05, light augmentation, " (segments recorded before these fields: nothing)."""
    if seg.get("lr") is None:
        return ""
    aug = seg.get("augment", "none")
    return f"Adam {seg['lr']:g}, {'no' if aug == 'none' else aug} augmentation, "


def _shipped_line(card: dict) -> str:
    """"; the file is segment N's epoch E" (the model a later, unimproved segment left in place)."""
    s = card.get("shipped")
    ids = [seg.get("run_id") for seg in card.get("segments", [])]
    if not s or s["run_id"] not in ids:
        return ""
    steps = f", {s['optimizer_steps']:,} optimizer steps from random weights" if s.get("optimizer_steps") else ""
    return f"; the file is segment {ids.index(s['run_id']) + 1}'s epoch {s['epoch']}{steps}"


def write_card_block(card: dict) -> None:
    """Replace the generated part of docs/covpr_indoor.md (between its markers) from the card's JSON."""
    text = CARD_MD.read_text()
    a, b = text.index(BEGIN), text.index(END) + len(END)
    CARD_MD.write_text(text[:a] + card_block(card) + text[b:])


def export(run: Path, data: Path) -> str:
    """best.pt in fp16 -> the shipped file, its sha256 into backbone.py, the segment into the card's JSON.

    The file is replaced only when the run's best val R@1 beats the shipped model's (or the run is the one
    that shipped it): a segment that never improves on the model it started from is recorded in the card,
    and the shipped model stays."""
    import torch

    from covpr.machine import machine_info
    from covpr.models.backbone import INDOOR_FILE

    card = json.loads(CARD_JSON.read_text()) if CARD_JSON.is_file() else {}
    seg = {**_segment(run), "machine": machine_info(with_torch=True), "val": _val_interval(run, data)}
    segments = [s for s in card.get("segments", []) if s.get("run_id") != seg["run_id"]] + [seg]
    total_cpu = sum(s.get("train_cpu_s") or 0 for s in segments)
    shipped = card.get("shipped")
    if shipped is not None and seg["run_id"] != shipped["run_id"] and \
            not seg["best_val_recall@1"] > shipped["val_recall@1"]:
        _write_card({**card, "segments": segments, "total_train_cpu_s": total_cpu})
        print(f"kept the shipped model: this run's best val R@1 {seg['best_val_recall@1']:.3f} does not beat "
              f"{shipped['val_recall@1']:.3f} (segment {shipped['run_id']}, epoch {shipped['epoch']})")
        return str(card["sha256"])
    raw = torch.load(run / "checkpoints" / "best.pt", map_location="cpu", weights_only=True)
    raw.pop("train_state", None)
    raw["model"] = {k: v.half() if v.is_floating_point() else v for k, v in raw["model"].items()}
    buf = io.BytesIO()
    torch.save(raw, buf)
    Path(INDOOR_FILE).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(INDOOR_FILE + ".tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, INDOOR_FILE)
    digest = hashlib.sha256(Path(INDOOR_FILE).read_bytes()).hexdigest()
    text = BACKBONE_PY.read_text()
    text = re.sub(r'^INDOOR_SHA256: str \| None = .*$', f'INDOOR_SHA256: str | None = "{digest}"', text, count=1,
                  flags=re.M)
    BACKBONE_PY.write_text(text)
    manifest = json.loads((data / "manifest.json").read_text())
    cfg = raw["config"]
    card = {"model": "covpr-indoor v2", "file": os.path.relpath(INDOOR_FILE, REPO), "sha256": digest,
            "bytes": Path(INDOOR_FILE).stat().st_size, "spec": SPEC.name, "config": CONFIG.name,
            "layer": cfg["model"]["layer"], "num_clusters": cfg["model"]["num_clusters"],
            "image_size": cfg["data"]["image_size"], "recipe": cfg["train"].get("recipe", "triplet"),
            "dataset_counts": manifest["counts"], "total_train_cpu_s": total_cpu,
            "shipped": {"run_id": seg["run_id"], "epoch": seg["best_epoch"], "val_recall@1": seg["best_val_recall@1"]},
            "segments": segments}
    _write_card(card)
    return digest


def _write_card(card: dict) -> None:
    if card.get("shipped"):
        card = {**card, "shipped": {**card["shipped"], "optimizer_steps": lineage_steps(card)}}
    CARD_JSON.parent.mkdir(parents=True, exist_ok=True)
    tmp = CARD_JSON.with_name(CARD_JSON.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=1) + "\n")
    os.replace(tmp, CARD_JSON)
    write_card_block(card)


def _val_interval(run: Path, data: Path) -> dict:
    """best.pt on the val split: recall@1/5/10 with their 95% building-level intervals (6 buildings)."""
    import numpy as np

    from covpr.data.reader import open_split
    from covpr.evaluation.evaluate import evaluate_model
    from covpr.evaluation.stats import Resample, recall_estimate
    from covpr.models.checkpoint import load_checkpoint, load_model_state
    from covpr.models.placenet import model_from_config

    ck = load_checkpoint(run / "checkpoints" / "best.pt")
    model = model_from_config(ck.config)
    load_model_state(model, ck)
    split = open_split(data, "val")
    res, _ = evaluate_model(model, split, ["single"], ck.config.data.image_size, (1, 5, 10), 1.5, 64)
    rows = [r for r in res.per_query if r.method == "single"]
    rs = Resample.draw(1, [r.scene_id for r in rows], rng=0)
    out = {"groups": len(rows), "buildings": len({r.scene_id for r in rows}), "epoch": ck.epoch}
    for i, k in enumerate(res.ks):
        e = recall_estimate(np.array([[r.hits[i] for r in rows]], float), rs)
        out[f"recall@{k}"] = {"mean": e.value, "ci95": list(e.ci95)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / "out" / "pretrain_v2"))
    ap.add_argument("--run", default=str(REPO / "out" / "pretrain_v2_run"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="training overrides (covpr train --set)")
    ap.add_argument("--from-scratch", action="store_true", help="a new run starts from random weights, not "
                    "from the committed model")
    ap.add_argument("--export-now", action="store_true", help="export the run's best checkpoint as it stands")
    ap.add_argument("--recount", nargs="+", metavar="RUN", help="fill the card's per-epoch step counts from "
                    "these run folders (nothing is trained or exported)")
    a = ap.parse_args(argv)
    data, run = Path(a.data), Path(a.run)
    if a.recount:
        recount([Path(r) for r in a.recount])
        return 0
    if a.export_now:
        print(f"covpr-indoor: {export(run, data)}")
        return 0
    bin_ = Path(sys.executable).parent
    if not (data / "manifest.json").is_file():
        _run([str(bin_ / "covpr-sim"), "generate", str(SPEC), "--out", str(data), "--workers", str(a.workers)]
             + (["--resume"] if data.exists() else []))
    summary = run / "summary.json"
    done = summary.is_file() and json.loads(summary.read_text()).get("stopped") in ("plateau", "max_epochs")
    if not done:
        resume = (run / "checkpoints" / "last.pt").is_file()
        sets = list(a.set)
        if not resume and not a.from_scratch:
            from covpr.models.backbone import INDOOR_FILE, INDOOR_SHA256

            if INDOOR_SHA256 is not None and Path(INDOOR_FILE).is_file():
                sets.append("train.init_from=covpr-indoor")  # a new segment goes on from the committed model
        # a resumed run trains on its own config.toml, which holds the overrides it started with (init_from
        # included); any --set given again must agree with it, or covpr train refuses
        config = run / "config.toml" if resume else CONFIG
        cmd = [str(bin_ / "covpr"), "train", str(config), "--data", str(data), "--out", str(run), "--no-progress"]
        cmd += (["--resume"] if resume else []) + [x for s in sets for x in ("--set", s)]
        _run(cmd)
    print(f"covpr-indoor: {export(run, data)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
