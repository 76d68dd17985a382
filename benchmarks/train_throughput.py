"""Training step rate by precision (fp32 / bf16) and by step shape, in interleaved arms; optionally the real
loop against bare steps.

**Shape arms** (the default part). A PlaceNet of the preset's backbone (cpu: layer3 + NetVLAD K = 32), one
per precision from the same initial weights (bf16 in channels_last, :mod:`covpr.models.precision`), in
training mode, steps fwd + bwd + Adam (lr 0, so the weights stay put) on random uint8 images. Per round,
for each precision in turn, three arms:
- ``fixed``: every step takes ``B`` images (``--batch``; the shape the loop's steps have with
  ``train.fill_steps = true`` in single-agent training);
- ``variable``: a step takes ``n`` images, ``n`` drawn anew per step from 1..2B-1 (mean B) by one seeded
  generator shared by the precisions: the step-to-step shape changes of the loop's default protocol, which
  skips queries without a margin violation;
- ``bucketed``: the same draws, run at the next bucket size (B or 2B-1, two shapes only), counting the
  ``n`` real images (what padding to buckets would cost; the loop cannot do it without changing
  BatchNorm's batch statistics, see ``train.fill_steps`` in covpr/config.py).
Ratios with 95 % bootstrap intervals over rounds (``common.rate_ratio``): ``variable_vs_fixed_<px>px_<prec>``,
``bucketed_vs_fixed_...`` and ``bf16_vs_fp32_fixed_<px>px`` / ``bf16_vs_fp32_variable_<px>px``.
**First vs repeat**: for ``--new-shapes`` sizes not yet seen, a step at the new size then one more at the same
size; ``first_vs_repeat_s_<px>px_<prec>`` is the mean time ratio over those shapes with its interval
(oneDNN creates and JIT-compiles its primitives on a shape's first step and then takes them from its
primitive cache).

**Loop arm** (``--loop``): for each image size and precision a synthetic dataset is written
(tests/synthetic_data.py), and ``Trainer.train_step`` on the next batch alternates with a bare step on as many
images as that loop step used; ``steps_vs_bare``, ``train_vs_bare`` (x the share of a real epoch spent in
steps) and ``embed_vs_bare`` as before. Rounds in which the loop skipped every query carry no time and are
left out (they made the intervals ``nan``).

The JSON records ``cpu`` (``common.cpu_features``: ISA, whether oneDNN runs bf16 natively here) and the load
average before and after. Usage: .venv/bin/python benchmarks/train_throughput.py [--sizes 96,128,200]
[--rounds 6] [--batch 8] [--quick] [--loop] [--json docs/results/speed/train_precision_shapes.json]
"""

from __future__ import annotations

import argparse
import os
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
    cpu_features,
    interleaved,
    machine_info,
    markdown_table,
    mean_ratio_interval,
    peak_rss_mib,
    rate,
    rate_ratio,
    with_interval,
    write_results_json,
)
from synthetic_data import write_synthetic_dataset  # noqa: E402

from covpr.config import load_config  # noqa: E402
from covpr.evaluation.descriptors import compute_descriptors  # noqa: E402
from covpr.models.placenet import PlaceNet  # noqa: E402
from covpr.models.precision import autocast, prepare_images, prepare_model  # noqa: E402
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
    keep = table["loop"][:, 0] > 0  # a loop step that skipped every query (and its empty bare step) times nothing
    if not keep.any():
        raise SystemExit(f"{size} px {prec}: every loop step skipped all its queries; use more --pairs")
    table = {k: v[keep] for k, v in table.items()}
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


class ShapeArms:
    """One model per precision (same initial weights) and the three step-shape arms of the module docstring."""

    def __init__(self, layer: str, clusters: int, size: int, batch: int, precisions: list[str], seed: int = 0) -> None:
        torch.manual_seed(seed)
        base = PlaceNet(layer, clusters)
        self.batch, self.size = batch, size
        self.models, self.opts = {}, {}
        for prec in precisions:
            m = PlaceNet(layer, clusters)
            m.load_state_dict(base.state_dict())
            prepare_model(m, prec).train()
            self.models[prec], self.opts[prec] = m, torch.optim.Adam(m.parameters(), lr=0.0)
        self.images = torch.randint(0, 256, (2 * batch + 16, 3, size, size), dtype=torch.uint8)
        self.draws = np.random.default_rng(seed)
        self.n = batch  # this round's variable size, drawn once per round and shared by the precisions

    def step(self, prec: str, n: int) -> None:
        m, opt = self.models[prec], self.opts[prec]
        x = prepare_images(self.images[:n], prec)
        with autocast(prec, torch.device("cpu")):
            d = m(x).float()  # (n, D)
        opt.zero_grad(set_to_none=True)
        d[:, :8].sum().backward()
        opt.step()

    def draw(self) -> int:
        self.n = int(self.draws.integers(1, 2 * self.batch))
        return 0

    def jobs(self) -> dict:
        b = self.batch
        out = {"draw": self.draw}
        for prec in self.models:
            out[f"fixed_{prec}"] = lambda p=prec: self.step(p, b) or b
            out[f"variable_{prec}"] = lambda p=prec: self.step(p, self.n) or self.n
            out[f"bucketed_{prec}"] = lambda p=prec: self.step(p, b if self.n <= b else 2 * b - 1) or self.n
        return out

    def first_vs_repeat(self, prec: str, shapes: list[int]) -> np.ndarray:
        """(len(shapes),) time of a shape's first step over the time of the step after it, same shape."""
        out = []
        for n in shapes:
            t = [_timed(lambda n=n: self.step(prec, n)) for _ in range(2)]
            out.append(t[0] / t[1])
        return np.array(out)


def measure_shapes(size: int, precisions: list[str], preset: str, batch: int, rounds: int,
                   new_shapes: int) -> tuple[list[list], dict, dict]:
    cfg = load_config(preset)
    arms = ShapeArms(cfg.model.layer, cfg.model.num_clusters, size, batch, precisions)
    t = interleaved(arms.jobs(), rounds)
    rows, rates, ratios = [], {}, {}
    for prec in precisions:
        key = f"{size}px_{prec}"
        for arm in ("fixed", "variable", "bucketed"):
            rates[f"{arm}_img_s_{key}"] = rate(t[f"{arm}_{prec}"])
        # the draws' mean: a per-step cost that does not scale with the batch (Adam) favours larger steps
        rates[f"variable_mean_images_{key}"] = float(t[f"variable_{prec}"][:, 0].mean())
        for arm in ("variable", "bucketed"):
            name = f"{arm}_vs_fixed_{key}"
            ratios[name], ratios[name + "_lo"], ratios[name + "_hi"] = rate_ratio(t[f"{arm}_{prec}"], t[f"fixed_{prec}"])
        # sizes above every arm's (2B - 1 at most): the first step at each is a first for the whole process
        fr = mean_ratio_interval(arms.first_vs_repeat(prec, list(range(2 * batch, 2 * batch + new_shapes))))
        name = f"first_vs_repeat_s_{key}"
        ratios[name], ratios[name + "_lo"], ratios[name + "_hi"] = fr
        rows.append([size, prec, cfg.model.layer, batch, rounds, rates[f"fixed_img_s_{key}"],
                     rates[f"variable_img_s_{key}"], rates[f"bucketed_img_s_{key}"],
                     with_interval(tuple(ratios[f"variable_vs_fixed_{key}" + s] for s in ("", "_lo", "_hi"))),
                     with_interval(tuple(ratios[f"bucketed_vs_fixed_{key}" + s] for s in ("", "_lo", "_hi"))),
                     with_interval(fr)])
    if "fp32" in precisions and "bf16" in precisions:
        for arm in ("fixed", "variable"):
            name = f"bf16_vs_fp32_{arm}_{size}px"
            ratios[name], ratios[name + "_lo"], ratios[name + "_hi"] = rate_ratio(t[f"{arm}_bf16"], t[f"{arm}_fp32"])
    return rows, rates, ratios


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default=None, help="image sizes in px (default 96,128,200)")
    ap.add_argument("--batch", type=int, default=None, help="images per fixed step (default 8; --quick: 4)")
    ap.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 8; --quick: 4)")
    ap.add_argument("--new-shapes", type=int, default=None, help="first-vs-repeat shapes (default 4; --quick: 2)")
    ap.add_argument("--precisions", default="auto",
                    help="comma-separated precisions, or auto (default): fp32, and bf16 only where this CPU computes "
                         "it natively (elsewhere bf16 is about 10x slower and its arms would take most of the run)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--loop", action="store_true", help="also the real loop against bare steps (slow)")
    ap.add_argument("--queries", type=int, default=None,
                    help="--loop: training queries per scene, 2 train scenes (default 48; --quick: 8)")
    ap.add_argument("--pairs", type=int, default=None, help="--loop: loop/bare step pairs (default 8; --quick: 4)")
    add_result_args(ap)
    args = ap.parse_args()
    load_before = list(os.getloadavg())
    sizes = [int(s) for s in (args.sizes or "96,128,200").split(",")]
    batch = args.batch or (4 if args.quick else 8)
    rounds = args.rounds or (4 if args.quick else 8)
    new_shapes = args.new_shapes or (2 if args.quick else 4)
    if args.precisions == "auto":
        from covpr.models.precision import native_bf16

        precisions = ["fp32", "bf16"] if native_bf16() else ["fp32"]
        print(f"precisions: {', '.join(precisions)} (auto: bf16 {'is' if len(precisions) > 1 else 'is not'} "
              "native on this CPU)", flush=True)
    else:
        precisions = args.precisions.split(",")
    rows, rates, ratios = [], {}, {}
    for size in sizes:
        r, q, o = measure_shapes(size, precisions, args.preset, batch, rounds, new_shapes)
        rows += r
        rates.update(q)
        ratios.update(o)
        print(markdown_table(SHAPE_HEADERS, r), flush=True)
    loop_rows = []
    if args.loop:
        queries = args.queries or (8 if args.quick else 48)
        pairs = args.pairs or (4 if args.quick else 8)
        for size in sizes:
            with tempfile.TemporaryDirectory() as tmp:
                data = write_synthetic_dataset(Path(tmp) / "d", scenes={"train": 2, "test": 1}, size=size,
                                               queries_per_scene=queries, max_collaborators=1)
                for prec in precisions:
                    row, r, q = measure(data, Path(tmp) / f"run_{prec}", size, prec, args.preset, pairs)
                    loop_rows.append(row)
                    rates.update(r)
                    ratios.update(q)
            if "fp32" in precisions and "bf16" in precisions:
                ratios[f"bf16_vs_fp32_train_{size}px"] = rates[f"loop_epoch_img_s_{size}px_bf16"] / \
                    rates[f"loop_epoch_img_s_{size}px_fp32"]
    cpu = cpu_features()
    print(machine_info(with_torch=True))
    print(f"cpu {cpu}; load average before {load_before}, after {list(os.getloadavg())}")
    print(f"preset {args.preset}; arms interleaved in {rounds} rounds, [95 % bootstrap interval over rounds]; "
          "shared machine: compare ratios within a run")
    print(markdown_table(SHAPE_HEADERS, rows))
    if loop_rows:
        print(markdown_table(LOOP_HEADERS, loop_rows))
    write_results_json(args.json, "train_throughput", rates, ratios, preset=args.preset, batch=batch,
                       rounds=rounds, cpu=cpu, load_average_before=load_before, loop=bool(args.loop))


SHAPE_HEADERS = ["px", "precision", "backbone", "B", "rounds", "fixed img/s", "variable img/s", "bucketed img/s",
                 "variable / fixed", "bucketed / fixed", "first / repeat step time"]
LOOP_HEADERS = ["px", "precision", "backbone", "imgs/step (largest batch / loop mean)", "pairs", "bare train img/s",
                "loop step img/s", "steps / bare", "epoch in steps %", "loop / bare", "cache refresh s",
                "bare infer img/s", "embed / bare (fp32 eval)", "peak RSS MiB"]


def _timed(f) -> float:
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
