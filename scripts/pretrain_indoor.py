"""Rebuild the shipped indoor backbone (``model.weights = "covpr-indoor"``), resumable at every step:

    python scripts/pretrain_indoor.py [--data out/pretrain_data] [--run out/pretrain_run] [--workers 2]

1. generate ``datasets/pretrain.toml`` into ``--data`` (resumes an interrupted generation);
2. train ``covpr/configs/pretrain.toml`` on it into ``--run`` (resumes from ``last.pt``; stops on a plateau
   of val recall@1 or after ``train.epochs``);
3. export the backbone of ``best.pt`` in fp16 to ``covpr/weights/covpr_indoor_resnet18_layer3.pt``, set
   its sha256 in ``covpr/models/backbone.py`` (``INDOOR_SHA256``), and write the card's numbers to
   ``docs/results/covpr_indoor/training.json`` (per-epoch loss and val recall, wall time, machine).

Each step is skipped when its output is complete, so rerunning the command after any interruption goes on.
``--export-now`` skips steps 1 and 2 and exports the best checkpoint of the run as it stands (a run stopped
by the time budget before its plateau: the card's ``stopped`` field then says ``budget``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SPEC = REPO / "datasets" / "pretrain.toml"
CONFIG = REPO / "covpr" / "configs" / "pretrain.toml"
CARD_JSON = REPO / "docs" / "results" / "covpr_indoor" / "training.json"
BACKBONE_PY = REPO / "covpr" / "models" / "backbone.py"


def _run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO)


def export(run: Path, data: Path, wall_s: dict[str, float], budget: bool = False) -> str:
    """best.pt's backbone in fp16 -> the shipped file; returns its sha256. ``budget``: the run was stopped
    before it ended (recorded as ``stopped = "budget"``)."""
    import torch

    from covpr.machine import machine_info
    from covpr.models.backbone import INDOOR_FILE
    from covpr.models.checkpoint import load_checkpoint

    ck = load_checkpoint(run / "checkpoints" / "best.pt")
    backbone = {k[len("backbone."):]: v.half() if v.is_floating_point() else v
                for k, v in ck.model.items() if k.startswith("backbone.")}
    summary = json.loads((run / "summary.json").read_text())
    meta = {"spec": SPEC.name, "config": CONFIG.name, "layer": ck.config.model.layer,
            "image_size": ck.config.data.image_size, "best_epoch": summary["best_epoch"],
            "best_val_recall@1": summary["best_val_recall@1"],
            "stopped": summary["stopped"] or ("budget" if budget else None)}
    Path(INDOOR_FILE).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(INDOOR_FILE + ".tmp")
    torch.save({"backbone": backbone, "meta": meta}, tmp)
    tmp.replace(INDOOR_FILE)
    digest = hashlib.sha256(Path(INDOOR_FILE).read_bytes()).hexdigest()
    text = BACKBONE_PY.read_text()
    text = re.sub(r'^INDOOR_SHA256: str \| None = .*$', f'INDOOR_SHA256: str | None = "{digest}"', text, count=1,
                  flags=re.M)
    BACKBONE_PY.write_text(text)
    manifest = json.loads((data / "manifest.json").read_text())
    from covpr.training.trainer import read_log

    timing = {r["epoch"]: {k: r[k] for k in ("seconds", "cache_seconds", "step_seconds", "images", "images_per_s")
                           if k in r}
              for r, _ in read_log(run / "log.jsonl") if r.get("event") == "epoch"}
    epochs = [{**e, **timing.get(e["epoch"], {})} for e in summary["epochs"]]
    last = run / epochs[-1]["checkpoint"]
    wall = {**wall_s, "train_s": last.stat().st_mtime - (run / "config.toml").stat().st_mtime}
    val = _val_interval(run, data)
    CARD_JSON.parent.mkdir(parents=True, exist_ok=True)
    CARD_JSON.write_text(json.dumps({**meta, "sha256": digest, "bytes": Path(INDOOR_FILE).stat().st_size,
                                     "epochs": epochs, "epochs_run": summary["epochs_run"],
                                     "max_epochs": summary["max_epochs"], "patience": summary["patience"],
                                     "best_val": val, "wall_s": wall, "machine": machine_info(with_torch=True),
                                     "dataset_counts": manifest["counts"]},
                                    indent=2) + "\n")
    return digest


def _val_interval(run: Path, data: Path) -> dict:
    """best.pt on the val split: recall@1/5/10 with their 95% intervals (bootstrap over the val groups)."""
    import shutil

    from covpr.evaluation.evaluate import evaluate_checkpoint

    out = run / "val_eval"
    shutil.rmtree(out, ignore_errors=True)
    res, path = evaluate_checkpoint(run / "checkpoints" / "best.pt", data, ["single"], out, split="val")
    m = json.loads(Path(path).read_text())["methods"]["single"]
    return {"groups": res.num_queries, "buildings": len(json.loads((data / "manifest.json").read_text())["splits"]["val"]),
            **{f"recall@{k}": {"mean": m[f"recall@{k}"], "ci95": m["ci95"][f"recall@{k}"]} for k in res.ks}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / "out" / "pretrain_data"))
    ap.add_argument("--run", default=str(REPO / "out" / "pretrain_run"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="training overrides (covpr train --set)")
    ap.add_argument("--export-now", action="store_true",
                    help="export the run's best checkpoint as it stands (stopped by the time budget)")
    ap.add_argument("--wall-s", type=float, default=None, help="with --export-now: the training wall time to record")
    a = ap.parse_args(argv)
    data, run = Path(a.data), Path(a.run)
    if a.export_now:
        print(f"covpr-indoor weights: {export(run, data, {'train_s': a.wall_s}, budget=True)}")
        return 0
    bin_ = Path(sys.executable).parent
    wall: dict[str, float] = {}
    t0 = time.perf_counter()
    if not (data / "manifest.json").is_file():
        _run([str(bin_ / "covpr-sim"), "generate", str(SPEC), "--out", str(data), "--workers", str(a.workers)]
             + (["--resume"] if data.exists() else []))
    wall["generate_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    summary = run / "summary.json"
    done = summary.is_file() and json.loads(summary.read_text()).get("stopped") in ("plateau", "max_epochs")
    if not done:
        resume = (run / "checkpoints" / "last.pt").is_file()
        _run([str(bin_ / "covpr"), "train", str(CONFIG), "--data", str(data), "--out", str(run), "--no-progress"]
             + (["--resume"] if resume else []) + [x for s in a.set for x in ("--set", s)])
    wall["train_s"] = time.perf_counter() - t0
    digest = export(run, data, wall)
    print(f"covpr-indoor weights: {digest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
