"""The gain of query-time fusion against descriptor quality: several checkpoints of one training, every
method, several test datasets (:mod:`covpr.study.quality`)::

    python benchmarks/quality_curve.py run --checkpoint RUN [RUN/checkpoints/epoch_003.pt ...] \\
        --data gibson_like=DIR --data sweep=DIR --data positive_control=DIR --out OUT \\
        [--methods avg,reorder,srf,srf-cluster] [--seed S] [--calibrate-on DIR ...] [--bootstrap 4000]
    python benchmarks/quality_curve.py merge OUT_A OUT_B ... --out OUT      # other seeds / checkpoints
    python benchmarks/quality_curve.py report OUT                           # the analysis again
    python benchmarks/quality_curve.py initial CONFIG --data DIR --out FILE [--set K=V]  # the epoch-0 point

``initial`` writes the checkpoint a training of CONFIG starts from (random weights, NetVLAD centroids by
k-means on DIR's training images, epoch 0): the curve's weakest point. ``--epoch-offset N`` counts the
epochs of a later segment of one training (a run resumed from an earlier run's model) after the N before it.
``--checkpoint`` takes checkpoint files or run folders (all their ``checkpoints/epoch_*.pt``). ``run`` is
resumable and extendable: one file per checkpoint x dataset, written atomically and skipped when present,
so a second run recomputes nothing and a run with more checkpoints evaluates only those. ``--seed`` is the
training seed (default: the checkpoint's ``train.seed``); runs of several seeds merge into one curve.
Writes ``OUT/quality_results.json``, ``OUT/quality.md`` and ``OUT/plots/quality_curve.png``, and prints
the machine line. Bad input: one line ``error: ...``, exit 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _parser() -> argparse.ArgumentParser:
    class Parser(argparse.ArgumentParser):
        def error(self, message: str) -> None:  # one line, exit 2 (as the covpr commands)
            self.exit(2, f"error: {message}\n")

    ap = Parser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="evaluate checkpoints x datasets (resumable), then report")
    r.add_argument("--checkpoint", nargs="+", required=True, help="checkpoint files or run folders")
    r.add_argument("--data", action="append", required=True, help="[NAME=]DIR of a test dataset (repeat)")
    r.add_argument("--out", required=True)
    r.add_argument("--methods", default=None,
                   help="comma-separated methods besides single (default avg,reorder,srf,srf-cluster)")
    r.add_argument("--seed", type=int, default=None, help="training seed of the checkpoints (default: their train.seed)")
    r.add_argument("--epoch-offset", type=int, default=0,
                   help="epochs trained before these checkpoints' run began (a later segment of one training)")
    r.add_argument("--calibrate-on", nargs="*", default=[], help="datasets whose val split calibrates gated methods")
    r.add_argument("--device", default="cpu")
    r.add_argument("--batch-size", type=int, default=None)
    r.add_argument("--bootstrap", type=int, default=None, help="bootstrap replicates (default 4000)")
    r.add_argument("--no-report", action="store_true", help="evaluate only")
    m = sub.add_parser("merge", help="merge curve folders (other seeds or checkpoints), then report")
    m.add_argument("folders", nargs="+")
    m.add_argument("--out", required=True)
    m.add_argument("--bootstrap", type=int, default=None)
    i = sub.add_parser("initial", help="write the epoch-0 checkpoint of a config (random weights, k-means centroids)")
    i.add_argument("config")
    i.add_argument("--data", required=True, help="the training dataset whose images the k-means samples")
    i.add_argument("--out", required=True, help="the checkpoint file to write")
    i.add_argument("--set", action="append", default=[], help="config overrides (as covpr train --set)")
    p = sub.add_parser("report", help="gather and analyse a curve folder again")
    p.add_argument("out")
    p.add_argument("--bootstrap", type=int, default=None)
    return ap


def _report(out: str, bootstrap: int | None) -> None:
    from covpr.evaluation.stats import NUM_RESAMPLES
    from covpr.study import quality as Q

    if bootstrap is not None and bootstrap < 100:
        from covpr.errors import UsageError

        raise UsageError(f"--bootstrap: at least 100 replicates, got {bootstrap}")
    t0 = time.perf_counter()
    res = Q.finish(out, bootstrap or NUM_RESAMPLES)
    s = res.span
    span = "" if s is None else f"; single R@{res.k} on {s.dataset} {s.low:.3f} to {s.high:.3f}"
    print(f"wrote {Path(out) / Q.RESULTS_JSON}, {Q.REPORT_MD}, {Q.PLOT_PNG}: {len(res.pools)} pools, "
          f"{len(res.methods)} methods{span} ({time.perf_counter() - t0:.0f} s)")


def initial_checkpoint(config: str, data: str, out: str, overrides: list[str]) -> Path:
    """The model a training of ``config`` on ``data`` starts from, saved as its epoch-0 checkpoint."""
    import tempfile

    from covpr.config import load_config
    from covpr.errors import UsageError
    from covpr.training.checkpoint import save_checkpoint
    from covpr.training.trainer import Trainer

    cfg = load_config(config, overrides)
    if cfg.train.init_from or cfg.model.weights != "none":
        raise UsageError("train.init_from / model.weights: the initial checkpoint starts from random weights; "
                         "set train.init_from = '' and model.weights = 'none'")
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, data, tmp, progress=False)
        save_checkpoint(out, tr.cfg, tr.model, 0, -1.0, -1, [], tr.dataset)
    return Path(out)


def run(a: argparse.Namespace) -> int:
    from covpr.machine import machine_info
    from covpr.study import quality as Q

    if a.cmd == "initial":
        print(f"wrote {initial_checkpoint(a.config, a.data, a.out, a.set)}")
        return 0
    if a.cmd == "run":
        methods = Q.DEFAULT_METHODS if a.methods is None else tuple(x.strip() for x in a.methods.split(",") if x.strip())
        plan = Q.make_plan(a.checkpoint, a.data, methods, a.seed, a.calibrate_on, a.epoch_offset)
        s = Q.run_curve(plan, a.out, a.device, a.batch_size)
        print(f"{len(s.evaluated)} units evaluated ({s.seconds:.0f} s), {len(s.skipped)} already done")
        if not a.no_report:
            _report(a.out, a.bootstrap)
    elif a.cmd == "merge":
        plan = Q.merge_runs(a.folders, a.out)
        print(f"merged {len(a.folders)} folders: seeds {list(plan.seeds)}, {len(plan.checkpoints)} checkpoints")
        _report(a.out, a.bootstrap)
    else:
        _report(a.out, a.bootstrap)
    print(machine_info())
    return 0


def main(argv: list[str] | None = None) -> int:
    from covpr.errors import UsageError
    from covpr_sim.config_loader import ConfigError as LoaderConfigError
    from covpr_sim.errors import UsageError as SimUsageError
    from covpr_sim.errors import os_error_line
    from covpr_sim.records import RecordError

    a = _parser().parse_args(argv)
    try:
        return run(a)
    except (UsageError, SimUsageError, RecordError, LoaderConfigError) as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
