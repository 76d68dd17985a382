"""The training loop: k-means centroid init, cache refresh, mining, batched triplet steps, validation,
checkpoints and exact resumption.

Run folder::

    RUN/config.toml              the resolved config
    RUN/log.jsonl                one line per step ("step": loss, mining statistics) and per epoch ("epoch":
                                 mean train loss, lr, val_recall@K for every eval.ks K, timings)
    RUN/checkpoints/last.pt      full state after the last completed epoch (what --resume reads)
    RUN/checkpoints/epoch_XXX.pt weights + config after epoch XXX (1-based, 3 digits: epoch_001.pt, ...), one per
                                 epoch run; each is a checkpoint ``covpr eval`` reads
    RUN/checkpoints/best.pt      the epoch with the best validation recall@1
    RUN/metrics.json             validation recall of best.pt (metrics.json format of covpr eval)
    RUN/summary.json             the run so far (rewritten after every epoch): epochs_run, max_epochs, patience,
                                 best_epoch, best_val_recall@1, stopped ("plateau" | "max_epochs" | null while
                                 it can go on), and per epoch its train loss, val recall@K and checkpoint path

Stopping: at most ``train.epochs`` epochs; with ``train.patience = P > 0`` and validation, training stops
after an epoch that leaves P epochs in a row without a val recall@1 above the best ("plateau"). The rule
reads only the epoch count and the best epoch, both in ``last.pt``, so a resumed run stops where an
uninterrupted one would; ``--resume`` may change ``train.epochs`` and ``train.patience`` (a run that stopped
on a plateau goes on only if a larger patience allows it). The learning-rate schedule steps once per epoch
run, as without early stopping.

Steps: by default a step takes the next ``train.batch_size`` queries of the epoch and drops those without a
margin violation (NetVLAD), so its batch changes size from step to step; ``train.fill_steps = true`` keeps
mining until the step has ``batch_size`` violating queries (see covpr/config.py: fixed step shapes without
padding, which BatchNorm in training mode would see).

Validation uses the ``val`` split when the dataset has one, else ``data.val_fraction`` of the train scenes
(at least one, chosen with the seed) are held out from training; with a single train scene and no ``val``
split there is no validation and the last epoch is "best". The validation method is the training fusion
(``single`` for ``none``).

Determinism: everything random draws from one ``numpy.random.Generator`` seeded by ``train.seed`` and from
torch's seeded generator; both states are checkpointed. The descriptor cache is recomputed at the start of
every epoch, so an epoch boundary carries no cache state and ``--resume`` continues exactly. On the CPU every
thread count (torch, MKL, oneDNN, faiss) is pinned to ``train.num_threads`` (0 = torch's default, written to
the log), so two runs with the same config, data and thread count give bit-identical weights; runs with
different thread counts round differently (see :func:`pin_threads`). A run records the sha256 of its
dataset's manifest and ``--resume`` refuses another dataset.

Data-parallel (``torchrun --nproc-per-node N -m covpr train ...``): the same loop on every rank with small
hooks (``self.dist``) that shard the cache embedding and each step's queries, sum gradients, and let rank 0
alone write; see :mod:`covpr.training.distributed`. In one process the hooks are identities.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import faiss
import numpy as np
import torch
from tqdm import tqdm

from covpr_sim.errors import naming
from covpr_sim.records import write_atomic

from ..config import RunConfig, dump_toml
from ..data.ground_truth import TrainingTargets, training_targets
from ..data.reader import DatasetSplit, available_splits, open_split
from ..data.torch_data import SplitImages, load_split_images
from ..errors import CheckpointError, UsageError
from ..evaluation.evaluate import evaluate_model, write_results
from ..models.checkpoint import (
    Checkpoint,
    DatasetStamp,
    check_model_matches,
    load_checkpoint,
    load_model_state,
)
from ..models.placenet import PlaceNet, model_from_config, resolve_device
from ..models.precision import (
    autocast,
    check_precision,
    native_bf16,
    prepare_images,
    prepare_model,
    resolve_precision,
)
from .augment import LightJitter
from .checkpoint import save_checkpoint
from .distributed import SINGLE, DistContext
from .loss import multisimilarity, triplet_loss
from .mining import MinedQuery, mine_query
from .places import PlaceSet, build_places, sample_batch

LOG_JSONL = "log.jsonl"
SUMMARY_JSON = "summary.json"
CKPT_DIR = "checkpoints"
EPOCH_CKPT = "epoch_{epoch:03d}.pt"
"""Per-epoch checkpoint file name in ``RUN/checkpoints`` (``EPOCH_CKPT.format(epoch=3)`` = epoch_003.pt)."""
STOP_REASONS = ("plateau", "max_epochs")


def epoch_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """The per-epoch checkpoints a run has written, in epoch order (for an evaluator sweeping epochs)."""
    return sorted((Path(run_dir) / CKPT_DIR).glob("epoch_[0-9][0-9][0-9]*.pt"),
                  key=lambda p: int(p.stem.split("_", 1)[1]))


@dataclass(frozen=True)
class TrainSummary:
    run_dir: Path
    epochs: int
    best_epoch: int
    best_recall_at_1: float
    train_queries: int
    images_per_s: float
    stop_reason: str = "max_epochs"
    """Why training stopped: "plateau" (train.patience) or "max_epochs"."""


def killed_before_first_epoch(run_dir: Path) -> bool:
    """``run_dir`` holds only what a run writes before its first ``last.pt``: ``config.toml`` (the first file
    written), perhaps ``log.jsonl``, ``checkpoints/`` with ``epoch_001.pt``, ``best.pt`` and temporary files,
    and the validation results, plus the temporary file of any of these that a kill left before its rename
    (a regular file named after it and ending in ``.tmp``: ``config.toml.tmp``, ``metrics.json.tmp``). That
    is a run killed during its first epoch (its checkpoint writes included): nothing to resume, so a new run
    (``covpr train`` without ``--force``) takes the folder over."""
    from ..evaluation.evaluate import METRICS_JSON, METRICS_MD, PER_QUERY_JSONL

    ours = ("config.toml", LOG_JSONL, SUMMARY_JSON, METRICS_JSON, METRICS_MD, PER_QUERY_JSONL)

    def leftover(p: Path, of: tuple[str, ...]) -> bool:  # the temporary file of one of ``of``, left by a kill
        return (p.name.endswith(".tmp") and p.name.lstrip(".").startswith(of) and p.is_file()
                and not p.is_symlink())

    entries = list(run_dir.iterdir())
    names = {p.name for p in entries if not leftover(p, ours)}
    started = "config.toml" in names or any(leftover(p, ("config.toml",)) for p in entries)
    if not started or not names <= {*ours, CKPT_DIR}:
        return False
    ck = run_dir / CKPT_DIR
    if ck.is_symlink() or (ck.exists() and not ck.is_dir()):
        return False
    first = (EPOCH_CKPT.format(epoch=1), "best.pt")
    return not ck.exists() or all(p.is_file() and not p.is_symlink() and (p.name in first or leftover(p, (*first, "last.pt")))
                                  for p in ck.iterdir())


def read_log(path: Path) -> list[tuple[dict[str, Any], str]]:
    """(record, line) of every line of a run's ``log.jsonl``. A torn last line (what a kill or a full disk
    leaves in the middle of a write) is dropped; any other line that is not a JSON object is a
    CheckpointError naming the file and line."""
    if not path.is_file():
        return []
    lines = path.read_text(encoding="utf-8", errors="replace").split("\n")
    out = []
    for i, ln in enumerate(lines):
        if not ln.strip():
            continue
        try:
            rec = json.loads(ln)
        except (ValueError, RecursionError):
            rec = None
        if not isinstance(rec, dict):
            if all(not x.strip() for x in lines[i + 1:]):
                break  # the torn last line
            raise CheckpointError(f"{path}: line {i + 1} is not a JSON object; the log is damaged (start a new run "
                                  "or remove the line)")
        epoch = rec.get("epoch", 0)
        if isinstance(epoch, bool) or not isinstance(epoch, int):
            raise CheckpointError(f"{path}: line {i + 1}: epoch must be an integer, got {epoch!r}")
        out.append((rec, ln))
    return out


def eval_method_for(fusion: str) -> str:
    return "single" if fusion == "none" else fusion


def pin_threads(n: int) -> int:
    """Fix every CPU thread count of a run to ``n`` and return it, so that CPU training is a function of the
    inputs and ``n`` only (bit-identical from run to run at the same ``n``).

    ``torch.set_num_threads`` also switches MKL's dynamic thread adjustment off (``mkl_set_dynamic(0)``;
    left on when it is never called, MKL may change its thread count between calls, and with it the
    summation order), faiss's k-means gets the same count in its own OpenMP runtime (it ignores torch's),
    and torch and oneDNN are told to use deterministic kernels. Results still differ between thread counts:
    oneDNN and MKL split reductions by thread, so 1 and 2 threads round differently.
    """
    torch.set_num_threads(n)
    faiss.omp_set_num_threads(n)
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.mkldnn.deterministic = True
    return n


def split_train_val(root: Path, cfg: RunConfig, rng: np.random.Generator) -> tuple[DatasetSplit, DatasetSplit | None]:
    train = open_split(root, "train")
    if cfg.data.train_scenes:
        train = train.take_scenes(tuple(train.scene_ids[: cfg.data.train_scenes]))
    if "val" in available_splits(root):
        return train, open_split(root, "val")
    scenes = list(train.scene_ids)
    if len(scenes) < 2 or cfg.data.val_fraction == 0:
        return train, None
    n_val = min(len(scenes) - 1, max(1, round(cfg.data.val_fraction * len(scenes))))
    val_ids = tuple(sorted(rng.choice(scenes, size=n_val, replace=False).tolist()))
    return train.take_scenes(tuple(s for s in scenes if s not in val_ids)), train.take_scenes(val_ids)


@torch.no_grad()
def init_centroids(model: PlaceNet, images: torch.Tensor, cfg: RunConfig, rng: np.random.Generator) -> float:
    """k-means (faiss) on L2-normalised local features of sampled database images -> NetVLAD init."""
    t = cfg.train
    n = min(t.kmeans_images, len(images))
    pick = np.sort(rng.choice(len(images), size=n, replace=False))
    model.eval()
    feats = []
    for i in range(0, n, 32):
        f = model.local_features(images[torch.from_numpy(pick[i:i + 32])]).cpu()  # (b, C, h, w)
        f = torch.nn.functional.normalize(f, dim=1).flatten(2).transpose(1, 2)  # (b, hw, C)
        per = min(t.kmeans_features_per_image, f.shape[1])
        for row in f:
            feats.append(row[torch.from_numpy(rng.choice(row.shape[0], size=per, replace=False))])
    model.train()
    x = torch.cat(feats).numpy().astype(np.float32)
    finite = np.isfinite(x).all(axis=1)
    if not finite.all():  # faiss's k-means would fail on them far from the cause, or train on NaN centroids
        raise UsageError(f"model.weights = {cfg.model.weights!r}: the backbone gives NaN or infinite local features "
                         f"({int((~finite).sum())} of {len(x)} sampled for k-means); the weights are unusable (too "
                         "large, or broken): use other weights")
    k = model.num_clusters
    if len(x) < k:
        raise UsageError(f"train.kmeans_images: {len(x)} local features cannot make {k} clusters; sample more")
    km = faiss.Kmeans(x.shape[1], k, niter=t.kmeans_iters, seed=int(rng.integers(2**31 - 1)), verbose=False)
    km.train(x)
    return model.netvlad.init_params(km.centroids, x)


class Trainer:
    """Holds the model, optimiser, data and mining state of one run; :meth:`run` trains to the last epoch."""

    def __init__(self, cfg: RunConfig, data_root: str | os.PathLike, run_dir: str | os.PathLike,
                 resume: bool = False, progress: bool | None = None, dist: DistContext = SINGLE) -> None:
        if cfg.data.image_size == 0:  # the dataset's own size (``covpr train`` resolves it before, and says so)
            from ..config import resolve_image_size

            cfg = resolve_image_size(cfg, data_root)[0]
        self.cfg = cfg
        self.dist = dist  # data-parallel hooks (training/distributed.py); identities in one process
        self.root = Path(data_root)
        self.run_dir = Path(run_dir)
        self.progress = progress if dist.is_main else False
        t = cfg.train
        torch.manual_seed(t.seed)
        self.threads = pin_threads(t.num_threads or torch.get_num_threads())
        self.rng = np.random.default_rng(t.seed)

        self.train_split, self.val_split = self.select_splits()
        self.dataset = DatasetStamp(self.train_split.manifest.name, self.train_split.manifest_sha256)
        self.ckpt_dir = self.run_dir / CKPT_DIR
        resume_from = self._check_resumable() if resume else None  # before the (slow) image loading
        self.targets: TrainingTargets = training_targets(self.train_split, cfg.data.pos_radius_m, cfg.data.neg_radius_m)
        if len(self.targets) == 0:
            raise UsageError(f"{self.root}: no training query has a database frame within data.pos_radius_m = "
                             f"{cfg.data.pos_radius_m} m")
        size = cfg.data.image_size
        self.images: SplitImages = load_split_images(self.train_split, size)
        self.val_images = load_split_images(self.val_split, size) if self.val_split else None
        self.multi = t.fusion != "none"
        self.device = dist.device_for(resolve_device(t.device))
        self.precision = resolve_precision(t.precision, self.device)  # "auto" is decided here, on this machine
        check_precision(self.precision, self.device)
        self.places: PlaceSet | None = None
        if t.recipe == "multisimilarity" and dist.active:  # its steps have no gradient sharing across ranks
            raise UsageError("train.recipe: 'multisimilarity' runs in one process; data-parallel training "
                             "(torchrun) has the triplet recipe only")
        if t.recipe == "multisimilarity":
            self.places = build_places(self.train_split, self.images.agent_index.numpy(), cfg.data.pos_radius_m,
                                       t.max_view_yaw_deg, t.place_anchors)
            if len(self.places) < 2:
                raise UsageError(f"{self.root}: {len(self.places)} training places have another view within "
                                 f"data.pos_radius_m = {cfg.data.pos_radius_m} m and train.max_view_yaw_deg = "
                                 f"{t.max_view_yaw_deg}; the multi-similarity recipe needs at least 2")
            self.ms_loss = multisimilarity(t.ms_alpha, t.ms_beta, t.ms_base, t.ms_epsilon)
        self.jitter = LightJitter() if t.augment == "light" else None
        self.model = model_from_config(cfg, "none" if (resume or t.init_from) else cfg.model.weights).to(self.device)
        if self.precision == "bf16" and not native_bf16(self.device):
            warnings.warn(f"train.precision = 'bf16' on a {self.device.type} without native bfloat16 (no AVX-512 BF16 / "
                          "AMX): its convolutions fall back to reference kernels, about 10x slower than fp32",
                          stacklevel=2)
        scalars = {id(p) for p in self.model.scalar_parameters()}
        groups = [{"params": [p for p in self.model.parameters() if p.requires_grad and id(p) not in scalars]}]
        if scalars:  # srf-learned's gate, GeM's p: their own learning rate (see train.scalar_lr)
            groups.append({"params": self.model.scalar_parameters(), "lr": t.scalar_lr, "weight_decay": 0.0})
        self.optimizer = torch.optim.Adam(groups, lr=t.lr, weight_decay=t.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, t.lr_step_epochs, t.lr_gamma)
        self.hardest = np.full((len(self.targets), t.num_negatives), -1, np.int64)
        self.epoch = 0
        self.cpu_mark = time.process_time()  # an epoch's record carries the CPU seconds (all threads) since
        self.best_recall = -1.0
        self.best_epoch = -1
        self.history: list[dict[str, Any]] = []
        self._steps = (0, 0)  # (epoch, step records logged in it): where a divergence is reported
        if resume_from is not None:
            self._resume(resume_from)
        else:
            if dist.is_main:
                self.ckpt_dir.mkdir(parents=True, exist_ok=True)
                write_atomic(self.run_dir / "config.toml", dump_toml(cfg))
                write_atomic(self.run_dir / LOG_JSONL, "")
            self._log({"event": "start", "threads": self.threads, "torch": torch.__version__,
                       "bf16_native": native_bf16(self.device), "precision": self.precision})
            if t.init_from:
                ck = dist.on_main(load_checkpoint, t.init_from)
                check_model_matches(ck, cfg)
                load_model_state(self.model, ck, fusion_params="init")  # a fusion's own gate starts fresh
                self._log({"event": "init_from", "checkpoint": str(t.init_from), "source_fusion": ck.config.train.fusion})
            elif cfg.model.aggregator == "netvlad":  # GeM needs no data-driven initialisation
                alpha = init_centroids(self.model, self.images.database, cfg, self.rng)
                self._log({"event": "kmeans", "alpha": alpha, "clusters": cfg.model.num_clusters})
        # after the initialisation: the k-means features are then computed in the default memory format for
        # every precision, so an fp32 and a bf16 run of one seed start from identical weights (a paired test)
        prepare_model(self.model, self.precision)
        if dist.active:
            dist.broadcast_model(self.model)
            self._log(dist.describe(t.batch_size, t.lr))

    def select_splits(self) -> tuple[DatasetSplit, DatasetSplit | None]:
        """(train, val) splits of the dataset (a subclass may narrow them, e.g. an ablation's buildings)."""
        return split_train_val(self.root, self.cfg, self.rng)

    # --- state ----------------------------------------------------------------------------------------
    def _check_resumable(self) -> Checkpoint:
        """``last.pt``, checked against this run's dataset and config."""
        path = self.ckpt_dir / "last.pt"
        ck = self.dist.on_main(load_checkpoint, path)
        if ck.dataset is None:
            raise CheckpointError(f"{path}: records no dataset hash (written by an older covpr); start a new run")
        if ck.dataset.manifest_sha256 != self.dataset.manifest_sha256:
            raise CheckpointError(f"--data: {self.root} (dataset {self.dataset.name!r}, manifest sha256 "
                                  f"{self.dataset.manifest_sha256[:12]}) is not the dataset this run was trained on "
                                  f"({ck.dataset.name!r}, {ck.dataset.manifest_sha256[:12]}); resume with that "
                                  "dataset or start a new run")
        a, b = dict(ck.config.__dict__), dict(self.cfg.__dict__)
        for section in ("model", "data", "train", "eval"):
            sa, sb = a[section].__dict__, b[section].__dict__
            for key in sa:
                if key not in ("epochs", "patience") and sa[key] != sb[key]:
                    raise CheckpointError(f"{path}: {section}.{key} is {sa[key]!r} in the run but {sb[key]!r} "
                                          "in the config; resume with the run's config.toml")
        return ck

    def _resume(self, ck: Checkpoint) -> None:
        path = ck.path
        load_model_state(self.model, ck)
        st = ck.train_state
        if st is None:
            raise CheckpointError(f"{path}: holds no training state to resume from")
        try:  # the types were checked on loading; these fail when the contents do not fit this run
            self.optimizer.load_state_dict(st["optimizer"])
            self.scheduler.load_state_dict(st["scheduler"])
            torch.set_rng_state(st["torch_rng"])
            self.rng.bit_generator.state = json.loads(st["numpy_rng"])
        except (KeyError, ValueError, TypeError, RuntimeError) as e:
            raise CheckpointError(f"{path}: its training state does not fit this run ({type(e).__name__})") from None
        self.hardest = st["hardest"].numpy().copy()
        if self.hardest.shape != (len(self.targets), self.cfg.train.num_negatives):
            raise CheckpointError(f"{path}: mining state does not match this dataset's training queries")
        ndb = len(self.train_split.database)
        if self.hardest.size and not ((self.hardest >= -1) & (self.hardest < ndb)).all():
            raise CheckpointError(f"{path}: train_state.hardest holds database indices outside -1..{ndb - 1} (this "
                                  f"dataset has {ndb} database frames); resume with the run's dataset or start a "
                                  "new run")
        self.epoch, self.best_recall, self.best_epoch, self.history = ck.epoch, ck.best_recall, ck.best_epoch, ck.history
        log = self.run_dir / LOG_JSONL
        previous = 1
        if self.dist.is_main:
            keep = []
            for n, (rec, ln) in enumerate(read_log(log), 1):
                if rec.get("epoch", 0) <= self.epoch:
                    keep.append(ln)
                    if rec.get("event") == "start":
                        previous = 1
                    elif rec.get("event") in ("distributed", "resume"):
                        ws = rec.get("world_size", previous)
                        if isinstance(ws, bool) or not isinstance(ws, int) or ws < 1:
                            raise CheckpointError(f"{log}: record {n} ({rec.get('event')}): world_size must be an "
                                                  f"integer >= 1, got {ws!r}; the log is damaged (start a new run or "
                                                  "fix the line)")
                        previous = ws
            write_atomic(log, "".join(ln + "\n" for ln in keep))  # drop the killed epoch's partial lines
            write_atomic(self.run_dir / "config.toml", dump_toml(self.cfg))
        rec: dict[str, Any] = {"event": "resume", "epoch": self.epoch, "world_size": self.dist.world_size}
        if previous != self.dist.world_size:  # allowed (the global batch is kept), but not bit-identical
            rec["previous_world_size"] = previous
        self._log(rec)

    def _train_state(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "torch_rng": torch.get_rng_state(), "numpy_rng": json.dumps(self.rng.bit_generator.state),
                "hardest": torch.from_numpy(self.hardest.copy())}

    def _log(self, rec: dict[str, Any], epoch: int | None = None) -> None:
        """One JSON line; ``epoch`` is the 1-based epoch a step belongs to (0 = before training). A step record
        whose loss is not finite stops the run on every rank (:meth:`_diverged`) instead of being logged."""
        e = self.epoch if epoch is None else epoch
        if rec.get("event") == "step":  # every recipe logs each step: one place to catch a divergence
            self._steps = (e, self._steps[1] + 1 if self._steps[0] == e else 1)
            loss = rec.get("loss")
            if isinstance(loss, float) and not math.isfinite(loss):  # the reduced loss: the same on every rank
                self._diverged(f"the loss is {loss}")
        if not self.dist.is_main:
            return
        try:  # the log stays JSON: a bare NaN is not
            line = json.dumps({"epoch": e, **rec}, allow_nan=False)
        except ValueError:
            raise UsageError(f"{self.run_dir / LOG_JSONL}: the {rec.get('event')!r} record of epoch {e} holds NaN or "
                             "infinity; training stopped (lower train.lr or check model.weights)") from None
        with naming(self.run_dir / LOG_JSONL), open(self.run_dir / LOG_JSONL, "a", encoding="utf-8") as f:
            f.write(line + "\n")

    def _diverged(self, what: str) -> None:
        """Stop a diverged run: a log line saying where, then a UsageError (one ``error:`` line, exit 2) naming
        the epoch and step. Nothing of the epoch is checkpointed, so ``last.pt`` stays the last finite state."""
        e, step = self.epoch + 1, self._steps[1] if self._steps[0] == self.epoch + 1 else 0
        if self.dist.is_main:
            with naming(self.run_dir / LOG_JSONL), open(self.run_dir / LOG_JSONL, "a", encoding="utf-8") as f:
                f.write(json.dumps({"epoch": e, "event": "diverged", "step": step, "reason": what}) + "\n")
        last = f"checkpoints/last.pt holds epoch {self.epoch}" if self.epoch else "no epoch was completed"
        raise UsageError(f"training diverged at epoch {e}, step {step}: {what}; nothing of epoch {e} was saved "
                         f"({last}); lower train.lr or check model.weights")

    # --- one epoch ------------------------------------------------------------------------------------
    def refresh_cache(self) -> tuple[np.ndarray, np.ndarray]:
        """(Ndb, D) database and (Qt, D) training-query descriptors (fused with the training fusion)."""
        bs, p = self.cfg.eval.batch_size, self.precision
        db = self.dist.embed(self.model, self.images.database, bs, p)
        qidx = self.images.agent_index[torch.from_numpy(self.targets.query_index)]  # (Qt, N_max+1)
        if not self.multi:
            q = self.dist.embed(self.model, self.images.agents, bs, p, rows=qidx[:, 0])
        else:
            valid = qidx >= 0
            flat = self.dist.embed(self.model, self.images.agents, bs, p, rows=qidx[valid])
            agents = torch.zeros(*qidx.shape, db.shape[1])
            agents[valid] = flat
            with torch.no_grad():
                q = self.model.fuse_agents(agents, valid)
        return db.numpy(), q.numpy()

    def gather_images(self, agent_rows: torch.Tensor, db_rows: torch.Tensor) -> torch.Tensor:
        """(na,) agent rows + (nd,) database rows -> one (na + nd, 3, S, S) uint8 batch, gathered straight
        into one buffer (no per-part copies and concatenation), in the precision's memory format."""
        a, d = self.images.agents, self.images.database
        out = torch.empty((len(agent_rows) + len(db_rows), *a.shape[1:]), dtype=torch.uint8)
        torch.index_select(a, 0, agent_rows, out=out[:len(agent_rows)])
        torch.index_select(d, 0, db_rows, out=out[len(agent_rows):])
        return prepare_images(out, self.precision)

    def jittered(self, imgs: torch.Tensor) -> torch.Tensor:
        """``train.augment = "light"``: each image of a batch its own light (a query and its database images
        differ, as under the generator's light change); seeded from the run's generator, so a resumed epoch
        draws the same. Without augmentation the batch itself."""
        if self.jitter is None:
            return imgs
        gen = torch.Generator().manual_seed(int(self.rng.integers(2**62)))
        return prepare_images(self.jitter(imgs, gen), self.precision)

    def mine(self, i: int, db_cache: np.ndarray, q_cache: np.ndarray) -> MinedQuery:
        """Mine training query ``i`` against the cache and remember its hardest negatives."""
        t = self.cfg.train
        m = mine_query(q_cache[i], db_cache, self.targets.positives[i], self.targets.non_negatives[i],
                       self.hardest[i], t.num_negatives, t.neg_pool_size, t.margin, self.rng)
        self.hardest[i] = m.negatives
        return m

    @staticmethod
    def mining_stats(mined: list[tuple[int, MinedQuery]]) -> dict[str, Any]:
        return {"queries": len(mined), "violating_frac": float(np.mean([m.any_violating for _, m in mined])),
                "d_pos": float(np.mean([m.d_pos for _, m in mined])),
                "d_neg": float(np.mean([m.d_neg.mean() for _, m in mined]))}

    def train_step(self, batch: np.ndarray, db_cache: np.ndarray, q_cache: np.ndarray) -> dict[str, Any]:
        """Mine the queries ``batch`` and step on those that violate the margin (NetVLAD protocol)."""
        mined = [(i, self.mine(i, db_cache, q_cache)) for i in batch]
        use = [(i, m) for i, m in mined if m.any_violating]  # NetVLAD: queries without a violation are skipped
        return self.step_on(use, self.mining_stats(mined))

    def filled_step(self, order: np.ndarray, db_cache: np.ndarray, q_cache: np.ndarray) -> tuple[int, dict[str, Any]]:
        """``train.fill_steps``: mine ``order`` (the epoch's remaining queries) in turn until ``batch_size`` of
        them violate the margin, step on those; returns (queries mined, step record)."""
        mined, use = [], []
        for i in order:
            m = self.mine(int(i), db_cache, q_cache)
            mined.append((int(i), m))
            if m.any_violating:
                use.append((int(i), m))
                if len(use) == self.cfg.train.batch_size:
                    break
        return len(mined), self.step_on(use, self.mining_stats(mined))

    def step_on(self, use: list[tuple[int, MinedQuery]], stats: dict[str, Any]) -> dict[str, Any]:
        """One optimiser step on the mined queries ``use`` (all of them violate the margin)."""
        t = self.cfg.train
        if not use:
            return {**stats, "loss": 0.0, "images": 0}
        use, weight = self.dist.share(use)  # this rank's slice and its share of the global batch
        b = len(use)
        qrows = self.images.agent_index[torch.from_numpy(self.targets.query_index[[i for i, _ in use]])]
        if not self.multi:
            qrows = qrows[:, :1]
        valid = qrows >= 0  # (b, A)
        db_rows = torch.from_numpy(np.stack([np.concatenate([[m.positive], m.negatives]) for _, m in use]))  # (b, 1+M)
        na = int(valid.sum())
        imgs = self.jittered(self.gather_images(qrows[valid], db_rows.flatten()))
        with autocast(self.precision, self.device):
            desc = self.model(imgs).float()  # one batched forward of agents + positives + negatives
        valid = valid.to(desc.device)
        agents = desc.new_zeros(*valid.shape, desc.shape[1])
        agents[valid] = desc[:na]
        query = self.model.fuse_agents(agents, valid) if self.multi else agents[:, 0]
        rest = desc[na:].reshape(b, 1 + t.num_negatives, -1)
        loss = self.dist.scale(triplet_loss(query, rest[:, 0], rest[:, 1:], t.margin), weight)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        loss_sum, n_img = self.dist.reduce_step(self.model, weight, float(loss.detach()), len(imgs) * (weight > 0))
        self.optimizer.step()
        return {**stats, "loss": loss_sum, "images": int(n_img)}

    def validate(self) -> float:
        if self.val_split is None:
            return float("nan")
        method = eval_method_for(self.cfg.train.fusion)
        e = self.cfg.eval
        res, _ = evaluate_model(self.model, self.val_split, [method], self.cfg.data.image_size, e.ks, e.threshold_m,
                                e.batch_size, e.reorder_depth, self.val_images)
        self.last_val = res
        return res.recall[method][1]

    def places_step(self, order: np.ndarray, pos: int) -> tuple[int, dict[str, Any]]:
        """``train.recipe = "multisimilarity"``: one step on a batch of places taken from ``order[pos:]``
        (covpr.training.places), mined and weighted in the batch; returns (new position, step record)."""
        t = self.cfg.train
        batch, pos = sample_batch(self.places, order, pos, t.places_per_batch, t.views_per_place,
                                  self.cfg.data.neg_radius_m, self.rng, t.places_per_scene)
        if len(np.unique(batch.labels)) < 2:  # the epoch's tail: nothing to contrast
            return pos, {"loss": 0.0, "images": 0, "places": int(len(batch.anchor_rows)), "pairs": 0}
        anchors, db = torch.from_numpy(batch.anchor_rows), torch.from_numpy(batch.db_rows)
        if self.places.anchor_kind == "database":  # every image of the batch is a database frame
            anchors, db = anchors[:0], torch.cat([anchors, db])
        imgs = self.jittered(self.gather_images(anchors, db))
        with autocast(self.precision, self.device):
            desc = self.model(imgs).float()  # (n, D) unit descriptors
        labels = torch.from_numpy(batch.labels).to(desc.device)
        loss, pairs = self.ms_loss(desc, labels)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return pos, {"loss": float(loss.detach()), "images": len(imgs), "places": int(len(batch.anchor_rows)),
                     "pairs": pairs}

    def run_places_epoch(self) -> tuple[float, list[float], int, float]:
        """One epoch of the multi-similarity recipe: (0 cache seconds, step losses, images, step seconds)."""
        t = self.cfg.train
        steps = t.steps_per_epoch or max(1, len(self.places) // t.places_per_batch)
        order, pos = self.rng.permutation(len(self.places)), 0
        losses, n_img, train_time = [], 0, 0.0
        bar = tqdm(total=steps, desc=f"epoch {self.epoch + 1}/{t.epochs}", unit="step",
                   disable=self.progress is False if self.progress is not None else None, leave=False)
        for _ in range(steps):
            if pos >= len(order) - 1:  # a new pass over the places
                order, pos = self.rng.permutation(len(self.places)), 0
            t0 = time.perf_counter()
            pos, st = self.places_step(order, pos)
            train_time += time.perf_counter() - t0
            n_img += st["images"]
            losses.append(st["loss"])
            self._log(epoch=self.epoch + 1, rec={"event": "step", "lr": self.optimizer.param_groups[0]["lr"], **st})
            bar.update(1)
            bar.set_postfix(loss=f"{st['loss']:.4f}")
        bar.close()
        return 0.0, losses, n_img, train_time

    def run_epoch(self) -> dict[str, Any]:
        t = self.cfg.train
        if self.places is not None:
            start = time.perf_counter()
            cache_time, losses, n_img, train_time = self.run_places_epoch()
            viol: list[float] = []
            return self.end_epoch(start, losses, viol, n_img, cache_time, train_time)
        order = self.rng.permutation(len(self.targets))
        if t.max_queries_per_epoch:
            order = order[: t.max_queries_per_epoch]
        start = time.perf_counter()
        db_cache, q_cache = self.refresh_cache()
        cache_time = time.perf_counter() - start
        since, n_img, losses, viol, train_time, pos = 0, 0, [], [], 0.0, 0
        bar = tqdm(total=len(order), desc=f"epoch {self.epoch + 1}/{t.epochs}", unit="query",
                   disable=self.progress is False if self.progress is not None else None, leave=False)
        while pos < len(order):
            if since >= t.cache_refresh_queries:
                t0 = time.perf_counter()
                db_cache, q_cache = self.refresh_cache()
                cache_time += time.perf_counter() - t0
                since = 0
            t0 = time.perf_counter()
            if t.fill_steps:
                n_q, st = self.filled_step(order[pos:], db_cache, q_cache)
            else:
                batch = order[pos:pos + t.batch_size]
                n_q, st = len(batch), self.train_step(batch, db_cache, q_cache)
            train_time += time.perf_counter() - t0
            pos += n_q
            since += n_q
            bar.update(n_q)
            n_img += st["images"]
            losses.append(st["loss"])
            viol.append(st["violating_frac"])
            self._log(epoch=self.epoch + 1, rec={"event": "step", "lr": self.optimizer.param_groups[0]["lr"], **st})
            bar.set_postfix(loss=f"{st['loss']:.4f}", viol=f"{st['violating_frac']:.2f}")
        bar.close()
        return self.end_epoch(start, losses, viol, n_img, cache_time, train_time)

    def end_epoch(self, start: float, losses: list[float], viol: list[float], n_img: int, cache_time: float,
                  train_time: float) -> dict[str, Any]:
        """Schedule, validation, the epoch's record and its checkpoints (both recipes)."""
        lr = self.optimizer.param_groups[0]["lr"]  # this epoch's (the scheduler steps at its end)
        bad = [k for k, v in self.model.state_dict().items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
        if bad:  # a finite last loss, then an overflowing update: such weights are never checkpointed
            self._diverged(f"after its last step the weights {bad[0]!r}"
                           f"{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''} hold NaN or infinite values")
        self.scheduler.step()
        elapsed = time.perf_counter() - start
        self.epoch += 1
        self.last_val = None
        r1 = self.dist.on_main(self.validate)
        # a validated epoch improves on a better recall only; without validation (the dataset has none) best.pt
        # follows the last epoch, and an epoch without validation never replaces a validated best
        improved = r1 > self.best_recall if not math.isnan(r1) else self.best_recall < 0
        if improved:
            self.best_recall, self.best_epoch = (r1 if not math.isnan(r1) else self.best_recall), self.epoch
        rec = {"event": "epoch", "loss": float(np.mean(losses)) if losses else 0.0,
               "violating_frac": float(np.mean(viol)) if viol else 0.0, "lr": lr, **self._val_recalls(r1),
               "images": n_img, "seconds": elapsed, "images_per_s": n_img / max(elapsed, 1e-9),
               "cache_seconds": cache_time, "step_seconds": train_time,
               "cpu_seconds": time.process_time() - self.cpu_mark}
        self.cpu_mark = time.process_time()
        self.history.append(rec)
        self._log(rec)
        if not self.dist.is_main:
            return rec
        save_checkpoint(self.ckpt_dir / EPOCH_CKPT.format(epoch=self.epoch), self.cfg, self.model, self.epoch,
                        self.best_recall, self.best_epoch, self.history, self.dataset)
        if improved:
            save_checkpoint(self.ckpt_dir / "best.pt", self.cfg, self.model, self.epoch, self.best_recall,
                            self.best_epoch, self.history, self.dataset)
            if self.val_split is not None:
                write_results(self.run_dir, self.last_val,
                              {"split": self.val_split.split, "train_fusion": self.cfg.train.fusion,
                               "epoch": self.epoch, "checkpoint": f"{CKPT_DIR}/best.pt"},
                              title=f"validation, epoch {self.epoch}")
        # last.pt is written last: its presence means the epoch (and best.pt) is complete
        save_checkpoint(self.ckpt_dir / "last.pt", self.cfg, self.model, self.epoch, self.best_recall,
                        self.best_epoch, self.history, self.dataset, self._train_state())
        self.write_summary()  # after last.pt: a resumed run rewrites it from the same state
        return rec

    def _val_recalls(self, r1: float) -> dict[str, float | None]:
        """``val_recall@K`` for every eval.ks K (None without validation) for the epoch record."""
        ks = self.cfg.eval.ks
        if math.isnan(r1):
            return {f"val_recall@{k}": None for k in sorted({1, *ks})}
        res = self.last_val.recall[eval_method_for(self.cfg.train.fusion)] if self.last_val is not None else {}
        return {"val_recall@1": r1, **{f"val_recall@{k}": res.get(k) for k in ks if k != 1}}

    def stop_reason(self) -> str | None:
        """"plateau" when train.patience epochs in a row brought no validation improvement over the best
        epoch, "max_epochs" at train.epochs, else None (train on)."""
        t = self.cfg.train
        if t.patience and self.val_split is not None and self.best_epoch > 0 and self.best_recall >= 0 \
                and self.epoch - self.reference_epoch() >= t.patience:
            return "plateau"
        return "max_epochs" if self.epoch >= t.epochs else None

    def reference_epoch(self) -> int:
        """The last epoch whose val recall@1 beat every earlier one by more than ``train.min_delta`` (with
        0, the best epoch): patience counts the epochs since. Read from the history, so a resumed run agrees."""
        delta, ref, best = self.cfg.train.min_delta, self.best_epoch, -1.0
        if delta == 0:
            return ref
        for e, h in enumerate(self.history, 1):
            r = h.get("val_recall@1")
            if r is not None and r > best + delta:
                ref, best = e, r
        return ref

    def write_summary(self) -> None:
        """RUN/summary.json (module docstring) from the checkpointed state: the same after a resume."""
        if not self.dist.is_main:
            return
        t = self.cfg.train
        epochs = [{"epoch": e, "loss": h["loss"], "lr": h.get("lr"),
                   **{k: v for k, v in h.items() if k.startswith("val_recall@")},
                   "checkpoint": f"{CKPT_DIR}/{EPOCH_CKPT.format(epoch=e)}"} for e, h in enumerate(self.history, 1)]
        doc = {"epochs_run": self.epoch, "max_epochs": t.epochs, "patience": t.patience,
               "validation": self.val_split.split if self.val_split is not None else None,
               "best_epoch": self.best_epoch, "best_val_recall@1": self.best_recall if self.best_recall >= 0 else None,
               "stopped": self.stop_reason(), "best_checkpoint": f"{CKPT_DIR}/best.pt",
               "last_checkpoint": f"{CKPT_DIR}/last.pt", "epochs": epochs}
        write_atomic(self.run_dir / SUMMARY_JSON, json.dumps(doc, indent=2) + "\n")

    def run(self) -> TrainSummary:
        """Train until :meth:`stop_reason` says stop (a plateau or train.epochs), then write the summary."""
        recs = []
        while self.stop_reason() is None:
            recs.append(self.run_epoch())
        reason = self.stop_reason()
        if not recs:  # resumed past its end (e.g. with a smaller patience): the summary records why
            self.write_summary()
        self._log({"event": "stop", "reason": reason, "epochs_run": self.epoch, "best_epoch": self.best_epoch})
        ips = float(np.mean([r["images_per_s"] for r in recs])) if recs else 0.0
        return TrainSummary(self.run_dir, self.epoch, self.best_epoch, self.best_recall, len(self.targets), ips,
                            reason)


def train(cfg: RunConfig, data_root: str | os.PathLike, run_dir: str | os.PathLike, resume: bool = False,
          progress: bool | None = None, dist: DistContext = SINGLE) -> TrainSummary:
    """Train ``cfg`` on ``data_root`` into ``run_dir`` (see the module docstring for the folder layout);
    ``dist``: this process's rank in a torchrun data-parallel run (:mod:`covpr.training.distributed`)."""
    return Trainer(cfg, data_root, run_dir, resume=resume, progress=progress, dist=dist).run()
