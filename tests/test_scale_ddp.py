"""Data-parallel training on 2 CPU processes (gloo, launched like ``torchrun``): the first step's summed
gradients equal one process's on the whole batch, and ``-m covpr train`` completes with one set of files
written by rank 0, loadable with ``weights_only=True``, and resumes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from synthetic_data import write_synthetic_dataset

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parents[1]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
# smoke config on 32 px images: one epoch, 2 steps of 3 queries
SMALL = ["data.image_size=32", "train.kmeans_images=20", "train.batch_size=3", "train.max_queries_per_epoch=6",
         "train.neg_pool_size=50", "train.num_negatives=4"]


def torchrun(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([*TORCHRUN, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def sets(*extra: str) -> list[str]:
    return [x for s in (*SMALL, *extra) for x in ("--set", s)]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "val": 1, "test": 1},
                                   size=32, queries_per_scene=8)


@pytest.mark.slow
def test_first_step_gradients_equal_one_process_on_the_whole_batch(data, tmp_path):
    from ddp_first_step import first_step_gradients

    # one step of 3 queries, all violating the (large) margin: ranks get 2 and 1 of them, weights 2/3, 1/3
    one = ["train.max_queries_per_epoch=3", "train.margin=2.0"]
    r = torchrun("tests/ddp_first_step.py", str(data), str(tmp_path / "ddp"), str(tmp_path / "g.pt"), *sets(*one))
    assert r.returncode == 0, r.stderr[-3000:]
    ddp = torch.load(tmp_path / "g.pt", weights_only=True)
    ref, rec = first_step_gradients(str(data), str(tmp_path / "one"), SMALL + one)
    assert ddp["world_size"] == 2 and rec["images"] == ddp["record"]["images"] > 0
    assert abs(rec["loss"] - ddp["record"]["loss"]) < 1e-5
    assert set(ddp["grads"]) == set(ref)
    worst = max(float((ddp["grads"][n] - g).abs().max()) for n, g in ref.items())
    scale = max(float(g.abs().max()) for g in ref.values())
    assert scale > 1e-3 and worst <= 1e-4, (worst, scale)


@pytest.mark.slow
def test_torchrun_train_writes_once_and_resumes(data, tmp_path):
    run = tmp_path / "run"
    r = torchrun("-m", "covpr", "train", "smoke", "--data", str(data), "--out", str(run), "--no-progress", *sets())
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 ranks (gloo), global batch 3" in r.stdout and r.stdout.count("trained 1 epoch") == 1
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["best.pt", "epoch_001.pt", "last.pt"]
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ck["epoch"] == 1 and "train_state" in ck
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    dist = [x for x in log if x["event"] == "distributed"]
    assert len(dist) == 1 and dist[0]["global_batch"] == 3 and dist[0]["world_size"] == 2 and dist[0]["lr"] == 1e-4
    assert len([x for x in log if x["event"] == "step"]) == 2  # one line per step, not one per rank
    r = torchrun("-m", "covpr", "train", str(run / "config.toml"), "--data", str(data), "--out", str(run),
                 "--resume", "--set", "train.epochs=2", "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ck["epoch"] == 2
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in log if x["event"] == "epoch"] == [1, 2]
