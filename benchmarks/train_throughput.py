"""Training throughput of the real loop against the bare backbone + NetVLAD forward/backward, same run,
for fp32 and bf16 (``train.precision``).

For each image size and precision: a synthetic dataset is written (tests/synthetic_data.py), then
- bare train: fwd+bwd+Adam on random uint8 tensors of the loop's batch shape (B x (1 + 1 + negatives)),
  in the same precision and memory format as the loop,
- real train: one ``Trainer.run_epoch`` (cache refresh, mining, batching, steps, logging, checkpoints), and
  its steps alone (``steps %``: mining + batching + fwd/bwd/Adam, without the epoch's descriptor-cache
  refresh, which the NetVLAD protocol adds on top of the forward/backward work),
- bare inference vs evaluation embedding (``compute_descriptors`` over the split; evaluation is fp32, so
  this pair is measured in the fp32 pass only) and bare bf16 inference (what the bf16 cache refresh runs at).
Ratios: ``train_vs_bare`` (200 px fp32, the loop's overhead), ``train_vs_bare_bf16``, ``embed_vs_bare``,
``bf16_vs_fp32_train`` (loop speed-up from bf16), per size as ``..._<size>px`` too.
Usage: .venv/bin/python benchmarks/train_throughput.py [--sizes 128,200] [--queries 48] [--quick] [--json P]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from common import add_result_args, machine_info, markdown_table, peak_rss_mib, write_results_json  # noqa: E402
from synthetic_data import write_synthetic_dataset  # noqa: E402

from covpr.config import load_config  # noqa: E402
from covpr.evaluation.descriptors import compute_descriptors  # noqa: E402
from covpr.models.precision import autocast, prepare_images  # noqa: E402
from covpr.training.trainer import Trainer  # noqa: E402


def bare_train_rate(model, batch_images: int, size: int, steps: int, precision: str) -> float:
    """Images/s of fwd + bwd + Adam on one fixed random batch (the first step, oneDNN's warm-up, untimed)."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    device = next(model.parameters()).device
    x = prepare_images(torch.randint(0, 256, (batch_images, 3, size, size), dtype=torch.uint8), precision)
    model.train()
    for i in range(steps + 1):
        if i == 1:
            t0 = time.perf_counter()
        with autocast(precision, device):
            d = model(x).float()
        loss = d[:, :8].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return batch_images * steps / (time.perf_counter() - t0)


@torch.no_grad()
def bare_infer_rate(model, batch: int, size: int, n: int, precision: str = "fp32") -> float:
    model.eval()
    device = next(model.parameters()).device
    x = prepare_images(torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8), precision)
    with autocast(precision, device):
        model(x)
        t0 = time.perf_counter()
        for _ in range(n):
            model(x)
    model.train()
    return batch * n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default=None, help="image sizes in px (default 128,200; --quick: 200)")
    ap.add_argument("--queries", type=int, default=None,
                    help="training queries per scene, 2 train scenes (default 48; --quick: 8)")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--preset", default="cpu")
    add_result_args(ap)
    args = ap.parse_args()
    sizes = [int(s) for s in (args.sizes or ("200" if args.quick else "128,200")).split(",")]
    queries = args.queries or (8 if args.quick else 48)
    precisions = args.precisions.split(",")
    rows, rates, ratios = [], {}, {}
    for size in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            data = write_synthetic_dataset(Path(tmp) / "d", scenes={"train": 2, "test": 1}, size=size,
                                           queries_per_scene=queries, max_collaborators=1)
            for prec in precisions:
                cfg = load_config(args.preset, [f"data.image_size={size}", "train.epochs=1", "data.val_fraction=0",
                                                "train.kmeans_images=40", "train.max_queries_per_epoch=0",
                                                f"train.precision={prec}"])
                tr = Trainer(cfg, data, Path(tmp) / f"run_{prec}", progress=False)
                per_step = cfg.train.batch_size * (2 + cfg.train.num_negatives)
                bare = bare_train_rate(tr.model, per_step, size, steps=2 if args.quick else 4, precision=prec)
                t0 = time.perf_counter()
                rec = tr.run_epoch()
                real = rec["images"] / (time.perf_counter() - t0)
                key = f"{size}px_{prec}"
                rates[f"bare_train_img_s_{key}"], rates[f"loop_train_img_s_{key}"] = bare, real
                ratios[f"train_vs_bare_{key}"] = real / bare
                steps = rec["images"] / max(rec["step_seconds"], 1e-9)  # the steps alone, without the cache
                rates[f"loop_steps_img_s_{key}"], rates[f"cache_refresh_s_{key}"] = steps, rec["cache_seconds"]
                ratios[f"steps_vs_bare_{key}"] = steps / bare
                inf = emb = float("nan")
                if prec == "fp32":
                    t0 = time.perf_counter()
                    desc = compute_descriptors(tr.model, tr.train_split, size, cfg.eval.batch_size, tr.images)
                    n_emb = desc.database.shape[0] + int(desc.valid.sum())
                    emb = n_emb / (time.perf_counter() - t0)
                    inf = bare_infer_rate(tr.model, cfg.eval.batch_size, size,
                                          n=max(2, n_emb // cfg.eval.batch_size // 2))
                    rates[f"bare_infer_img_s_{key}"], rates[f"embed_img_s_{key}"] = inf, emb
                    ratios[f"embed_vs_bare_{size}px"] = emb / inf
                else:
                    inf = bare_infer_rate(tr.model, cfg.eval.batch_size, size, n=2 if args.quick else 4, precision=prec)
                    rates[f"bare_infer_img_s_{key}"] = inf
                rows.append([size, prec, cfg.model.layer, per_step, rec["images"], bare, real, 100 * real / bare,
                             100 * steps / bare, rec["cache_seconds"], inf, emb, 100 * emb / inf, peak_rss_mib()])
        if "fp32" in precisions and "bf16" in precisions:
            ratios[f"bf16_vs_fp32_train_{size}px"] = rates[f"loop_train_img_s_{size}px_bf16"] / \
                rates[f"loop_train_img_s_{size}px_fp32"]
    # the named ratios, at 200 px when it was measured, else at the largest size
    ref = 200 if 200 in sizes else max(sizes)
    for name, src in (("train_vs_bare", f"train_vs_bare_{ref}px_fp32"), ("train_vs_bare_bf16", f"train_vs_bare_{ref}px_bf16"),
                      ("embed_vs_bare", f"embed_vs_bare_{ref}px"),
                      ("steps_vs_bare", f"steps_vs_bare_{ref}px_fp32"), ("steps_vs_bare_bf16", f"steps_vs_bare_{ref}px_bf16"), ("bf16_vs_fp32_train", f"bf16_vs_fp32_train_{ref}px")):
        if src in ratios:
            ratios[name] = ratios[src]
    print(machine_info(with_torch=True))
    print(f"preset {args.preset}, single-agent training, one epoch per row; shared machine: compare within a run")
    print(markdown_table(["px", "precision", "backbone", "imgs/step", "loop images", "bare train img/s", "loop img/s",
                          "loop %", "steps %", "cache refresh s", "bare infer img/s", "embed img/s (fp32 eval)", "embed %", "peak RSS MiB"], rows))
    print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items() if "px" not in k))
    write_results_json(args.json, "train_throughput", rates, ratios, preset=args.preset, queries_per_scene=queries)


if __name__ == "__main__":
    main()
