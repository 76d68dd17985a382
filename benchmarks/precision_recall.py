"""Does bf16 training (``train.precision = "bf16"``) keep recall? fp32 and bf16 runs side by side.

Trains the same config twice on the same dataset (same seed, same data; only ``train.precision``
differs), evaluates both checkpoints in fp32 on the test split (method ``single``) and reports R@1/5/10 of
each, the paired R@1 difference (bf16 - fp32) with its 95 % paired-bootstrap interval over the test queries
and exact McNemar p-value (``covpr.evaluation.stats``), and the training rate of each run. Without ``--data`` a small dataset with the
smoke preset's sizes is generated first (``gibson_like`` at 64 px, 3 train / 1 test scenes; ``--quick``: fewer
queries). Usage: .venv/bin/python benchmarks/precision_recall.py [--data DIR] [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_result_args, machine_info, markdown_table, write_results_json  # noqa: E402

from covpr.config import load_config  # noqa: E402
from covpr.data.reader import open_split  # noqa: E402
from covpr.evaluation.evaluate import evaluate_model  # noqa: E402
from covpr.evaluation.stats import Estimate, Resample, gain_estimate  # noqa: E402
from covpr.training.trainer import Trainer  # noqa: E402


def generate_dataset(out: Path, quick: bool) -> Path:
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    root = Path(__file__).resolve().parents[1]
    train_q, test_q = (60, 60) if quick else (90, 120)
    spec = load_spec(root / "datasets" / "gibson_like.toml",
                     ["camera={width=64,height=64}", "scenes={train=3,val=0,test=1}",
                      f"queries={{train={train_q},test={test_q}}}", "database={spacing_m=1.25}"])
    generate(spec, out, workers=1)
    return out


def paired_r1(h32: np.ndarray, h16: np.ndarray) -> Estimate:
    """Per-query R@1 hits (Q,) of the two runs -> the paired gain bf16 - fp32 (project's stats module)."""
    return gain_estimate(h16[None], h32[None], Resample.draw(1, len(h32)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=None, help="an existing dataset (else one is generated)")
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--epochs", type=int, default=None, help="default 2 (--quick: 1)")
    add_result_args(ap)
    args = ap.parse_args()
    epochs = args.epochs or (1 if args.quick else 2)
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(args.data) if args.data else generate_dataset(Path(tmp) / "data", args.quick)
        test = open_split(data, "test")
        rows, hits, rates = [], {}, {}
        for prec in ("fp32", "bf16"):
            cfg = load_config(args.preset, [f"train.precision={prec}", f"train.epochs={epochs}",
                                            "data.val_fraction=0"])
            t0 = time.perf_counter()
            tr = Trainer(cfg, data, Path(tmp) / f"run_{prec}", progress=False)
            summary = tr.run()
            seconds = time.perf_counter() - t0
            res, _ = evaluate_model(tr.model, test, ["single"], cfg.data.image_size, cfg.eval.ks,
                                    cfg.eval.threshold_m, cfg.eval.batch_size)
            hits[prec] = np.array([r.hits[0] for r in res.per_query])
            rates[f"train_img_s_{prec}"] = summary.images_per_s
            rows.append([prec, epochs, summary.train_queries, f"{summary.images_per_s:.1f}", f"{seconds:.0f}",
                         *(f"{res.recall['single'][k]:.3f}" for k in cfg.eval.ks)])
            rates[f"recall@1_{prec}"] = res.recall["single"][1]
        g = paired_r1(hits["fp32"], hits["bf16"])
        diff, ci, p = g.value, g.ci95, g.p_value
    print(machine_info(with_torch=True))
    print(f"preset {args.preset}, single-agent, {len(hits['fp32'])} test queries; shared machine")
    print(markdown_table(["precision", "epochs", "train queries", "train img/s", "wall s", "R@1", "R@5", "R@10"], rows))
    print(f"R@1 bf16 - fp32 = {diff:+.3f}, 95% paired bootstrap CI [{ci[0]:+.3f}, {ci[1]:+.3f}], "
          f"McNemar p = {p:.3f} (n = {len(hits['fp32'])})")
    write_results_json(args.json, "precision_recall", rates,
                       {"bf16_vs_fp32_train": rates["train_img_s_bf16"] / rates["train_img_s_fp32"]},
                       recall_at_1_diff={"bf16_minus_fp32": diff, "ci95": list(ci), "p_value": p,
                                         "n": int(len(hits["fp32"]))})


if __name__ == "__main__":
    main()
