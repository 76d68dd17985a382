"""``covpr bench --preset smoke|cpu|paper --out DIR [--set k=v] [--force] [--workers N]``: the whole indoor
benchmark (generate, train over seeds, evaluate, sweeps, report), resumable stage by stage."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..bench import BENCH_PRESETS

    p = sub.add_parser("bench", help="the indoor benchmark: report.md, results.json, plots/ (resumable)")
    p.add_argument("--preset", default="smoke",
                   help=f"{', '.join(BENCH_PRESETS)} (covpr/configs/bench_<name>.toml) or a preset TOML path")
    p.add_argument("--out", required=True, help="bench folder; rerunning on it skips the finished stages")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset field, e.g. bench.seeds=[0,1] or datasets.sweep.set.queries.test=60")
    p.add_argument("--force", action="store_true", help="delete what --out holds and start over")
    p.add_argument("--workers", type=int, default=None, help="dataset generation processes (default: the preset's)")
    p.add_argument("--specs", default=None, help="folder of the dataset specs the preset names (default: datasets/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import json

    from ..bench import RESULTS_JSON, run_bench

    report, ran = run_bench(args.preset, args.out, args.set, force=args.force, workers=args.workers,
                            specs_dir=args.specs, progress=not args.no_progress)
    res = json.loads((report.parent / RESULTS_JSON).read_text())
    s1 = res["methods"]["single"]["recall@1"]["mean"]
    parts = [f"single {s1:.3f}"] + [f"{m} {r['recall@1']['mean']:.3f}" for m, r in res["methods"].items()
                                    if m != "single"]
    skipped = sum(1 for v in ran.values() if not v)
    print(f"recall@1 ({res['datasets']['gibson_like']['name']} test): {', '.join(parts)}; "
          f"{len(ran) - skipped} stage(s) run, {skipped} skipped; report: {report}")
    return 0
