"""``covpr bench --preset smoke|cpu|paper --out DIR [--set k=v] [--force] [--workers N] [--data DIR]``: the
whole indoor benchmark (generate, train over seeds, evaluate, sweeps, report), resumable stage by stage.

``covpr bench merge RUN_DIR... --out DIR``: one report from finished runs of different seeds (any machines);
``covpr bench rebuild DIR``: rewrite a merged (or committed) folder's results.json, plots and report.md from
its ``per_query/`` files."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..study.preset import BENCH_PRESETS

    p = sub.add_parser("bench", help="the indoor benchmark: report.md, results.json, plots/ (resumable); "
                                     "'bench merge RUN... --out DIR' merges seeds")
    p.add_argument("action", nargs="*", metavar="merge RUN_DIR... | rebuild DIR",
                   help="merge: one report from runs of different seeds; rebuild: recompute a merged folder")
    p.add_argument("--preset", default="smoke",
                   help=f"{', '.join(BENCH_PRESETS)} (covpr/configs/bench_<name>.toml) or a preset TOML path")
    p.add_argument("--out", default=None, help="bench folder; rerunning on it skips the finished stages")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset field, e.g. bench.seeds=[0,1] or datasets.sweep.set.queries.test=60")
    p.add_argument("--only", default=None, metavar="ROLE[,ROLE]",
                   help="run only these dataset roles (gibson_like always), e.g. --only gibson_like for a study of "
                        "your own dataset given by --set datasets.gibson_like.path=DIR (docs/scans_walkthrough.md)")
    p.add_argument("--force", action="store_true", help="delete what --out holds and start over")
    p.add_argument("--workers", type=int, default=None, help="dataset generation processes (default: the preset's)")
    p.add_argument("--data", default=None, help="folder of the generated datasets (default OUT/data); runs of "
                                                "several seeds may share one")
    p.add_argument("--specs", default=None, help="folder of the dataset specs the preset names (default: datasets/)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: stages one after another; ray: independent stages as Ray tasks (docs/scale.md)")
    p.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                   help="with --executor ray: join this Ray cluster (default: start a local one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--readme", default=None, metavar="FILE",
                   help="with rebuild: also rewrite FILE's generated results block of the folder (README.md)")
    p.set_defaults(run=run)


def _summary(results: dict) -> str:
    parts = []
    for m, r in results.get("methods", {}).items():
        e = r["recall@1"]
        parts.append(f"{m} {e['mean']:.3f} [{e['ci95'][0]:.2f}, {e['ci95'][1]:.2f}]")
    return ", ".join(parts)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from ..errors import UsageError
    from ..study.layout import RESULTS_JSON
    from ..study.merge import merge_runs, rebuild_report
    from ..study.stages import run_bench

    action = list(args.action)
    if action and action[0] == "merge":
        if not args.out:
            raise UsageError("bench merge: --out is required")
        if len(action) < 2:
            raise UsageError("bench merge: give the run folders to merge")
        report = merge_runs(action[1:], args.out, force=args.force)
    elif action and action[0] == "rebuild":
        if len(action) != 2:
            raise UsageError("bench rebuild: give one merged folder")
        report = rebuild_report(Path(action[1]), Path(args.readme) if args.readme else None)
    elif action:
        raise UsageError(f"bench: unknown action {action[0]!r} (expected merge or rebuild, or none)")
    else:
        if not args.out:
            raise UsageError("bench: --out is required")
        from ..study.preset import load_bench_preset
        from ._common import load_naming_set

        sets = list(args.set) + ([f"bench.roles={args.only}"] if args.only else [])
        try:  # a bad --set (or --only) is named as such, before any work
            load_naming_set(load_bench_preset, args.preset, sets)
        except UsageError as e:
            if args.only and str(e).startswith("--set bench.roles"):
                raise UsageError("--only" + str(e)[len("--set bench.roles"):]) from None
            raise
        report, ran = run_bench(args.preset, args.out, sets, force=args.force, workers=args.workers,
                                specs_dir=args.specs, progress=not args.no_progress, data_root=args.data,
                                executor=args.executor, address=args.address)
    res = json.loads((report.parent / RESULTS_JSON).read_text())
    name = res.get("datasets", {}).get("gibson_like", {}).get("name", "main")
    print(f"recall@1 ({name} test, {len(res['seeds'])} seed(s), 95% intervals): {_summary(res)}; report: {report}")
    return 0
