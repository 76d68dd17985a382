"""The first training step's gradients, in one process or (run under torchrun) data-parallel.

Used by ``test_scale_ddp.py``: ``python -m torch.distributed.run --nproc-per-node 2 tests/ddp_first_step.py
DATA RUN OUT.pt [--set ...]`` writes rank 0's gradients (already summed over ranks) to ``OUT.pt``; the test
computes the one-process reference with :func:`first_step_gradients` and compares them.
"""

from __future__ import annotations

import sys

import torch

from covpr.config import load_config
from covpr.training.distributed import SINGLE, DistContext, init_from_env
from covpr.training.trainer import Trainer


class FrozenBatchNormTrainer(Trainer):
    """BatchNorm on running statistics during the step: the one case where the per-rank forward passes and
    the one-process forward on the concatenated batch must give the same gradient (BatchNorm in training
    mode uses per-rank batch statistics by design, see covpr/training/distributed.py)."""

    def train_step(self, *args):
        for m in self.model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()
        return super().train_step(*args)


def first_step_gradients(data: str, run: str, sets: list[str], dist: DistContext = SINGLE):
    """(name -> gradient of the one step of a one-step epoch, that step's log record)."""
    cfg = load_config("smoke", sets)
    assert cfg.train.max_queries_per_epoch == cfg.train.batch_size, "the epoch must be a single step"
    trainer = FrozenBatchNormTrainer(cfg, data, run, progress=False, dist=dist)
    trainer.run_epoch()
    grads = {n: p.grad.detach().clone() for n, p in trainer.model.named_parameters() if p.grad is not None}
    return grads, trainer.history[-1]


if __name__ == "__main__":
    data, run, out, *rest = sys.argv[1:]
    sets = [rest[i + 1] for i in range(0, len(rest), 2)]  # "--set k=v" pairs
    dist = init_from_env(torch.device("cpu"))
    grads, rec = first_step_gradients(data, run, sets, dist)
    if dist.is_main:
        torch.save({"grads": grads, "record": rec, "world_size": dist.world_size}, out)
    dist.close()
