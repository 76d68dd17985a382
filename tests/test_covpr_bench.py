"""``covpr bench`` in a test-sized form: the real stages (generation with the real generator for the main
dataset, training, evaluation, sweeps, report) on tiny data, one seed, one short epoch. A run killed with
SIGKILL part-way resumes: finished stages are skipped and the results are complete; a rerun skips all."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from synthetic_data import write_synthetic_dataset

from covpr.bench import load_bench_preset
from covpr.cli import main
from covpr.errors import ConfigError

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parents[1]

SECTIONS = ("methods", "cross_evaluation", "distance_sweep", "team_size", "conditions", "datasets", "training",
            "configs", "stages", "claims", "failures", "plots", "machine", "preset_sha256", "wall_time_s")
PLOTS = ("error_rates", "gain_heatmap", "recall_vs_distance", "team_size", "qualitative", "failures")


def _preset(tmp: Path) -> Path:
    """The smoke preset shrunk further: 32 px, tiny real main dataset, synthetic sweep / team sets."""
    sweep = write_synthetic_dataset(tmp / "syn_sweep", scenes={"test": 1}, size=32, queries_per_scene=10, grid_m=1.5,
                                    max_collaborators=1, max_distance_m=3.0)
    team = write_synthetic_dataset(tmp / "syn_team", scenes={"test": 1}, size=32, queries_per_scene=10, grid_m=1.5,
                                   max_collaborators=3, max_distance_m=2.0)
    text = f"""
[bench]
train_config = "smoke"
seeds = [0]
fusions = ["srf"]
qualitative = 2
failures = 2
shown = 2
workers = 1

[training.data]
image_size = 32
[training.train]
epochs = 1
max_queries_per_epoch = 8
kmeans_images = 20
kmeans_features_per_image = 8
neg_pool_size = 50
num_negatives = 4
[training.eval]
batch_size = 64

[datasets.gibson_like]
spec = "{REPO / 'datasets' / 'tiny.toml'}"
set = {{ depth = false, camera = {{ width = 32, height = 32 }}, queries = {{ train = 8, test = 6 }}, database = {{ spacing_m = 2.0 }} }}
[datasets.sweep]
path = "{sweep}"
[datasets.team]
path = "{team}"
"""
    p = tmp / "bench_test.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    preset, out = _preset(tmp), tmp / "out"
    cmd = [sys.executable, "-m", "covpr.cli", "bench", "--preset", str(preset), "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stamp = out / "stages" / "train-none_s0.json"
    deadline = time.time() + 240
    while not stamp.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)  # mid-run: while the fusion model trains
    log = proc.communicate()[0]
    assert stamp.exists(), log
    assert not (out / "results.json").exists() or not killed
    return preset, out, killed


def test_killed_run_resumes_and_completes(killed_and_resumed, capsys):
    preset, out, killed = killed_and_resumed
    assert killed, "the bench finished before it could be killed"
    assert main(["bench", "--preset", str(preset), "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    for stage in ("data-gibson_like", "train-none_s0"):
        assert f"{stage}: done before, skipped" in err
    assert "train-srf_s0 ..." in err and "report ..." in err
    res = json.loads((out / "results.json").read_text())
    for s in SECTIONS:
        assert res.get(s) is not None, s
    assert res["stages"]["train-none_s0"]["skipped"] and not res["stages"]["train-srf_s0"]["skipped"]
    for m in ("single", "avg", "reorder", "srf", "srf-cluster"):
        r = res["methods"][m]
        assert 0.0 <= r["recall@1"]["mean"] <= r["recall@5"]["mean"] <= r["recall@10"]["mean"] <= 1.0
        assert r["recall@1"]["std"] == 0.0 and r["recall@1"]["n"] == 1
    assert res["methods"]["srf"]["trained_with"] == "srf" and res["methods"]["avg"]["trained_with"] == "none"
    assert set(res["cross_evaluation"]) == {"none", "srf"}
    d = res["distance_sweep"]
    assert d["values"] and len(d["gain"]["srf"]["@1"]["mean"]) == len(d["values"])
    t = res["team_size"]
    assert t["values"] and t["nested"]["values"] == [0, 1, 2, 3]
    assert set(res["datasets"]) == {"gibson_like", "sweep", "team"}
    assert len(res["datasets"]["gibson_like"]["spec_sha256"]) == 64
    assert all(len(c["sha256"]) == 64 for c in res["configs"].values())
    for key in PLOTS:
        png = out / res["plots"][key]
        assert png.stat().st_size > 3000, key
    report = (out / "report.md").read_text()
    assert report.index("single R@1") < report.index("## Methods")  # single-agent recall first
    for key in PLOTS:
        assert f"]({res['plots'][key]})" in report


def test_rerun_skips_every_stage(killed_and_resumed, capsys):
    preset, out, _ = killed_and_resumed
    if not (out / "results.json").exists():
        assert main(["bench", "--preset", str(preset), "--out", str(out), "--no-progress"]) == 0
    before = (out / "results.json").read_text()
    capsys.readouterr()
    assert main(["bench", "--preset", str(preset), "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "0 stage(s) run" in captured.out
    assert "..." not in captured.err.replace("done before, skipped", "")
    assert (out / "results.json").read_text() == before
    # another preset on the same folder is refused (exit 2), not mixed in
    assert main(["bench", "--preset", str(preset), "--out", str(out), "--set", "bench.seeds=[1]"]) == 2
    assert "another preset" in capsys.readouterr().err


def test_presets_load_and_bad_keys_are_named(tmp_path):
    for name in ("smoke", "cpu", "paper"):
        p = load_bench_preset(name)
        assert p.bench.seeds and p.datasets.gibson_like.spec == "gibson_like"
    assert load_bench_preset("paper").bench.seeds == (0, 1, 2, 3, 4)
    with pytest.raises(ConfigError, match="bench.bogus"):
        load_bench_preset("smoke", ["bench.bogus=1"])
    with pytest.raises(ConfigError, match="train.epochs"):
        load_bench_preset("smoke", ["training.train.epochs=0"])
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "f").write_text("")
    assert main(["bench", "--preset", "smoke", "--out", str(tmp_path / "x")]) == 2  # not a bench folder
    assert main(["bench", "--preset", "nope", "--out", str(tmp_path / "y")]) == 2
