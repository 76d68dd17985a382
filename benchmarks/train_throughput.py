"""Training throughput of the real loop against the bare backbone + NetVLAD forward/backward, same run,
for fp32 and bf16 (``train.precision``).

For each image size and precision a synthetic dataset is written (tests/synthetic_data.py), the loop's
steps and bare steps are measured **in alternation**, pair after pair, and then one real epoch runs
(``Trainer.run_epoch``: cache refresh, mining, batching, steps, logging, checkpoints):
- loop step: ``Trainer.train_step`` on the next batch (mining, gathering the cached images, fwd, loss, bwd,
  Adam). It skips the queries that violate no margin, so its batches hold anywhere from 0 to
  B x (1 + 1 + negatives) images;
- bare step, right after it: fwd + bwd + Adam on as many random uint8 images as that loop step used (none
  after a loop step that skipped every query), same precision and memory format.
On a shared machine the rate drifts by tens of percent within minutes; a bare step and the loop step next to
it see the same machine, so their ratio is stable. ``steps_vs_bare`` = (loop images / loop seconds) /
(bare images / bare seconds) over the pairs, with a 95 % bootstrap interval over pairs.
``train_vs_bare`` = ``steps_vs_bare`` x the share of the epoch spent in steps (the rest is the descriptor-
cache refresh that the NetVLAD protocol adds, and checkpoints), so it is the whole loop's rate against bare
training, with the same interval scaled. Evaluation embedding (``compute_descriptors``) and bare inference
alternate the same way: ``embed_vs_bare`` (fp32, the evaluation precision).
Ratios, per size as ``..._<size>px_<precision>`` and at 200 px by their plain names: ``train_vs_bare``,
``steps_vs_bare``, ``embed_vs_bare``, ``train_vs_bare_bf16``, ``steps_vs_bare_bf16``, ``bf16_vs_fp32_train``;
each interval as ``<name>_lo`` / ``<name>_hi``.
Usage: .venv/bin/python benchmarks/train_throughput.py [--sizes 128,200] [--pairs 8] [--quick] [--json P]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from common import (  # noqa: E402
    add_result_args,
    interleaved,
    machine_info,
    markdown_table,
    peak_rss_mib,
    rate,
    rate_ratio,
    with_interval,
    write_results_json,
)
from synthetic_data import write_synthetic_dataset  # noqa: E402

from covpr.config import load_config  # noqa: E402
from covpr.evaluation.descriptors import compute_descriptors  # noqa: E402
from covpr.models.precision import autocast, prepare_images  # noqa: E402
from covpr.training.trainer import Trainer  # noqa: E402


class BareStep:
    """fwd + bwd + Adam on the first ``n`` images of one fixed random batch of the loop's largest shape, for
    the loop's own model (so both share oneDNN's primitive cache and the machine's state); its own optimiser
    leaves the loop's untouched."""

    def __init__(self, model, batch_images: int, size: int, precision: str) -> None:
        self.model, self.precision = model, precision
        self.device = next(model.parameters()).device
        self.opt = torch.optim.Adam(model.parameters(), lr=0.0)  # lr 0: the loop's weights stay as trained
        self.x = prepare_images(torch.randint(0, 256, (batch_images, 3, size, size), dtype=torch.uint8), precision)

    def __call__(self, n: int) -> int:
        if n == 0:
            return 0
        self.model.train()
        with autocast(self.precision, self.device):
            d = self.model(self.x[:n]).float()
        self.opt.zero_grad()
        d[:, :8].sum().backward()
        self.opt.step()
        return n


@torch.no_grad()
def bare_infer(model, x: torch.Tensor, precision: str) -> int:
    model.eval()
    with autocast(precision, next(model.parameters()).device):
        model(x)
    model.train()
    return len(x)


def measure(data: Path, run_dir: Path, size: int, prec: str, preset: str, pairs: int) -> tuple[list, dict, dict]:
    """One (size, precision) cell: (table row, rates, ratios with ``_<size>px_<prec>`` names)."""
    cfg = load_config(preset, [f"data.image_size={size}", "train.epochs=1", "data.val_fraction=0",
                               "train.kmeans_images=40", "train.max_queries_per_epoch=0", f"train.precision={prec}"])
    tr = Trainer(cfg, data, run_dir, progress=False)
    bs, per_step = cfg.train.batch_size, cfg.train.batch_size * (2 + cfg.train.num_negatives)
    # the pairs come first, on the untrained model, so that queries violate the margin as in a first epoch
    # (the loop skips queries without a violation, which would leave it nothing to train on)
    db_cache, q_cache = tr.refresh_cache()
    batches = iter(np.random.default_rng(0).permutation(np.resize(np.arange(len(tr.targets)), (pairs + 1) * bs))
                   .reshape(-1, bs))

    last = [0]  # images of the latest loop step: the bare step after it takes as many

    def loop_step() -> int:
        last[0] = tr.train_step(next(batches), db_cache, q_cache)["images"]
        return last[0]

    bare = BareStep(tr.model, per_step, size, prec)
    key = f"{size}px_{prec}"
    table = interleaved({"loop": loop_step, "bare": lambda: bare(last[0])}, pairs)
    t0 = time.perf_counter()
    rec = tr.run_epoch()
    epoch_s = time.perf_counter() - t0
    step_share = rec["step_seconds"] / epoch_s
    steps = rate_ratio(table["loop"], table["bare"])
    loop = tuple(v * step_share for v in steps)
    rates = {f"bare_train_img_s_{key}": rate(table["bare"]), f"loop_steps_img_s_{key}": rate(table["loop"]),
             f"loop_epoch_img_s_{key}": rec["images"] / epoch_s,
             f"epoch_step_share_{key}": step_share, f"cache_refresh_s_{key}": rec["cache_seconds"],
             # the loop skips queries that do not violate the margin, so its batches can be smaller than bare's
             f"loop_images_per_step_{key}": float(table["loop"][:, 0].mean())}
    ratios = {}
    for name, est in ((f"steps_vs_bare_{key}", steps), (f"train_vs_bare_{key}", loop)):
        ratios[name], ratios[f"{name}_lo"], ratios[f"{name}_hi"] = est
    x = prepare_images(torch.randint(0, 256, (cfg.eval.batch_size, 3, size, size), dtype=torch.uint8), prec)
    bare_infer(tr.model, x, prec)  # warm-up
    rates[f"bare_infer_img_s_{key}"] = 3 * len(x) / _timed(lambda: [bare_infer(tr.model, x, prec) for _ in range(3)])
    emb = (float("nan"),) * 3
    if prec == "fp32":  # evaluation embeds in fp32
        def embed() -> int:
            desc = compute_descriptors(tr.model, tr.train_split, size, cfg.eval.batch_size, tr.images)
            return desc.database.shape[0] + int(desc.valid.sum())

        reps = max(1, embed() // len(x))  # bare inference over about as many images as one embedding
        t = interleaved({"bare": lambda: sum(bare_infer(tr.model, x, prec) for _ in range(reps)), "embed": embed},
                        max(2, pairs // 2))
        emb = rate_ratio(t["embed"], t["bare"])
        name = f"embed_vs_bare_{size}px"
        ratios[name], ratios[f"{name}_lo"], ratios[f"{name}_hi"] = emb
    row = [size, prec, cfg.model.layer, f"{per_step} / {rates[f'loop_images_per_step_{key}']:.1f}", pairs,
           rates[f"bare_train_img_s_{key}"],
           rates[f"loop_steps_img_s_{key}"], with_interval(steps), 100 * step_share, with_interval(loop), rec["cache_seconds"],
           rates[f"bare_infer_img_s_{key}"], with_interval(emb), peak_rss_mib()]
    return row, rates, ratios


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default=None, help="image sizes in px (default 128,200; --quick: 200)")
    ap.add_argument("--queries", type=int, default=None,
                    help="training queries per scene, 2 train scenes (default 48; --quick: 8)")
    ap.add_argument("--pairs", type=int, default=None, help="alternating bare/loop step pairs (default 8; --quick: 4)")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--preset", default="cpu")
    add_result_args(ap)
    args = ap.parse_args()
    sizes = [int(s) for s in (args.sizes or ("200" if args.quick else "128,200")).split(",")]
    queries = args.queries or (8 if args.quick else 48)
    pairs = args.pairs or (4 if args.quick else 8)
    precisions = args.precisions.split(",")
    rows, rates, ratios = [], {}, {}
    for size in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            data = write_synthetic_dataset(Path(tmp) / "d", scenes={"train": 2, "test": 1}, size=size,
                                           queries_per_scene=queries, max_collaborators=1)
            for prec in precisions:
                row, r, q = measure(data, Path(tmp) / f"run_{prec}", size, prec, args.preset, pairs)
                rows.append(row)
                rates.update(r)
                ratios.update(q)
        if "fp32" in precisions and "bf16" in precisions:
            ratios[f"bf16_vs_fp32_train_{size}px"] = rates[f"loop_epoch_img_s_{size}px_bf16"] / \
                rates[f"loop_epoch_img_s_{size}px_fp32"]
    # the named ratios, at 200 px when it was measured, else at the largest size
    ref = 200 if 200 in sizes else max(sizes)
    for name, src in (("train_vs_bare", f"train_vs_bare_{ref}px_fp32"), ("train_vs_bare_bf16", f"train_vs_bare_{ref}px_bf16"),
                      ("embed_vs_bare", f"embed_vs_bare_{ref}px"), ("steps_vs_bare", f"steps_vs_bare_{ref}px_fp32"),
                      ("steps_vs_bare_bf16", f"steps_vs_bare_{ref}px_bf16"), ("bf16_vs_fp32_train", f"bf16_vs_fp32_train_{ref}px")):
        for suffix in ("", "_lo", "_hi"):
            if src + suffix in ratios:
                ratios[name + suffix] = ratios[src + suffix]
    print(machine_info(with_torch=True))
    print(f"preset {args.preset}, single-agent training; bare and loop steps alternate ({pairs} pairs), "
          "[95 % bootstrap interval over pairs]; shared machine: compare within a run")
    print(markdown_table(["px", "precision", "backbone", "imgs/step (largest batch / loop mean)", "pairs", "bare train img/s", "loop step img/s",
                          "steps / bare", "epoch in steps %", "loop / bare", "cache refresh s", "bare infer img/s",
                          "embed / bare (fp32 eval)", "peak RSS MiB"], rows))
    print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()
                                 if "px" not in k and not k.endswith(("_lo", "_hi"))))
    write_results_json(args.json, "train_throughput", rates, ratios, preset=args.preset, queries_per_scene=queries,
                       pairs=pairs)


def _timed(f) -> float:
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
