"""``covpr-sim preview DIR --out montage.png``."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("preview", help="montage of query groups: each agent's view, the database images nearest "
                                      "to the ego's, and a top-down map")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--split", default="test")
    p.add_argument("--groups", type=int, default=6, help="query groups to show")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import UsageError
    from ..preview import preview
    from ._common import file_lock

    if not str(args.out).lower().endswith(".png"):
        raise UsageError(f"--out: expected a .png path, got {args.out!r}")
    if not 1 <= args.groups <= 100:  # one 320-pixel row per group: 100 rows is already a 32k-pixel image
        raise UsageError(f"--groups: expected 1..100, got {args.groups}")
    with file_lock(args.out):  # two previews of one file: the second is refused, not raced
        n = preview(args.dir, args.out, split=args.split, groups=args.groups)
    print(f"wrote {args.out} ({n} query groups)")
    return 0
