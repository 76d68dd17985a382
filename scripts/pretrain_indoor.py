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


def _segment(run: Path) -> dict:
    """The run folder as one segment of the card: its per-epoch curve, CPU seconds, init and stop reason."""
    from covpr.training.trainer import read_log

    summary = json.loads((run / "summary.json").read_text())
    log = [r for r, _ in read_log(run / "log.jsonl")]
    timing = {r["epoch"]: r for r in log if r.get("event") == "epoch"}
    start = next((r for r in log if r.get("event") == "start"), {})
    init = next((r.get("checkpoint") for r in log if r.get("event") == "init_from"), None)
    epochs = [{"epoch": e["epoch"], "loss": e["loss"], **{k: e.get(k) for k in ("val_recall@1", "val_recall@5",
                                                                               "val_recall@10")},
               **{k: timing.get(e["epoch"], {}).get(v) for k, v in (("wall_s", "seconds"), ("cpu_s", "cpu_seconds"),
                                                                     ("images", "images"))}}
              for e in summary["epochs"]]
    started = time.strftime("%Y-%m-%d", time.gmtime((run / "config.toml").stat().st_mtime))
    return {"run_id": hashlib.sha256((run / "log.jsonl").read_text().split("\n", 1)[0].encode()
                                     + str((run / "config.toml").stat().st_mtime_ns).encode()).hexdigest()[:12],
            "started": started, "init_from": init, "precision": start.get("precision"),
            "threads": start.get("threads"),
            "train_cpu_s": sum(timing.get(e["epoch"], {}).get("cpu_seconds") or 0.0 for e in summary["epochs"]),
            "epochs_run": summary["epochs_run"], "best_epoch": summary["best_epoch"],
            "best_val_recall@1": summary["best_val_recall@1"], "stopped": summary["stopped"], "epochs": epochs}


def export(run: Path, data: Path) -> str:
    """best.pt in fp16 -> the shipped file, its sha256 into backbone.py, the segment into the card's JSON."""
    import torch

    from covpr.machine import machine_info
    from covpr.models.backbone import INDOOR_FILE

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
    seg = {**_segment(run), "machine": machine_info(with_torch=True), "val": _val_interval(run, data)}
    card = json.loads(CARD_JSON.read_text()) if CARD_JSON.is_file() else {}
    segments = [s for s in card.get("segments", []) if s.get("run_id") != seg["run_id"]] + [seg]
    manifest = json.loads((data / "manifest.json").read_text())
    cfg = raw["config"]
    card = {"model": "covpr-indoor v2", "file": os.path.relpath(INDOOR_FILE, REPO), "sha256": digest,
            "bytes": Path(INDOOR_FILE).stat().st_size, "spec": SPEC.name, "config": CONFIG.name,
            "layer": cfg["model"]["layer"], "num_clusters": cfg["model"]["num_clusters"],
            "image_size": cfg["data"]["image_size"], "recipe": cfg["train"].get("recipe", "triplet"),
            "dataset_counts": manifest["counts"], "total_train_cpu_s": sum(s.get("train_cpu_s") or 0 for s in segments),
            "segments": segments}
    CARD_JSON.parent.mkdir(parents=True, exist_ok=True)
    tmp = CARD_JSON.with_name(CARD_JSON.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=1) + "\n")
    os.replace(tmp, CARD_JSON)
    return digest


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
    a = ap.parse_args(argv)
    data, run = Path(a.data), Path(a.run)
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
        cmd = [str(bin_ / "covpr"), "train", str(CONFIG), "--data", str(data), "--out", str(run), "--no-progress"]
        cmd += (["--resume"] if resume else []) + [x for s in sets for x in ("--set", s)]
        _run(cmd)
    print(f"covpr-indoor: {export(run, data)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
