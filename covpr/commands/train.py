"""``covpr train CONFIG.toml --data DIR --out RUN [--set k=v] [--resume | --force]``; data-parallel under
``torchrun --nproc-per-node N -m covpr train ...`` (:mod:`covpr.training.distributed`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import UsageError
from ._common import output_folder


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train NetVLAD (+ fusion) with hard-negative mining")
    p.add_argument("config", help="config TOML file, or a preset name: smoke, cpu, paper")
    p.add_argument("--data", required=True, help="dataset folder (with manifest.json)")
    p.add_argument("--out", required=True, help="run folder: config.toml, checkpoints/, log.jsonl, metrics.json")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a config field")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def _check_resume(args: argparse.Namespace) -> None:
    from ..training.trainer import CKPT_DIR

    last = Path(args.out) / CKPT_DIR / "last.pt"
    if not last.is_file():
        raise UsageError(f"--resume: no {last} to continue from (a run killed before its first epoch ended has "
                         "none: rerun without --resume to start it over)")


def run(args: argparse.Namespace) -> int:
    import contextlib

    from ..config import load_config, resolve_image_size
    from ..models.placenet import resolve_device
    from ..training.distributed import init_from_env
    from ..training.trainer import CKPT_DIR, killed_before_first_epoch, train
    from ._common import load_naming_set, writer_lock

    if args.resume and args.force:
        raise UsageError("--resume and --force exclude each other")
    progress = False if args.no_progress else None
    cfg = load_naming_set(load_config, args.config, args.set)
    dist = init_from_env(resolve_device(cfg.train.device))  # one process unless started by torchrun
    try:
        if args.resume:
            dist.on_main(_check_resume, args)  # only rank 0 touches the run folder
        def sized(cfg):  # data.image_size = 0: the dataset's own size (read under the writer's lock)
            cfg, note = resolve_image_size(cfg, args.data)
            if note and dist.is_main:
                print(note, flush=True)
            return cfg

        if args.resume:
            with writer_lock(args.out) if dist.is_main else contextlib.nullcontext():
                cfg = sized(cfg)
                s = train(cfg, args.data, args.out, resume=True, progress=progress, dist=dist)
        else:
            # rank 0 owns the output folder: a failure before the first epoch removes what it created
            # a run killed before its first last.pt (in epoch 1's checkpoint writes) is taken over without --force
            folder = output_folder(args.out, args.force, resumable=lambda out: (out / CKPT_DIR / "last.pt").is_file(),
                                   restart=killed_before_first_epoch) if dist.is_main else contextlib.nullcontext()
            with folder:
                cfg = sized(cfg)
                s = train(cfg, args.data, args.out, progress=progress, dist=dist)
    except BaseException:
        dist.close(wait=False)  # torchrun then stops the other ranks
        raise
    dist.close()
    if not dist.is_main:
        return 0
    r1 = "n/a" if s.best_recall_at_1 < 0 else f"{s.best_recall_at_1:.3f}"
    ranks = f", {dist.world_size} ranks ({dist.backend}), global batch {cfg.train.batch_size}, lr {cfg.train.lr:g}" \
        if dist.active else ""
    print(f"trained {s.epochs} epoch(s) on {s.train_queries} queries ({s.images_per_s:.1f} img/s{ranks}); "
          f"best val recall@1 {r1} at epoch {s.best_epoch}; run in {args.out}")
    return 0
