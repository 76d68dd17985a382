"""``covpr eval --checkpoint CKPT --data DIR --methods single,avg,reorder,srf,srf-cluster --out DIR``."""

from __future__ import annotations

import argparse

from ..config import DEFAULT_EVAL_METHODS, EVAL_METHODS
from ._common import check_device, output_folder, parse_methods


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="recall@K of every method on one split -> metrics.json")
    p.add_argument("--checkpoint", required=True, help="a .pt file written by covpr train, or covpr-indoor (the shipped model, docs/covpr_indoor.md)")
    p.add_argument("--data", required=True, help="dataset folder (with manifest.json)")
    p.add_argument("--methods", default=",".join(DEFAULT_EVAL_METHODS), help=f"comma-separated: {', '.join(EVAL_METHODS)}")
    p.add_argument("--out", required=True, help="folder for metrics.json, metrics.md, per_query.jsonl")
    p.add_argument("--split", default="test", help="split to evaluate (default test)")
    p.add_argument("--threshold-m", type=float, default=None, help="correct within this distance of the ego (m); "
                   "default: the checkpoint's eval.threshold_m")
    p.add_argument("--batch-size", type=int, default=None, help="images per forward pass")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"), help="where the network runs")
    p.add_argument("--share", default=None, metavar="SPEC",
                   help="compress what collaborators send before fusion: none, fp16, int8, sign, pcaDIM[-CODE] "
                        "(e.g. pca256-int8), +ego to compress the ego too; PCA / scales are fit on the train "
                        "split's database of --data")
    p.add_argument("--calibrate-on", default=None, metavar="DIR",
                   help="the gated methods (srf-tau, srf-range, srf-consistent, srf-learned-gate) choose their parameters on this "
                        "dataset's val split, else its train split (default: --data's); never the evaluated split")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..evaluation.compression import parse_share
    from ..evaluation.evaluate import evaluate_checkpoint

    methods = parse_methods(args.methods, EVAL_METHODS)
    if args.share is not None:
        parse_share(args.share)  # bad grammar fails before anything is loaded or written
    check_device(args.device)
    with output_folder(args.out, args.force) as out:
        res, path = evaluate_checkpoint(args.checkpoint, args.data, methods, out, split=args.split,
                                        threshold_m=args.threshold_m, batch_size=args.batch_size,
                                        device=args.device, share=args.share,
                                        calibrate_on=args.calibrate_on)
    best = ", ".join(f"{m} {r[1]:.3f}" for m, r in res.recall.items())
    shared = f" (collaborators share {args.share})" if args.share is not None else ""
    print(f"recall@1 on {res.num_queries} {args.split} queries{shared}: {best}; wrote {path}")
    return 0
