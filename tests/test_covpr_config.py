"""Strict config loader: presets, unknown keys, --set overrides with type checks, TOML round trip."""

import pytest
import tomllib

from covpr.config import PRESETS, ConfigError, config_from_dict, dump_toml, load_config


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load_and_round_trip(name):
    cfg = load_config(name)
    assert config_from_dict(tomllib.loads(dump_toml(cfg))) == cfg


def test_preset_values():
    cpu, paper = load_config("cpu"), load_config("paper")
    assert (cpu.data.image_size, cpu.model.layer, cpu.model.num_clusters) == (128, "layer3", 32)
    assert (paper.data.image_size, paper.model.layer, paper.model.num_clusters, paper.model.weights) == (
        200, "layer4", 32, "imagenet")
    assert (paper.train.lr, paper.train.lr_step_epochs, paper.train.lr_gamma, paper.train.epochs) == (1e-5, 5, 0.5, 30)
    assert (paper.train.margin, paper.train.num_negatives) == (0.1, 10)


def test_overrides_are_type_checked():
    cfg = load_config("smoke", ["train.fusion=srf", "train.lr=3e-4", "eval.ks=[1, 2]", "eval.methods=single,avg"])
    assert cfg.train.fusion == "srf" and cfg.train.lr == 3e-4 and cfg.eval.ks == (1, 2)
    assert cfg.eval.methods == ("single", "avg")
    with pytest.raises(ConfigError, match="train.epochs: expected an integer"):
        load_config("smoke", ["train.epochs=1.5"])
    with pytest.raises(ConfigError, match="train.fusion: expected one of"):
        load_config("smoke", ["train.fusion=max"])
    with pytest.raises(ConfigError, match="valid keys in train: fusion"):
        load_config("smoke", ["train.bogus=1"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config("smoke", ["nonsense"])


def test_unknown_key_in_file_lists_valid_keys(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[model]\nlayers = 'layer3'\n")
    with pytest.raises(ConfigError, match="model.layers: unknown key; valid keys in model: layer, num_clusters, weights"):
        load_config(p)
    p.write_text("[modle]\n")
    with pytest.raises(ConfigError, match="modle: unknown key; valid keys: model, data, train, eval"):
        load_config(p)
    with pytest.raises(ConfigError, match="no such config"):
        load_config(tmp_path / "missing.toml")
