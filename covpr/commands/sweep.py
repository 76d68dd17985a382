"""``covpr sweep --checkpoint CKPT --data DIR --out DIR [--methods single,srf,...]``: recall@K and the gain
of each fused method over single-agent per inter-robot distance bin, ``sweep.json`` and a gain heatmap."""

from __future__ import annotations

import argparse

from ..config import DEFAULT_EVAL_METHODS, EVAL_METHODS
from ._common import check_device, output_folder, parse_methods


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="recall and gain per inter-robot distance bin -> sweep.json + heatmap")
    p.add_argument("--checkpoint", required=True, help="a .pt file written by covpr train, or covpr-indoor (the shipped model, docs/covpr_indoor.md)")
    p.add_argument("--data", required=True, help="dataset folder whose groups carry condition.distance_bin_m "
                   "(e.g. generated from datasets/sweep.toml); else bins are the rounded distances")
    p.add_argument("--out", required=True, help="folder for sweep.json, sweep.md, gain_heatmap.png, metrics.json")
    p.add_argument("--methods", default=",".join(DEFAULT_EVAL_METHODS),
                   help=f"comma-separated: {', '.join(EVAL_METHODS)} (single, the baseline, is always added)")
    p.add_argument("--split", default="test", help="split to evaluate (default test)")
    p.add_argument("--threshold-m", type=float, default=None, help="correct within this distance of the ego (m)")
    p.add_argument("--batch-size", type=int, default=None, help="images per forward pass")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"), help="where the network runs")
    p.add_argument("--calibrate-on", default=None, metavar="DIR",
                   help="the gated methods (srf-tau, srf-range, srf-consistent, srf-learned-gate) choose their parameters on this "
                        "dataset's val split, else its train split (default: --data's); never the evaluated split")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..evaluation.sweep import sweep_checkpoint

    methods = parse_methods(args.methods, EVAL_METHODS)
    check_device(args.device)
    with output_folder(args.out, args.force) as out:
        s, path = sweep_checkpoint(args.checkpoint, args.data, methods, out, split=args.split,
                                   threshold_m=args.threshold_m, batch_size=args.batch_size, device=args.device,
                                   calibrate_on=args.calibrate_on)
    g = s.distance
    gains = g.gain(s.baseline)
    best = max(gains, key=lambda m: float(gains[m][:, 0].mean())) if gains else None
    msg = f"{len(g.values)} distance bins ({g.values[0]}..{g.values[-1]} m), {s.result.num_queries} queries"
    if best:
        msg += f"; mean recall@{g.ks[0]} gain of {best} over single {gains[best][:, 0].mean():+.3f}"
    print(f"{msg}; wrote {path}")
    return 0
