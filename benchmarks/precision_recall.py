"""Is bf16 training (``train.precision = "bf16"``) equivalent to fp32 in recall? A paired equivalence test.

Two runs of one config on one dataset, differing only in ``train.precision``: the same seed gives the same
initial weights (checked: the weights after the k-means centroid initialisation, which runs in fp32, must
hash equal before either arm trains), the same data and the same query order. Each arm is then evaluated
in its own precision (the bf16 arm embeds the test split under bf16 autocast, the fp32 arm in fp32;
method ``single``), and per test query group the R@1 hits are paired: ``d_q = hit_bf16(q) - hit_fp32(q)``.
The statistic is mean(d_q) = R@1(bf16) - R@1(fp32) with the project's paired bootstrap interval
(``covpr.evaluation.stats``: buildings then groups when the test split has >= 5 scenes, else groups) and its
exact sign-flip (McNemar) p-value.

With ``--seeds S`` both arms train once per seed (train.seed = 0..S-1) and the difference is the seed-averaged
per-query one, resampled over seeds too (the hierarchical bootstrap of ``covpr.evaluation.stats``).

Verdict (an equivalence test, two one-sided tests at 2.5 % each = the 95 % interval inside the margin):
- ``equivalent``: the interval lies inside +-``--margin`` (default 0.03 = 3 R@1 points) AND at least
  ``--min-groups`` (default 1,000) test groups were evaluated -> bf16 may become the preset's default at
  this image size (together with the speed benchmark, benchmarks/train_throughput.py);
- ``not equivalent``: the interval lies wholly outside the margin;
- ``not decided at this size``: otherwise, including every run with fewer than ``--min-groups`` groups (a
  ``--quick`` run shows that the machinery works; it decides nothing).

Data: ``--data DIR`` (an existing dataset with train and test splits, and a val split for early stopping),
else one is generated: ``gibson_like`` apartments at ``--size`` px with ``--test-queries`` test groups over
``--test-scenes`` scenes (the study-size run), or with ``--quick`` a tiny synthetic dataset
(tests/synthetic_data.py, no GL, seconds). The training config is ``--preset`` (default cpu) at
``data.image_size = --size`` plus ``--set`` overrides.

``--checkpoint CK`` trains nothing: is bf16 *inference* equivalent to fp32 for one trained model? CK is a
checkpoint file, a run folder (its ``checkpoints/best.pt``) or ``covpr-indoor`` (the shipped model, as
``covpr.models.checkpoint.load_checkpoint`` resolves it). The test split of ``--data DIR`` is embedded with
the checkpoint's model at its own image size once in fp32 and once under bf16 autocast (channels_last, as a
bf16 training's model), both through the same evaluation as the training arms, and the same paired analysis
and verdict follow. The report records the checkpoint's and the dataset manifest's sha256, both arms'
per-query hits, each arm's wall seconds and whether bf16 is native on this CPU (where it is not, torch's
reference kernels computed the bf16 arm: slower, the same bf16 rounding). Bad input: one line
``error: ...``, exit 2, nothing written. Usage:

  .venv/bin/python benchmarks/precision_recall.py --quick --json /tmp/pr.json       # minutes: machinery only
  .venv/bin/python benchmarks/precision_recall.py --size 128 --test-queries 1008 --test-scenes 12 \\
      --json docs/results/speed/precision_recall_128px.json                         # the decision at 128 px
  .venv/bin/python benchmarks/precision_recall.py --checkpoint covpr-indoor --data out/gibson_like_128 \\
      --json docs/results/speed/precision_recall_covpr_indoor.json                  # one model, no training
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from common import add_result_args, cpu_features, machine_info, markdown_table, write_results_json  # noqa: E402

from covpr.config import load_config  # noqa: E402
from covpr.data.reader import available_splits, open_split  # noqa: E402
from covpr.data.torch_data import load_split_images  # noqa: E402
from covpr.evaluation.descriptors import Descriptors, embed  # noqa: E402
from covpr.evaluation.evaluate import evaluate_descriptors  # noqa: E402
from covpr.evaluation.stats import Estimate, Resample, gain_estimate, recall_estimate  # noqa: E402
from covpr.models.precision import native_bf16, prepare_model  # noqa: E402
from covpr.training.trainer import CKPT_DIR, Trainer  # noqa: E402

PRECISIONS = ("fp32", "bf16")


def generate_dataset(out: Path, size: int, train_queries: int, test_queries: int, test_scenes: int) -> Path:
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    root = Path(__file__).resolve().parents[1]
    spec = load_spec(root / "datasets" / "gibson_like.toml",
                     [f"camera.width={size}", f"camera.height={size}", "scenes.train=6", "scenes.val=2",
                      f"scenes.test={test_scenes}", f"queries.train={train_queries}", "queries.val=100",
                      f"queries.test={test_queries}"])
    generate(spec, out, workers=min(2, os.cpu_count() or 1))
    return out


def quick_dataset(out: Path, size: int) -> Path:
    from synthetic_data import write_synthetic_dataset

    return write_synthetic_dataset(out, scenes={"train": 2, "val": 1, "test": 5}, size=size, queries_per_scene=12,
                                   max_collaborators=1)


def weights_sha(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def evaluate_in(model: torch.nn.Module, split, images, precision: str, cfg) -> list:
    """Per-query results of method ``single`` with descriptors embedded in ``precision``."""
    e = cfg.eval
    db = embed(model, images.database, e.batch_size, precision).numpy()
    ego = images.agent_index[:, 0]  # (Q,) ego image rows
    agents = torch.zeros(*images.agent_index.shape, db.shape[1])
    agents[:, 0] = embed(model, images.agents, e.batch_size, precision, rows=ego)
    valid = torch.zeros(images.agent_index.shape, dtype=torch.bool)
    valid[:, 0] = True
    desc = Descriptors(db.astype(np.float32), agents.numpy(), valid.numpy())
    res = evaluate_descriptors(desc, split, ["single"], e.ks, e.threshold_m, model.num_clusters, e.reorder_depth)
    return list(res.per_query)


def verdict(g: Estimate, n: int, margin: float, min_groups: int) -> str:
    lo, hi = g.ci95
    if n >= min_groups and -margin < lo and hi < margin:
        return "equivalent"
    if n >= min_groups and (hi < -margin or lo > margin):
        return "not equivalent"
    return "not decided at this size"


def paired_analysis(hits: dict[str, np.ndarray], scenes: list, margin: float, min_groups: int
                    ) -> tuple[Estimate, Estimate, Resample, str]:
    """``hits``: precision -> (S, Q) R@1 hits (0/1) of S seeds over the same Q query groups, ``scenes`` the
    groups' scene (building) ids. -> (bf16 - fp32 difference, fp32 R@1, the resampling, the verdict)."""
    rs = Resample.draw(len(hits["fp32"]), scenes)
    g = gain_estimate(hits["bf16"], hits["fp32"], rs)
    r32 = recall_estimate(hits["fp32"], rs)
    return g, r32, rs, verdict(g, len(scenes), margin, min_groups)


def difference_line(g: Estimate, n: int, margin: float, min_groups: int, v: str) -> str:
    return (f"R@1 bf16 - fp32 = {g.value:+.3f}, 95% paired bootstrap CI [{g.ci95[0]:+.3f}, {g.ci95[1]:+.3f}], "
            f"sign-flip p = {g.p_value:.3g} (n = {n}); margin +-{margin:.3f}, at least {min_groups} groups "
            f"-> {v}")


def difference_dict(g: Estimate, n: int, scenes: list, rs: Resample) -> dict:
    return {"bf16_minus_fp32": g.value, "ci95": list(g.ci95), "p_value": g.p_value, "n": n,
            "scenes": len(set(scenes)), "bootstrap": rs.scheme}


class BadInput(Exception):
    """One line for the user (``error: ...``, exit 2): it names the option."""


def resolve_checkpoint(ck: str):
    """CK as ``--checkpoint`` takes it -> (the checked Checkpoint, the file read)."""
    from covpr.errors import UsageError
    from covpr.models.checkpoint import load_checkpoint

    path = Path(ck)
    if path.is_dir():
        path = path / CKPT_DIR / "best.pt"
        if not path.is_file():
            raise BadInput(f"--checkpoint: {ck} is a folder without {CKPT_DIR}/best.pt (not a run folder?)")
    try:
        c = load_checkpoint(path)
    except UsageError as e:  # CheckpointError, and covpr-indoor missing or failing its hash
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise BadInput(msg if msg.startswith("--checkpoint") else f"--checkpoint: {msg}") from None
    return c, c.path


def checkpoint_main(args: argparse.Namespace) -> int:
    """The ``--checkpoint`` mode: one model, embedded in fp32 and under bf16 autocast, analysed paired."""
    from covpr.errors import CheckpointError, UsageError
    from covpr.models.checkpoint import load_model_state
    from covpr.models.placenet import model_from_config
    from covpr_sim.records import RecordError, sha256_file

    given = [f for f, v in (("--quick", args.quick), ("--size", args.size), ("--epochs", args.epochs),
                            ("--set", args.set), ("--seeds", args.seeds != 1)) if v]
    if given:
        raise BadInput(f"--checkpoint: trains nothing and evaluates at the model's own size; drop {', '.join(given)}")
    if not args.data:
        raise BadInput("--data: --checkpoint needs the dataset whose test split it evaluates")
    ck, ck_path = resolve_checkpoint(args.checkpoint)
    try:
        if "test" not in available_splits(args.data):
            raise BadInput(f"--data: {args.data} has no test split (it has {', '.join(available_splits(args.data)) or 'none'})")
        test = open_split(args.data, "test")
    except RecordError as e:
        raise BadInput(f"--data: {str(e).splitlines()[0]}") from None
    cfg = ck.config
    size = cfg.data.image_size
    model = model_from_config(cfg)
    try:
        load_model_state(model, ck)
    except CheckpointError as e:
        raise BadInput(f"--checkpoint: {e}") from None
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = list(os.getloadavg())
    ck_sha = sha256_file(ck_path)
    t0 = time.perf_counter()
    try:
        test_images = load_split_images(test, size)
    except (RecordError, UsageError, OSError) as e:  # missing or damaged image files, a cache too large
        raise BadInput(f"--data: {str(e).splitlines()[0]}") from None
    decode_s = time.perf_counter() - t0
    models = {"fp32": model, "bf16": prepare_model(copy.deepcopy(model), "bf16")}  # bf16: channels_last
    per_query, wall = {}, {}
    for prec in PRECISIONS:
        t0 = time.perf_counter()
        per_query[prec] = evaluate_in(models[prec], test, test_images, prec, cfg)
        wall[prec] = time.perf_counter() - t0
    ids = [r.query_id for r in per_query["fp32"]]
    scenes = [r.scene_id for r in per_query["fp32"]]
    if [r.query_id for r in per_query["bf16"]] != ids:
        raise SystemExit("the arms' test queries differ in order; the comparison is not paired")
    all_hits = {p: np.array([r.hits for r in per_query[p]], dtype=np.float64) for p in PRECISIONS}  # (Q, len(ks))
    h = {p: all_hits[p][None, :, 0] for p in PRECISIONS}  # (1, Q) R@1 hits
    n = len(ids)
    g, r32, rs, v = paired_analysis(h, scenes, args.margin, args.min_groups)
    ks = list(cfg.eval.ks)
    native = native_bf16()
    kernels = ("native bf16 kernels" if native else
               "torch's reference kernels (no native bf16 on this CPU: slower, the same bf16 rounding)")
    cpu = cpu_features()
    stamp = ck.dataset
    print(machine_info(with_torch=True))
    print(f"cpu {cpu}; load average before {load_before}, after {list(os.getloadavg())}")
    print(f"checkpoint {args.checkpoint} = {ck_path} (sha256 {ck_sha}, epoch {ck.epoch}"
          + (f", trained on {stamp.name} {stamp.manifest_sha256[:12]}" if stamp else "") + ")")
    print(f"dataset {test.manifest.name} at {args.data} (manifest sha256 {test.manifest_sha256}), test split: "
          f"{n} groups in {len(set(scenes))} buildings (bootstrap over {rs.scheme}); single-agent at the model's "
          f"{size} px, images decoded once in {decode_s:.0f} s; no training: one model, two precisions")
    print(f"bf16 arm: autocast bf16, channels_last; bf16 native on this machine: {native} -> computed by {kernels}")
    print(markdown_table(["precision", "wall s", *(f"R@{k}" for k in ks)],
                         [[p, f"{wall[p]:.1f}", *(f"{all_hits[p][:, j].mean():.3f}" for j in range(len(ks)))]
                          for p in PRECISIONS]))
    print(f"R@1 fp32 {r32.value:.3f} [{r32.ci95[0]:.3f}, {r32.ci95[1]:.3f}]; bf16 {h['bf16'].mean():.3f}; "
          f"queries whose R@1 hit differs: {int((h['bf16'] != h['fp32']).sum())} of {n}")
    print(difference_line(g, n, args.margin, args.min_groups, v))
    write_results_json(args.json, "precision_recall", {f"eval_s_{p}": wall[p] for p in PRECISIONS},
                       {"bf16_vs_fp32_eval_time": wall["bf16"] / max(wall["fp32"], 1e-12)},
                       mode="checkpoint", checkpoint=str(args.checkpoint), checkpoint_file=str(ck_path),
                       checkpoint_sha256=ck_sha, checkpoint_epoch=ck.epoch,
                       checkpoint_trained_on=None if stamp is None else {"name": stamp.name,
                                                                          "manifest_sha256": stamp.manifest_sha256},
                       dataset={"path": str(args.data), "name": test.manifest.name,
                                "manifest_sha256": test.manifest_sha256, "split": "test"},
                       image_size=size, cpu=cpu, bf16_native=native, bf16_kernels=kernels,
                       load_average_before=load_before, wall_s=wall, decode_s=decode_s,
                       recall_at_1={p: float(h[p].mean()) for p in PRECISIONS},
                       recall_at_k={p: {str(k): float(all_hits[p][:, j].mean()) for j, k in enumerate(ks)}
                                    for p in PRECISIONS},
                       recall_at_1_fp32=r32.to_dict(),
                       recall_at_1_diff=difference_dict(g, n, scenes, rs),
                       per_query={"query_id": ids, "scene_id": scenes,
                                  "hits_at_1": {p: [int(x) for x in h[p][0]] for p in PRECISIONS}},
                       margin=args.margin, min_groups=args.min_groups, verdict=v)
    return 0


def main(argv: list[str] | None = None) -> int:
    class Parser(argparse.ArgumentParser):
        def error(self, message: str) -> None:  # one line, exit 2 (as the covpr commands)
            self.exit(2, f"error: {message}\n")

    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, metavar="CK",
                    help="train nothing: compare fp32 and bf16 inference of this checkpoint file, run folder "
                         "or covpr-indoor on the test split of --data")
    ap.add_argument("--data", default=None, help="an existing dataset (else one is generated)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--size", type=int, default=None, help="image size in px (default 128; --quick: 32)")
    ap.add_argument("--epochs", type=int, default=None, help="train.epochs (default: the preset's; --quick: 1)")
    ap.add_argument("--train-queries", type=int, default=350, help="generated dataset: training groups")
    ap.add_argument("--test-queries", type=int, default=1008, help="generated dataset: test groups")
    ap.add_argument("--test-scenes", type=int, default=12, help="generated dataset: test apartments")
    ap.add_argument("--margin", type=float, default=0.03, help="equivalence margin on R@1 (default 0.03)")
    ap.add_argument("--min-groups", type=int, default=1000, help="fewest test groups that can decide")
    ap.add_argument("--seeds", type=int, default=1, help="training seeds (train.seed = 0..N-1), paired per seed")
    ap.add_argument("--threads", type=int, default=0, help="train.num_threads (0: torch's default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more config overrides")
    add_result_args(ap)
    args = ap.parse_args(argv)
    if args.checkpoint is not None:
        try:
            return checkpoint_main(args)
        except BadInput as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    size = args.size or (32 if args.quick else 128)
    epochs = args.epochs or (1 if args.quick else None)
    sets = [f"data.image_size={size}", f"train.num_threads={args.threads}", *args.set]
    if epochs:
        sets.append(f"train.epochs={epochs}")
    if args.quick:
        sets += ["train.kmeans_images=20", "train.kmeans_features_per_image=16", "train.max_queries_per_epoch=8",
                 "model.num_clusters=8"]
    load_before = list(os.getloadavg())
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        if args.data:
            data = Path(args.data)
        elif args.quick:
            data = quick_dataset(Path(tmp) / "data", size)
        else:
            data = generate_dataset(Path(tmp) / "data", size, args.train_queries, args.test_queries, args.test_scenes)
        gen_s = time.perf_counter() - t0
        if "test" not in available_splits(data):
            print(f"error: --data: {data} has no test split", file=sys.stderr)
            return 2
        test = open_split(data, "test")
        test_images = load_split_images(test, size)
        rows, rates, init = [], {}, {}
        hits = {p: [] for p in PRECISIONS}  # precision -> per seed (Q, len(ks)) 0/1
        ids = None
        for seed in range(args.seeds):
            for prec in PRECISIONS:
                cfg = load_config(args.preset, [*sets, f"train.seed={seed}", f"train.precision={prec}"])
                t0 = time.perf_counter()
                tr = Trainer(cfg, data, Path(tmp) / f"run_{prec}_{seed}", progress=False)
                init[prec, seed] = weights_sha(tr.model)  # after k-means: what both arms start from
                summary = tr.run()
                train_s = time.perf_counter() - t0
                t0 = time.perf_counter()
                per_query = evaluate_in(tr.model, test, test_images, prec, cfg)
                eval_s = time.perf_counter() - t0
                if ids is None:
                    ids, scenes = [r.query_id for r in per_query], [r.scene_id for r in per_query]
                if [r.query_id for r in per_query] != ids:
                    raise SystemExit("the arms' test queries differ in order; the comparison is not paired")
                hits[prec].append(np.array([r.hits for r in per_query], dtype=np.float64))
                for name, value in (("train_img_s", summary.images_per_s), ("train_s", train_s), ("eval_s", eval_s)):
                    rates[f"{name}_{prec}"] = rates.get(f"{name}_{prec}", 0.0) + value / args.seeds
                rows.append([prec, seed, summary.epochs, summary.stop_reason, summary.train_queries,
                             f"{summary.images_per_s:.1f}", f"{train_s:.0f}", f"{eval_s:.0f}",
                             *(f"{hits[prec][-1][:, j].mean():.3f}" for j in range(len(cfg.eval.ks)))])
            if init["fp32", seed] != init["bf16", seed]:
                raise SystemExit(f"seed {seed}: the two arms did not start from the same weights; not paired")
        h = {p: np.stack(hits[p])[:, :, 0] for p in PRECISIONS}  # (S, Q) R@1 hits
        n = len(ids)
        g, r32, rs, v = paired_analysis(h, scenes, args.margin, args.min_groups)
    cpu = cpu_features()
    print(machine_info(with_torch=True))
    print(f"cpu {cpu}; load average before {load_before}, after {list(os.getloadavg())}")
    print(f"preset {args.preset} at {size} px, single-agent, {n} test groups in {len(set(scenes))} scenes "
          f"(bootstrap over {rs.scheme}), {args.seeds} seed(s); dataset ready in {gen_s:.0f} s; each seed's arms "
          "start from the same weights")
    print(markdown_table(["precision", "seed", "epochs", "stopped", "train queries", "train img/s", "train s", "eval s",
                          *(f"R@{k}" for k in cfg.eval.ks)], rows))
    print(difference_line(g, n, args.margin, args.min_groups, v))
    write_results_json(args.json, "precision_recall", rates,
                       {"bf16_vs_fp32_train": rates["train_img_s_bf16"] / max(rates["train_img_s_fp32"], 1e-12)},
                       preset=args.preset, image_size=size, quick=bool(args.quick), cpu=cpu,
                       load_average_before=load_before, seeds=args.seeds,
                       init_weights_sha256=[init["fp32", s] for s in range(args.seeds)],
                       recall_at_1={p: float(h[p].mean()) for p in PRECISIONS},
                       recall_at_1_fp32=r32.to_dict(),
                       recall_at_1_diff=difference_dict(g, n, scenes, rs),
                       margin=args.margin, min_groups=args.min_groups, verdict=v)
    return 0


if __name__ == "__main__":
    sys.exit(main())
