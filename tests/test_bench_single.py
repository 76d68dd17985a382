"""``bench.single``: a study whose single-agent model is a whole checkpoint taken as it is (the shipped
covpr-indoor model, trained to its plateau), the same in every seed, with the study's evaluation settings."""

import json

import pytest
import torch

from covpr.errors import ConfigError
from covpr.models.backbone import indoor_checkpoint_path
from covpr.models.checkpoint import load_checkpoint
from covpr.study.analysis import Regime
from covpr.study.bench_folder import BenchFolder
from covpr.study.bench_train import INDOOR_CARD, taken_stage
from covpr.study.preset import RunSpec, load_bench_preset


def test_the_shipped_model_becomes_each_seeds_single_agent_model_unchanged(tmp_path):
    preset = load_bench_preset("indoor", ["bench.seeds=[0, 1]"])
    folder = BenchFolder(preset, tmp_path, tmp_path / "data")
    shipped = load_checkpoint(indoor_checkpoint_path())
    card = json.loads(INDOOR_CARD.read_text())
    for seed in (0, 1):
        info = taken_stage(folder, RunSpec("none", "none"), seed)
        ck = load_checkpoint(folder.run_dir(f"none_s{seed}") / "checkpoints" / "best.pt")
        assert ck.model.keys() == shipped.model.keys()
        for k, v in shipped.model.items():  # the fp16 file, cast to the study's fp32: the same numbers
            assert ck.model[k].dtype == (torch.float32 if v.is_floating_point() else v.dtype)
            assert torch.equal(ck.model[k], v.to(ck.model[k].dtype)), k
        assert ck.config.train.seed == seed and ck.config.data.image_size == shipped.config.data.image_size
        assert ck.config.eval == preset_eval(preset, seed)  # evaluated with the study's settings
        assert info["optimizer_steps"] == 0 and info["epochs"] == 0 and info["taken"] == "covpr-indoor"
        assert info["best_val_recall@1"] is None  # no val epoch in the study: the report prints n/a
        assert info["stop_reason"] == next(s["stopped"] for s in card["segments"]
                                           if s["run_id"] == card["shipped"]["run_id"])
        assert info["pretraining_steps"] == card["shipped"]["optimizer_steps"] > 0
        summary = json.loads((folder.run_dir(f"none_s{seed}") / "summary.json").read_text())
        assert summary["epochs_run"] == 0  # what the equal-training control reads


def preset_eval(preset, seed):
    from covpr.study.preset import training_config

    return training_config(preset, RunSpec("none", "none"), seed, "").eval


def test_a_checkpoint_that_is_not_the_studys_single_agent_model_is_refused(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"^bench.single: .*64 px.*128 px"):
        load_bench_preset("indoor", ["bench.seeds=[0]", "training.data.image_size=128"])
    missing = json.dumps(str(tmp_path / "no.pt"))
    with pytest.raises(ConfigError, match=r"^bench.single: .*no such checkpoint file"):
        load_bench_preset("indoor", ["bench.seeds=[0]", f"bench.single={missing}"])
    # the command: one line, exit 2, before anything is generated or written
    from covpr.cli import main

    capsys.readouterr()
    assert main(["bench", "--preset", "indoor", "--set", f"bench.single={missing}", "--out", str(tmp_path / "o"),
                 "--data", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "bench.single: " in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists() and not (tmp_path / "d").exists()


def test_a_taken_model_has_no_quality_curve_in_the_study():
    with pytest.raises(ConfigError, match="bench.quality_curve"):
        load_bench_preset("indoor", ["bench.quality_curve=true"])


def test_the_regime_line_of_a_taken_model_says_so():
    r = Regime("covpr-indoor", 64, 0.0, True, (0, 0, 0), 2010)
    text = r.describe(0.681)
    assert "no optimizer steps in the study" in text and "2,010 optimizer steps of pretraining" in text
    assert text.endswith("trained to a plateau, single-agent R@1 0.681")
    assert "1,000, 1,200 optimizer steps per seed" in Regime("none", 64, 1100.0, False, (1000, 1200), 0).describe(None)
