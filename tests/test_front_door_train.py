"""Training follows the data (issue 33, item 6): ``data.image_size`` defaults to the dataset's own size (its
manifest's camera, or its images'), and an explicit different size is allowed and said in one line.
Datasets are written here (tests/synthetic_data.py); nothing is downloaded."""

from __future__ import annotations

import json

import pytest
from synthetic_data import write_synthetic_dataset

from covpr.config import DataConfig, config_from_dict, load_config, resolve_image_size
from covpr.errors import ConfigError

TINY = ["train.batch_size=2", "train.kmeans_images=12", "train.kmeans_features_per_image=8", "train.num_threads=1",
        "data.val_fraction=0", "train.epochs=1", "train.max_queries_per_epoch=4"]


@pytest.fixture(scope="module")
def data32(tmp_path_factory):
    """A 32 px dataset whose spec records no camera (written by another tool): its images give the size."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=2, queries_per_scene=6, max_collaborators=1)


def with_camera(root, width: int, height: int):
    """The dataset's manifest with a camera in its spec, as the generator writes it."""
    path = root / "manifest.json"
    doc = json.loads(path.read_text())
    doc["spec"]["camera"] = {"width": width, "height": height, "hfov_deg": 90.0}
    path.write_text(json.dumps(doc))


def test_the_default_follows_the_data_and_bad_sizes_name_the_field():
    assert DataConfig().image_size == 0
    assert config_from_dict({"data": {"image_size": 0}}).data.image_size == 0
    for bad in (-1, 5000):
        with pytest.raises(ConfigError, match=r"data\.image_size: expected pixels in 1\.\.4096, or 0"):
            config_from_dict({"data": {"image_size": bad}})
    for bad in (1.5, True):  # the loader's type check names the field too
        with pytest.raises(ConfigError, match=r"data\.image_size: expected an integer"):
            config_from_dict({"data": {"image_size": bad}})


def test_resolution_takes_the_manifest_camera_then_the_images(data32, tmp_path):
    cfg, note = resolve_image_size(config_from_dict({}), data32)
    assert cfg.data.image_size == 32 and note is None  # no camera in the spec: the first database image's size
    cfg, note = resolve_image_size(config_from_dict({"data": {"image_size": 32}}), data32)
    assert cfg.data.image_size == 32 and note is None  # the same size given explicitly: nothing to say
    cfg, note = resolve_image_size(load_config("cpu"), data32)
    assert cfg.data.image_size == 128
    assert note == "training at 128 px on a 32 px dataset (data.image_size; 0 = the dataset's size)"
    import shutil

    other = tmp_path / "cam"
    shutil.copytree(data32, other)
    with_camera(other, 48, 36)  # the manifest's camera wins over the images; a non-square camera is said
    cfg, note = resolve_image_size(config_from_dict({}), other)
    assert cfg.data.image_size == 48 and note == "training at 48 px on a 48 x 36 px dataset (data.image_size; " \
                                                 "0 = the dataset's size)"


@pytest.mark.e2e
def test_covpr_train_records_the_dataset_size_and_says_when_it_trains_at_another(data32, tmp_path, capsys):
    from covpr.cli import main

    assert main(["train", "smoke", "--data", str(data32), "--out", str(tmp_path / "own"), "--no-progress",
                 "--set", "data.image_size=0", *sum((["--set", s] for s in TINY), [])]) == 0
    out = capsys.readouterr().out
    assert "training at" not in out, out
    assert "image_size = 32" in (tmp_path / "own" / "config.toml").read_text()  # what it trained at, resolved
    from covpr.models.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "own" / "checkpoints" / "last.pt").config.data.image_size == 32
    # the smoke preset's explicit 64 px on this 32 px dataset: allowed, and said in one line before training
    assert main(["train", "smoke", "--data", str(data32), "--out", str(tmp_path / "up"), "--no-progress",
                 *sum((["--set", s] for s in TINY), [])]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "training at 64 px on a 32 px dataset (data.image_size; 0 = the dataset's size)", lines
    assert lines[1].startswith("trained 1 epoch(s)")
    assert "image_size = 64" in (tmp_path / "up" / "config.toml").read_text()
