"""``covpr bench`` in a test-sized form: the real stages (generation with the real generator for the main
dataset, training, evaluation, sweeps, report) on tiny data, one seed, one short epoch. A run killed with
SIGKILL part-way resumes: finished stages are skipped and the results are complete; a rerun skips all."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from synthetic_data import write_synthetic_dataset

from covpr.cli import main
from covpr.errors import ConfigError
from covpr.study.preset import load_bench_preset

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parents[1]

SECTIONS = ("methods", "cross_evaluation", "controls", "distance_sweep", "heading", "team_size", "conditions",
            "explain", "datasets", "training_data", "training", "stages", "claims", "failures", "plots", "machines",
            "study_sha256", "statistics", "wall_time_s")
PLOTS = ("error_rates", "gain_heatmap", "gain_vs_distance", "recall_vs_distance", "gain_vs_heading", "team_size",
         "conditions", "recall_vs_bytes", "qualitative", "failures", "quality_curve_gibson_like", "quality_curve_sweep")


def _preset(tmp: Path, controls: bool = True) -> Path:
    """The smoke preset shrunk further: 32 px, tiny real main dataset, synthetic sweep / team / heading /
    far-training sets; ``controls`` adds the equal-training and training-distance models."""
    syn = dict(size=32, grid_m=1.5, study_conditions=True)
    sweep = tmp / "syn_sweep"
    if not sweep.exists():
        write_synthetic_dataset(sweep, scenes={"test": 1}, queries_per_scene=12, max_collaborators=1,
                                max_distance_m=3.0, **syn)
        write_synthetic_dataset(tmp / "syn_team", scenes={"test": 1}, queries_per_scene=10, max_collaborators=3,
                                max_distance_m=2.0, **syn)
        write_synthetic_dataset(tmp / "syn_heading", scenes={"test": 1}, queries_per_scene=10, max_collaborators=1,
                                max_distance_m=1.0, seed=3, **syn)
        write_synthetic_dataset(tmp / "syn_far", scenes={"train": 3, "val": 1}, queries_per_scene=6,
                                max_collaborators=1, max_distance_m=3.0, seed=5, **syn)
    text = f"""
[bench]
train_config = "smoke"
seeds = [0]
fusions = {'["srf", "srf-learned"]' if controls else '["srf"]'}
methods = ["single", "avg", "reorder", "srf", "srf-cluster"{', "srf-learned", "srf-tau", "srf-range", "srf-consistent"' if controls else ''}]
equal_training = {str(controls).lower()}
far_training = {str(controls).lower()}
gem_fusions = {'["none", "srf"]' if controls else '[]'}
quality_curve = {str(controls).lower()}
share = {'["fp16", "pca16-int8", "pca16-sign"]' if controls else '[]'}
bootstrap = 500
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
path = "{tmp / 'syn_team'}"
[datasets.heading]
path = "{tmp / 'syn_heading'}"
[datasets.gibson_far]
path = "{tmp / 'syn_far'}"
"""
    p = tmp / f"bench_test{'' if controls else '_plain'}.toml"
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


@pytest.mark.slow  # long: runs in `make test-scale` (CI runs it too), keeping `make test` short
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
    for m in ("single", "avg", "reorder", "srf", "srf-cluster", "srf-learned"):
        r = res["methods"][m]
        assert 0.0 <= r["recall@1"]["mean"] <= r["recall@5"]["mean"] <= r["recall@10"]["mean"] <= 1.0
        lo, hi = r["recall@1"]["ci95"]
        assert lo <= r["recall@1"]["mean"] <= hi and r["recall@1"]["n"] == 6
        if m != "single":
            assert 0.0 <= r["gain@1"]["p_value"] <= 1.0 and len(r["gain@1"]["ci95"]) == 2
    assert res["methods"]["srf"]["trained_with"] == "srf" and res["methods"]["avg"]["trained_with"] == "none"
    assert {"none", "srf", "srf-learned", "none-ft", "srf-far", "gem-none", "gem-srf"} <= set(res["cross_evaluation"])
    ft, srf = res["training"]["none-ft_s0"], res["training"]["srf_s0"]
    assert ft["matches"] == "srf" and ft["epochs"] == srf["epochs"]      # equal training: the epochs SRF ran
    gated = res["gated"]
    assert set(gated["methods"]) == {"srf-tau", "srf-range", "srf-consistent"}
    assert set(gated["calibration"]) == {"none_s0"} and "syn" in gated["calibration"]["none_s0"]["source"]
    assert all(r["fused_by_distance"]["values"] for r in gated["methods"].values())
    assert "srf-tau" not in res["cross_evaluation"]["srf"]               # gates: on the single-agent model only
    assert set(res["gem"]["methods"]) >= {"gem single", "gem srf"}
    comp = res["compression"]
    assert set(comp["codes"]) == {"fp16", "pca16-int8", "pca16-sign"} and "srf" in comp["recall"]
    assert comp["bytes"]["pca16-sign"] < comp["bytes"]["pca16-int8"] < comp["bytes"]["fp16"] < comp["bytes"]["none"]
    assert comp["link"]["rows"] and "p_value" in comp["gain"]["srf"]["fp16"]
    eq = res["controls"]["equal_training"]["datasets"]
    assert set(eq) == {"gibson_like", "sweep"}   # where the paper's fusion claims are made
    assert "srf" in eq["gibson_like"]["gain@1"] and "p_value" in eq["gibson_like"]["gain@1"]["srf"]
    assert "srf" in eq["sweep"]["per_bin"]["gain"]
    assert "gain_vs_equal_training@1" in res["methods"]["srf"]
    td = res["controls"]["training_distance"]
    assert {"srf", "srf-far", "difference"} == set(td["slope@1"])
    d = res["distance_sweep"]
    assert d["values"] and len(d["gain"]["srf"]["@1"]) == len(d["values"]) == len(d["n"])
    assert sum(d["n"]) == 12 and "ci95" in d["slope"]["@1"]["srf"]
    h = res["heading"]
    assert h["values"] and set(h["values"]) <= {0, 45, 90, 135, 180} and sum(h["n"]) == 10
    assert res["conditions"]["near_wall"]["values"] == [False, True]
    assert "overlap" in res["explain"]["gibson_like"] and "ego_sees_collaborator" in res["explain"]["sweep"]
    t = res["team_size"]
    assert t["values"] and t["nested"]["srf"]["values"] == [0, 1, 2, 3]
    assert set(res["datasets"]) == {"gibson_like", "sweep", "team", "heading"}
    assert set(res["training_data"]) == {"gibson_far"}
    assert len(res["datasets"]["gibson_like"]["spec_sha256"]) == 64
    assert res["datasets"]["gibson_like"]["detectable_gain"]["@1"] is not None
    assert res["datasets"]["gibson_like"]["scheme"] == "groups"   # one test building: groups resampled
    names = [c["name"] for c in res["claims"]]
    assert names[:4] == ["error_reduction", "avg_below_srf", "reorder_hurts", "gain_shrinks_with_distance"]
    # then the declared non-inferiority endpoints this preset's methods and datasets can answer
    assert "srf_no_loss_far" in names[4:] and set(names[4:]) <= {
        "srf_no_loss_far", "query_time_srf_no_loss_far", "confidence_no_loss_far", "confidence_not_below_srf"}
    assert {c["verdict"] for c in res["claims"]} <= {"reproduced", "contradicted", "not reproduced at this budget",
                                                      "not decided at this size"}
    assert all(c["regime"].startswith("random initialisation, 32 px") for c in res["claims"])
    assert all(r["optimizer_steps"] > 0 and r["stop_reason"] for r in res["training"].values())
    assert res["distance_sweep"]["family"]["size"] == len(res["distance_sweep"]["values"]) * 3
    assert all("p_adjusted" in e for e in res["distance_sweep"]["gain"]["srf"]["@1"])
    why = res["why"]["sweep"]                     # collaborator alone and c1, by overlap and distance
    assert why["distance"]["values"] == d["values"] and why["similarity_c1"]["mean"] is not None
    assert "collaborator alone" in why["overlap"]["recall"]
    qc = res["quality_curve"]                     # every epoch checkpoint of none_s0 (1 epoch here)
    assert set(qc) == {"gibson_like", "sweep"} and qc["gibson_like"]["epochs"] == [1]
    assert {"srf", "avg", "reorder"} <= set(qc["sweep"]["gain"])
    assert all(len(r["recipe_sha256"]) == 64 for r in res["training"].values())
    for key in PLOTS:
        png = out / res["plots"][key]
        assert png.stat().st_size > 3000, key
    report = (out / "report.md").read_text()
    assert report.index("single R@1") < report.index("## Methods")  # single-agent recall first
    assert "## Controls" in report and "## Relative heading" in report and "near_wall" in report
    for key in PLOTS:
        assert f"]({res['plots'][key]})" in report
    # the per-query files alone reproduce every number
    assert sorted(p.name for p in (out / "per_query").iterdir()) == sorted(
        [f"groups_{r}.jsonl.gz" for r in ("gibson_like", "heading", "sweep", "team")]
        + ["hits_s0.jsonl.gz", "values_s0.jsonl.gz"])


@pytest.mark.slow  # long: runs in `make test-scale` (CI runs it too), keeping `make test` short
def test_rerun_skips_every_stage(killed_and_resumed, capsys):
    preset, out, _ = killed_and_resumed
    if not (out / "results.json").exists():
        assert main(["bench", "--preset", str(preset), "--out", str(out), "--no-progress"]) == 0
    before = (out / "results.json").read_text()
    capsys.readouterr()
    assert main(["bench", "--preset", str(preset), "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "..." not in captured.err.replace("done before, skipped", "")
    assert (out / "results.json").read_text() == before
    # another preset on the same folder is refused (exit 2), not mixed in
    assert main(["bench", "--preset", str(preset), "--out", str(out), "--set", "bench.seeds=[1]"]) == 2
    assert "another preset" in capsys.readouterr().err


@pytest.mark.slow  # uses the killed-and-resumed run above (make test-scale)
def test_quality_curve_takes_the_best_epoch_from_its_evaluation(killed_and_resumed):
    """The curve's best epoch reuses the ``none`` model's evaluation: recomputing that epoch's checkpoint on
    the same split gives exactly the hits the curve holds."""
    from covpr.data.reader import open_split
    from covpr.evaluation.evaluate import evaluate_model, hits_matrix
    from covpr.models.checkpoint import load_checkpoint
    from covpr.study.per_query import read_jsonl_gz
    from covpr.study.stages import _model_from_checkpoint

    preset, out, _ = killed_and_resumed
    if not (out / "results.json").exists():
        assert main(["bench", "--preset", str(preset), "--out", str(out), "--no-progress"]) == 0
    ck = load_checkpoint(out / "runs" / "none_s0" / "checkpoints" / "epoch_001.pt")
    assert load_checkpoint(out / "runs" / "none_s0" / "checkpoints" / "best.pt").epoch == ck.epoch == 1
    curve = read_jsonl_gz(out / "evals" / "none_s0" / "gibson_like" / "curve_hits.jsonl.gz")
    methods = sorted({r["method"] for r in curve})
    assert {"single", "srf"} <= set(methods) and {r["trained"] for r in curve} == {"none@e1"}
    split = open_split(out / "data" / "gibson_like", "test")
    e = ck.config.eval
    res, _ = evaluate_model(_model_from_checkpoint(ck), split, tuple(methods), ck.config.data.image_size, e.ks,
                            e.threshold_m, e.batch_size, e.reorder_depth)
    ids = [q.query_id for q in split.queries]
    for m in methods:
        got = {r["group"]: [r[f"hit@{k}"] for k in e.ks] for r in curve if r["method"] == m}
        want = {g: [int(bool(x)) for x in h] for g, h in zip(ids, hits_matrix(res, m), strict=True)}
        assert got == want, m


def test_presets_load_and_bad_keys_are_named(tmp_path):
    for name in ("smoke", "cpu", "indoor", "paper"):
        p = load_bench_preset(name)
        assert p.bench.seeds and p.datasets.gibson_like.spec == "gibson_like"
    assert load_bench_preset("paper").bench.seeds == (0, 1, 2, 3, 4)
    only = load_bench_preset("smoke", ["bench.roles=gibson_like", "datasets.gibson_like.path=/my/scan_dataset"])
    assert only.roles() == ("gibson_like",) and not only.bench.far_training      # a study of one's own data
    assert {e.dataset for e in only.endpoints} == {"gibson_like"}
    with pytest.raises(ConfigError, match="bench.roles"):
        load_bench_preset("smoke", ["bench.roles=gibson_like,bogus"])
    with pytest.raises(ConfigError, match="bench.share"):
        load_bench_preset("smoke", ["bench.share=pca12x"])                       # checked before anything runs
    with pytest.raises(ConfigError, match="bench.bogus"):
        load_bench_preset("smoke", ["bench.bogus=1"])
    with pytest.raises(ConfigError, match="bench.curve_roles"):
        load_bench_preset("smoke", ["bench.curve_roles=gibson_far"])             # the curve needs a test split
    indoor = load_bench_preset("indoor").bench
    assert indoor.single == "covpr-indoor" and not indoor.quality_curve  # the shipped model, as it is
    with pytest.raises(ConfigError, match="train.epochs"):
        load_bench_preset("smoke", ["training.train.epochs=0"])
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "f").write_text("")
    assert main(["bench", "--preset", "smoke", "--out", str(tmp_path / "x")]) == 2  # not a bench folder
    assert main(["bench", "--preset", "nope", "--out", str(tmp_path / "y")]) == 2


@pytest.mark.slow  # three bench runs: about 1.5 minutes on 2 idle cores; CI runs it in `make test-scale`
def test_merge_of_one_seed_runs_equals_a_two_seed_run(tmp_path, capsys):
    """Seeds run as separate jobs (sharing the datasets) and merged give the numbers of one two-seed run;
    merge refuses a repeated seed and runs of another preset."""
    preset = _preset(tmp_path, controls=False)
    data = tmp_path / "data"
    base = ["bench", "--preset", str(preset), "--no-progress", "--data", str(data)]
    for seeds, out in (("[0]", "s0"), ("[1]", "s1"), ("[0,1]", "both")):
        assert main([*base, "--set", f"bench.seeds={seeds}", "--out", str(tmp_path / out)]) == 0
    assert main(["bench", "merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")]) == 0
    merged = json.loads((tmp_path / "m" / "results.json").read_text())
    both = json.loads((tmp_path / "both" / "results.json").read_text())
    assert merged["seeds"] == both["seeds"] == [0, 1]
    for key in ("methods", "cross_evaluation", "distance_sweep", "heading", "team_size", "conditions", "claims"):
        assert merged[key] == both[key], key
    assert merged["methods"]["srf"]["recall@1"]["per_seed"] == [
        json.loads((tmp_path / s / "results.json").read_text())["methods"]["srf"]["recall@1"]["mean"]
        for s in ("s0", "s1")]
    # the committed form: rebuild from per_query/ and runs/study_*.json alone gives the same document
    before = (tmp_path / "m" / "results.json").read_text()
    assert main(["bench", "rebuild", str(tmp_path / "m")]) == 0
    assert json.loads((tmp_path / "m" / "results.json").read_text())["methods"] == json.loads(before)["methods"]
    # a portable seed (study.json and per_query/ copied out of its run, no checkpoints) merges the same
    portable = tmp_path / "portable_s1"
    portable.mkdir()
    shutil.copy(tmp_path / "s1" / "study.json", portable)
    shutil.copytree(tmp_path / "s1" / "per_query", portable / "per_query")
    assert main(["bench", "merge", str(tmp_path / "s0"), str(portable), "--out", str(tmp_path / "mp")]) == 0
    assert json.loads((tmp_path / "mp" / "results.json").read_text())["methods"] == merged["methods"]
    capsys.readouterr()
    assert main(["bench", "merge", str(tmp_path / "s0"), str(tmp_path / "both"), "--out", str(tmp_path / "x")]) == 2
    assert "seed 0" in capsys.readouterr().err
    other = tmp_path / "other"  # a run of another preset (its study hash differs)
    shutil.copytree(tmp_path / "s1", other)
    meta = json.loads((other / "study.json").read_text())
    (other / "study.json").write_text(json.dumps({**meta, "study_sha256": "0" * 64}))
    assert main(["bench", "merge", str(tmp_path / "s0"), str(other), "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert "preset hash" in err and err.count("\n") == 1


def test_smoke_preset_exercises_every_section():
    """What ``make demo`` runs: the controls, the heading set and the far-training set are all on, on the
    shipped model (one short fine-tune each of single and SRF, the controls as short; no training from
    scratch), and its claims table gives no verdicts (``bench.smoke``)."""
    from covpr.study.preset import run_specs, training_config

    p = load_bench_preset("smoke")
    assert p.bench.equal_training and p.bench.far_training and p.bench.smoke
    specs = run_specs(p)
    assert [r.label for r in specs] == ["none", "srf", "none-ft", "srf-far"]
    for r in specs:
        cfg = training_config(p, r, 0, "x.pt" if r.init else "")
        assert cfg.model.weights == "covpr-indoor" and cfg.train.epochs == 1
        assert cfg.train.max_queries_per_epoch <= 32
    assert not load_bench_preset("cpu").bench.smoke
    assert p.datasets.heading.enabled and p.datasets.gibson_far.enabled
    cpu = load_bench_preset("cpu")
    assert len(cpu.bench.seeds) >= 3 and cpu.bench.equal_training and cpu.bench.far_training
