"""Data-parallel training with ``torch.distributed``, launched by ``torchrun`` (gloo on CPU, NCCL on GPUs).

``torchrun --nproc-per-node N -m covpr train CONFIG --data DIR --out RUN`` starts N ranks (``--nnodes`` /
``--rdzv-endpoint`` across machines); :func:`init_from_env` reads torchrun's environment. Without it, or
with one rank, :data:`SINGLE` is used and every hook below is the identity, so a one-process run is the same
code with the same bits as before.

What each rank does, per training step of ``train.batch_size`` queries (the **global** batch: it is the
same whatever N is, so ``train.lr`` needs no scaling and N ranks follow the one-process recipe):

- mining: every rank mines the whole global batch from the same cache with the same generator, so mining
  state (``hardest``), the numpy generator and the chosen queries stay identical on all ranks (mining is a
  small part of a step: nearest neighbours on cached descriptors, no network);
- forward/backward: rank r takes the r-th contiguous slice of the queries that violate the margin, weights
  its mean loss by its share of them (``b_r / b``) and one ``all_reduce`` sums the gradients, so the update
  is the gradient of the global batch's mean loss. When there are fewer such queries than ranks, a rank
  without one reruns the last query with weight 0 (every rank must take part in the collective);
- BatchNorm: **per-rank batch statistics** (``SyncBatchNorm`` has no CPU kernel, and one behaviour on CPU
  and GPU keeps runs comparable). A step's gradient therefore equals the one-process gradient on the
  concatenated batch exactly when BatchNorm uses running statistics, and up to the batch-statistics effect
  otherwise. The running statistics are averaged over ranks, weighted by their share, in the same
  ``all_reduce``, so every rank keeps identical weights and buffers;
- hard-negative cache: each rank embeds a contiguous run of whole ``eval.batch_size`` batches of the
  database and of the training queries, and ``all_gather`` rebuilds the full cache on every rank;
- writing: only rank 0 writes (config, ``log.jsonl``, checkpoints, metrics) and validates; it broadcasts
  the validation recall. ``--resume`` and ``train.init_from`` read their checkpoint on rank 0, which
  broadcasts it, so other nodes need the dataset but not the run folder.

Weights are broadcast from rank 0 after initialisation; from then on identical gradients keep them equal.
"""

from __future__ import annotations

import datetime
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

from ..evaluation.descriptors import embed as _embed

T = TypeVar("T")
BN_STATS = ("running_mean", "running_var")


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in a data-parallel run. rank 0 is the one that writes."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str = ""
    """"gloo" (CPU) or "nccl" (GPU); "" for one process."""

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    # --- setup ------------------------------------------------------------------------------------
    def device_for(self, device: torch.device) -> torch.device:
        """The device of this rank: ``cuda:<local rank>`` on GPUs, else ``device`` itself."""
        if self.active and device.type == "cuda":
            return torch.device("cuda", self.local_rank)
        return device

    def describe(self, global_batch: int, lr: float) -> dict[str, Any]:
        """The log line of a data-parallel run: ranks, backend, global and per-rank batch, learning rate."""
        return {"event": "distributed", "world_size": self.world_size, "backend": self.backend,
                "global_batch": global_batch, "per_rank_batch": math.ceil(global_batch / self.world_size),
                "lr": lr, "lr_note": "train.batch_size is the global batch (split over ranks), so lr is unscaled",
                "batchnorm": "per-rank batch statistics; running statistics averaged over ranks"}

    def close(self, wait: bool = True) -> None:
        """Leave the process group; ``wait``: first wait for every rank (rank 0 may still be writing)."""
        if self.active and torch.distributed.is_initialized():
            if wait:
                torch.distributed.barrier()
            torch.distributed.destroy_process_group()

    # --- rank 0 decides ---------------------------------------------------------------------------
    def on_main(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on rank 0, its result (or its exception, re-raised) on every rank."""
        if not self.active:
            return fn(*args)
        box: list[Any] = [None]
        if self.is_main:
            try:
                box[0] = (fn(*args), None)
            except Exception as e:  # noqa: BLE001  (re-raised on every rank below)
                box[0] = (None, e)
        torch.distributed.broadcast_object_list(box, src=0, device=self._comm_device())
        result, error = box[0]
        if error is not None:
            raise error
        return result

    def broadcast_model(self, model: torch.nn.Module) -> None:
        """Rank 0's parameters and buffers on every rank (as DistributedDataParallel does at wrap time)."""
        if not self.active:
            return
        with torch.no_grad():
            for t in [*model.parameters(), *model.buffers()]:
                buf = t.data.contiguous()  # channels_last weights (bf16 precision) are not contiguous
                torch.distributed.broadcast(buf, src=0)
                if buf.data_ptr() != t.data.data_ptr():
                    t.data.copy_(buf)

    # --- one training step ------------------------------------------------------------------------
    def share(self, items: Sequence[T]) -> tuple[list[T], float]:
        """This rank's contiguous slice of the step's queries and its weight ``len(slice) / len(items)``;
        an empty slice becomes the last item with weight 0 (module docstring)."""
        if not self.active:
            return list(items), 1.0
        bounds = np.linspace(0, len(items), self.world_size + 1).round().astype(int)
        mine = list(items[bounds[self.rank]:bounds[self.rank + 1]])
        if not mine:
            return [items[-1]], 0.0
        return mine, len(mine) / len(items)

    def scale(self, loss: torch.Tensor, weight: float) -> torch.Tensor:
        return loss * weight if self.active else loss

    def reduce_step(self, model: torch.nn.Module, weight: float, *scalars: float) -> tuple[float, ...]:
        """After ``backward``: sum gradients and ``scalars`` over ranks and average the BatchNorm running
        statistics (weighted by ``weight``), in one ``all_reduce``. Returns the summed scalars."""
        if not self.active:
            return scalars
        params = [p for p in model.parameters() if p.requires_grad]
        stats = [b for name, b in model.named_buffers() if name.rsplit(".", 1)[-1] in BN_STATS]
        parts = [p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), device=p.device)
                 for p in params]
        parts += [b.reshape(-1) * weight for b in stats]
        parts.append(torch.tensor(scalars, dtype=torch.float32, device=params[0].device))
        flat = torch.cat([x.float() for x in parts])
        torch.distributed.all_reduce(flat)
        at = 0
        for p in params:
            chunk = flat[at:at + p.numel()].view_as(p).to(p.dtype)
            if p.grad is None:
                p.grad = chunk.clone()
            else:
                p.grad.copy_(chunk)
            at += p.numel()
        for b in stats:
            b.data.copy_(flat[at:at + b.numel()].view_as(b))
            at += b.numel()
        return tuple(float(x) for x in flat[at:].tolist())

    # --- the hard-negative cache ------------------------------------------------------------------
    def embed(self, model: torch.nn.Module, images: torch.Tensor, batch_size: int, precision: str = "fp32",
              rows: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`covpr.evaluation.descriptors.embed` ((M, D) float32 on CPU, M = len(rows or images)), each
        rank embedding its run of whole batches (so each batch is the one a single process would embed) and
        all ranks gathering them."""
        if not self.active:
            return _embed(model, images, batch_size, precision, rows=rows)
        n = len(images) if rows is None else len(rows)
        batches = math.ceil(n / batch_size)
        cut = np.linspace(0, batches, self.world_size + 1).round().astype(int)
        spans = [(min(a * batch_size, n), min(b * batch_size, n)) for a, b in zip(cut[:-1], cut[1:], strict=True)]
        lo, hi = spans[self.rank]
        if rows is None:
            mine = _embed(model, images[lo:hi], batch_size, precision)  # (hi - lo, D)
        else:
            mine = _embed(model, images, batch_size, precision, rows=rows[lo:hi])
        most = max(b - a for a, b in spans)
        dev = self._comm_device()
        padded = torch.zeros(most, model.output_dim, device=dev)
        padded[: hi - lo] = mine.to(dev)
        gathered = [torch.empty_like(padded) for _ in range(self.world_size)]
        torch.distributed.all_gather(gathered, padded)
        return torch.cat([g[: b - a].cpu() for g, (a, b) in zip(gathered, spans, strict=True)])

    def _comm_device(self) -> torch.device:
        return torch.device("cuda", self.local_rank) if self.backend == "nccl" else torch.device("cpu")


SINGLE = DistContext()
"""One process: no process group, every hook the identity."""


def init_from_env(device: torch.device, timeout_min: float = 30.0) -> DistContext:
    """Join the process group torchrun describes (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR``);
    :data:`SINGLE` when not launched by torchrun or with one rank. NCCL when ``device`` is CUDA, else gloo."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return SINGLE
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    from covpr_sim.commands._common import die_with_parent

    die_with_parent()  # a killed torchrun agent takes its ranks with it instead of leaving them training
    backend = "nccl" if device.type == "cuda" else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend, timeout=datetime.timedelta(minutes=timeout_min))
    return DistContext(rank, world, local, backend)
