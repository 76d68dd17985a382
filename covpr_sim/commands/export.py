"""``covpr-sim export DIR --format vg --out DIR2``."""

from __future__ import annotations

import argparse

from ._common import output_folder


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a dataset to another codebase's folder layout")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--format", default="vg", help="vg: deep-visual-geo-localization benchmark layout")
    p.add_argument("--out", required=True)
    p.add_argument("--force", action="store_true", help="write into a non-empty --out")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..export import export
    from ..records import read_manifest

    read_manifest(args.dir)  # a missing or incomplete dataset fails before --out is created
    with output_folder(args.out, args.force) as out:  # a failed export leaves no partial output
        counts = export(args.dir, out, args.format, force=True)
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0
