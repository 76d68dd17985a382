"""Data-parallel training throughput: ``torchrun --nproc-per-node N -m covpr train`` (gloo, N CPU processes of
one thread each) against one ``covpr train`` process on the same global batch, same run, with torch's
default threads (one per core) and with one thread (what each of the N processes has).

All train the same config on the same synthetic dataset (tests/synthetic_data.py) for one epoch; rounds
alternate the launches, and the median of each is reported, because the machine may be shared and noisy. images/s = images through forward+backward in the epoch / epoch wall time (cache refresh
included; k-means, validation and process start-up excluded). ``train.margin`` is raised so that every query
violates it and both runs do the same work per step (with the default margin, mining skips a varying share).

    python benchmarks/ddp_throughput.py [--procs 2] [--size 128] [--queries 32] [--rounds 2] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from common import machine_info, markdown_table  # noqa: E402
from synthetic_data import write_synthetic_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def train_once(data: Path, run: Path, procs: int, sets: list[str]) -> dict:
    """The epoch record of one run (``procs`` = 1: plain ``python -m covpr``; else torchrun)."""
    launch = [sys.executable, "-m", "covpr"] if procs == 1 else \
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(procs), "-m", "covpr"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    cmd = [*launch, "train", "cpu", "--data", str(data), "--out", str(run), "--no-progress",
           *[x for s in sets for x in ("--set", s)]]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(proc.stderr[-3000:])
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    return next(x for x in log if x["event"] == "epoch")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procs", type=int, default=2, help="data-parallel processes")
    ap.add_argument("--size", type=int, default=128, help="image size, px (the cpu preset: 128)")
    ap.add_argument("--queries", type=int, default=32, help="training queries in the epoch")
    ap.add_argument("--batch", type=int, default=4, help="global batch (queries per step)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="64 px, 16 queries, one round (a smoke check)")
    args = ap.parse_args()
    if args.quick:
        args.size, args.queries, args.rounds = 64, 16, 1
    sets = [f"data.image_size={args.size}", "data.val_fraction=0", "train.epochs=1", "train.kmeans_images=40",
            f"train.batch_size={args.batch}", f"train.max_queries_per_epoch={args.queries}", "train.margin=2.0"]
    launches = [("python -m covpr train", f"1 x {os.cpu_count()}", 1, []),
                ("python -m covpr train", "1 x 1", 1, ["train.num_threads=1"]),
                (f"torchrun --nproc-per-node {args.procs}", f"{args.procs} x 1", args.procs, [])]
    rates: dict[int, list[float]] = {i: [] for i in range(len(launches))}
    images = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = write_synthetic_dataset(Path(tmp) / "d", scenes={"train": 2, "test": 1}, size=args.size,
                                       queries_per_scene=max(8, args.queries // 2))
        for r in range(args.rounds):
            for i, (_, _, procs, extra) in enumerate(launches):
                rec = train_once(data, Path(tmp) / f"run_{i}_{r}", procs, sets + extra)
                rates[i].append(rec["images_per_s"])
                images[i] = rec["images"]
    med = [statistics.median(rates[i]) for i in range(len(launches))]
    print(f"\nmachine: {machine_info()} (shared with other jobs: compare only within this run)")
    print(f"cpu preset at {args.size} px, global batch {args.batch} queries, {args.queries} queries, "
          f"{args.rounds} alternating round(s), median\n")
    print(markdown_table(["launch", "processes x threads", "images/epoch", "images/s", "rounds"],
                         [[a, b, images[i], med[i], ", ".join(f"{x:.1f}" for x in rates[i])]
                          for i, (a, b, _, _) in enumerate(launches)]))
    print(f"\n{args.procs} processes / 1 process: {med[2] / med[0]:.2f} against {launches[0][1]} threads, "
          f"{med[2] / med[1]:.2f} against 1 thread (images/s)")


if __name__ == "__main__":
    main()
