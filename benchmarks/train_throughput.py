"""Training throughput of the real loop against the bare backbone + NetVLAD forward/backward, same run.

For each image size: a synthetic dataset is written (tests/synthetic_data.py), then
- bare train: fwd+bwd+Adam on random uint8 tensors of the loop's batch shape (B x (1 + 1 + negatives)),
- real train: Trainer.run_epoch (cache refresh, mining, batching, logging, validation excluded),
- bare inference vs evaluation embedding (compute_descriptors over the split).
Usage: .venv/bin/python benchmarks/train_throughput.py [--sizes 128,200] [--queries 48]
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

from common import machine_info, markdown_table, peak_rss_mib  # noqa: E402
from synthetic_data import write_synthetic_dataset  # noqa: E402

from covpr.config import load_config  # noqa: E402
from covpr.evaluation.descriptors import compute_descriptors  # noqa: E402
from covpr.training.trainer import Trainer  # noqa: E402


def bare_train_rate(model, batch_images: int, size: int, steps: int) -> float:
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    x = torch.randint(0, 256, (batch_images, 3, size, size), dtype=torch.uint8)
    model.train()
    for i in range(steps + 1):
        if i == 1:
            t0 = time.perf_counter()
        d = model(x)
        loss = d[:, :8].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return batch_images * steps / (time.perf_counter() - t0)


@torch.no_grad()
def bare_infer_rate(model, batch: int, size: int, n: int) -> float:
    model.eval()
    x = torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8)
    model(x)
    t0 = time.perf_counter()
    for _ in range(n):
        model(x)
    model.train()
    return batch * n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="128,200")
    ap.add_argument("--queries", type=int, default=48, help="training queries per scene (2 train scenes)")
    ap.add_argument("--preset", default="cpu")
    args = ap.parse_args()
    rows = []
    for size in [int(s) for s in args.sizes.split(",")]:
        with tempfile.TemporaryDirectory() as tmp:
            data = write_synthetic_dataset(Path(tmp) / "d", scenes={"train": 2, "test": 1}, size=size,
                                           queries_per_scene=args.queries, max_collaborators=1)
            cfg = load_config(args.preset, [f"data.image_size={size}", "train.epochs=1", "data.val_fraction=0",
                                            "train.kmeans_images=40", "train.max_queries_per_epoch=0"])
            tr = Trainer(cfg, data, Path(tmp) / "run", progress=False)
            per_step = cfg.train.batch_size * (2 + cfg.train.num_negatives)
            bare = bare_train_rate(tr.model, per_step, size, steps=4)
            t0 = time.perf_counter()
            rec = tr.run_epoch()
            real = rec["images"] / (time.perf_counter() - t0)
            t0 = time.perf_counter()
            desc = compute_descriptors(tr.model, tr.train_split, size, cfg.eval.batch_size, tr.images)
            n_emb = desc.database.shape[0] + int(desc.valid.sum())
            emb = n_emb / (time.perf_counter() - t0)
            inf = bare_infer_rate(tr.model, cfg.eval.batch_size, size, n=max(2, n_emb // cfg.eval.batch_size // 2))
            rows.append([size, cfg.model.layer, per_step, bare, real, 100 * real / bare, inf, emb,
                         100 * emb / inf, peak_rss_mib()])
    print(machine_info())
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, preset {args.preset}, single-agent training")
    print(markdown_table(["px", "backbone", "imgs/step", "bare train img/s", "loop img/s", "loop %",
                          "bare infer img/s", "embed img/s", "embed %", "peak RSS MiB"], rows))


if __name__ == "__main__":
    main()
