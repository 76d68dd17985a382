"""End to end on a synthetic dataset: train (single, then multi-agent from it), evaluate every method,
cross-evaluate, resume exactly, refuse mismatched checkpoints. Real code paths, shrunk config."""

import json

import pytest
import torch
from synthetic_data import write_synthetic_dataset

from covpr.cli import main
from covpr.config import EVAL_METHODS

pytestmark = pytest.mark.e2e
FAST = ["--set", "train.epochs=1", "--set", "train.kmeans_images=40", "--no-progress"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "val": 1, "test": 1},
                                   size=64, queries_per_scene=12)


@pytest.fixture(scope="module")
def single_run(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "single"
    assert main(["train", "smoke", "--data", str(data), "--out", str(run), *FAST]) == 0
    return run


def _metrics(path):
    return json.loads((path / "metrics.json").read_text())


def test_train_writes_run_folder(single_run):
    for f in ("config.toml", "log.jsonl", "metrics.json", "metrics.md", "checkpoints/last.pt",
              "checkpoints/best.pt", "checkpoints/epoch_001.pt"):
        assert (single_run / f).is_file(), f
    log = [json.loads(x) for x in (single_run / "log.jsonl").read_text().splitlines()]
    steps = [r for r in log if r["event"] == "step"]
    assert steps and all({"loss", "violating_frac", "d_pos", "d_neg"} <= set(r) for r in steps)
    assert any(r["event"] == "kmeans" for r in log)
    ep = [r for r in log if r["event"] == "epoch"]
    assert len(ep) == 1 and 0.0 <= ep[0]["val_recall@1"] <= 1.0
    m = _metrics(single_run)
    assert m["split"] == "val" and set(m["methods"]) == {"single"}


def test_eval_all_methods_writes_metrics(single_run, data, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["eval", "--checkpoint", str(single_run / "checkpoints/best.pt"), "--data", str(data),
               "--methods", ",".join(EVAL_METHODS), "--out", str(out)])
    assert rc == 0 and "recall@1" in capsys.readouterr().out
    m = _metrics(out)
    assert set(m["methods"]) == set(EVAL_METHODS)
    assert m["threshold_m"] == 1.5 and m["num_queries"] == 12 and m["train_fusion"] == "none"
    per = [json.loads(x) for x in (out / "per_query.jsonl").read_text().splitlines()]
    assert len(per) == 12 * len(EVAL_METHODS)
    for meth, r in m["methods"].items():
        assert 0.0 <= r["recall@1"] <= r["recall@5"] <= r["recall@10"] <= 1.0
        assert abs(r["error@1"] - (1 - r["recall@1"])) < 1e-12
        mine = [p for p in per if p["method"] == meth]
        assert abs(sum(p["hits"]["@1"] for p in mine) / 12 - r["recall@1"]) < 1e-12
        assert all("distance_bin_m" in p["condition"] for p in mine)
    assert "| srf-cluster |" in (out / "metrics.md").read_text()


@pytest.mark.slow  # 30 to 50 s: make test-scale (CI runs it after make test), keeping make test near 5 minutes
def test_multi_agent_from_single_and_cross_evaluation(single_run, data, tmp_path):
    run = tmp_path / "srf"
    rc = main(["train", "smoke", "--data", str(data), "--out", str(run), *FAST, "--set", "train.fusion=srf",
               "--set", f"train.init_from={single_run / 'checkpoints/best.pt'}"])
    assert rc == 0
    log = (run / "log.jsonl").read_text()
    assert '"init_from"' in log and '"kmeans"' not in log
    assert set(_metrics(run)["methods"]) == {"srf"}
    out = tmp_path / "cross"
    assert main(["eval", "--checkpoint", str(run / "checkpoints/best.pt"), "--data", str(data),
                 "--methods", "single,srf", "--out", str(out)]) == 0
    m = _metrics(out)
    assert m["train_fusion"] == "srf" and set(m["methods"]) == {"single", "srf"}


@pytest.mark.slow  # the longest default test (50 s under load); bit-identical resume is also held by
# test_covpr_early_stopping.py and test_covpr_places_recipe.py in the default suite
def test_resume_continues_exactly(data, tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    small = ["--set", "train.kmeans_images=20", "--set", "train.max_queries_per_epoch=6", "--no-progress"]
    two = ["--set", "train.epochs=2", *small]
    assert main(["train", "smoke", "--data", str(data), "--out", str(straight), *two]) == 0
    one = ["--set", "train.epochs=1", *small]
    assert main(["train", "smoke", "--data", str(data), "--out", str(split), *one]) == 0
    assert main(["train", str(split / "config.toml"), "--data", str(data), "--out", str(split), "--resume",
                 "--set", "train.epochs=2", "--no-progress"]) == 0
    a = torch.load(straight / "checkpoints/last.pt", weights_only=True)
    b = torch.load(split / "checkpoints/last.pt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 2
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    steps = lambda p: [ln for ln in (p / "log.jsonl").read_text().splitlines() if '"step"' in ln]  # noqa: E731
    strip = lambda ln: {k: v for k, v in json.loads(ln).items() if k != "seconds"}  # noqa: E731
    assert [strip(x) for x in steps(straight)] == [strip(x) for x in steps(split)]
    epochs = [json.loads(x) for x in (split / "log.jsonl").read_text().splitlines() if '"event": "epoch"' in x]
    assert [e["epoch"] for e in epochs] == [1, 2]


def test_mismatched_checkpoint_is_exit_2(single_run, data, tmp_path, capsys):
    rc = main(["train", "smoke", "--data", str(data), "--out", str(tmp_path / "x"), *FAST,
               "--set", "model.num_clusters=4", "--set", f"train.init_from={single_run / 'checkpoints/best.pt'}"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "model.num_clusters" in err and "\n" not in err
    rc = main(["train", str(single_run / "config.toml"), "--data", str(data), "--out", str(single_run),
               "--resume", "--set", "train.lr=0.5", "--no-progress"])
    assert rc == 2 and "train.lr" in capsys.readouterr().err
    rc = main(["train", "smoke", "--data", str(data), "--out", str(single_run), *FAST])
    assert rc == 2 and "not empty" in capsys.readouterr().err
