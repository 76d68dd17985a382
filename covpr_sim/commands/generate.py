"""``covpr-sim generate SPEC.toml --out DIR [--workers N] [--executor local|ray [--address A]] [--resume]
[--set k=v] [--no-progress]``."""

from __future__ import annotations

import argparse
import os


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="build a multi-robot dataset from a spec (datasets/*.toml)")
    p.add_argument("spec", help="dataset spec, TOML")
    p.add_argument("--out", required=True, help="output folder (must be empty unless --resume)")
    p.add_argument("--workers", type=int, default=1, help="worker processes, one GL context each (--executor ray: CPUs of the local cluster)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: --workers processes here; ray: the same units as Ray tasks (pip install covpr[ray])")
    p.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                   help="with --executor ray: join this Ray cluster (default: start a local one)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a spec field, e.g. --set queries.test=50 (repeatable)")
    p.add_argument("--no-progress", "--quiet", dest="quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from scenes.walkable import ImplausibleFloor

    from ..errors import UsageError
    from ..generate import generate
    from ..placement.queries import PlacementError
    from ..spec import load_spec

    spec = load_spec(args.spec, args.set)
    try:
        m = generate(spec, args.out, workers=args.workers, resume=args.resume,
                     mesh_base_dir=os.path.dirname(os.path.abspath(args.spec)), progress=not args.quiet,
                     executor=args.executor, address=args.address)
    except PlacementError as e:
        raise UsageError(str(e)) from None
    except ImplausibleFloor as e:  # a scan of the spec: the hint names scenes.up_axis
        raise e.restyled("spec") from None
    summary = ", ".join(f"{s}: {c['database']} database, {c['queries']} query groups" for s, c in m.counts.items())
    print(f"wrote {args.out} ({summary}; {len(m.files)} files)")
    return 0
