"""``covpr-sim validate DIR``: exit 0 if the dataset is complete and intact, else 1 and the problems."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a dataset: checksums, images, counts, poses, query groups")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--no-images", action="store_true", help="skip decoding every image (checksums still checked)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..validate import MAX_PROBLEMS, validate

    problems = validate(args.dir, check_images=not args.no_images)
    if not problems:
        print(f"ok: {args.dir} is complete and intact")
        return 0
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    more = " (stopped at the first {MAX_PROBLEMS})" if len(problems) >= MAX_PROBLEMS else ""
    print(f"{len(problems)} problem(s){more}", file=sys.stderr)
    return 1
