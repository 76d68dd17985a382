"""``covpr-sim validate DIR``: exit 0 if the dataset is complete and intact, else 1 and the problems."""

from __future__ import annotations

import argparse
import sys


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of images in 0..100000, got {text!r}") from None
    if not 0 <= n <= 100_000:
        raise argparse.ArgumentTypeError(f"expected a number of images in 0..100000, got {text!r}")
    return n


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a dataset: checksums, images, counts, poses, query groups")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--no-images", action="store_true", help="skip decoding every image (checksums still checked)")
    p.add_argument("--rerender", type=_count, default=0, metavar="N",
                   help="also render N sampled images again and compare them with the stored ones (catches a pose "
                        "or image edit that keeps checksums and geometry consistent; needs GL)")
    p.add_argument("--rerender-seed", type=int, default=0, metavar="S", help="which images --rerender samples")
    p.add_argument("--mesh-dir", default=None, metavar="DIR",
                   help="for --rerender of a scan dataset: the folder its spec's scenes.meshes paths are relative to")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..validate import MAX_PROBLEMS, validate

    problems = validate(args.dir, check_images=not args.no_images)
    if not problems and args.rerender:
        from ..rerender import rerender

        checked, problems = rerender(args.dir, args.rerender, mesh_dir=args.mesh_dir, seed=args.rerender_seed)
        problems = problems[:MAX_PROBLEMS]
    if not problems:
        extra = f"; {checked} re-rendered image(s) match the stored ones" if args.rerender else ""
        print(f"ok: {args.dir} is complete and intact{extra}")
        return 0
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    more = f" (stopped at the first {MAX_PROBLEMS})" if len(problems) >= MAX_PROBLEMS else ""
    print(f"{len(problems)} problem(s){more}", file=sys.stderr)
    return 1
