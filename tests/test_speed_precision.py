"""train.precision: the strict option, bf16 autocast + channels_last agreeing with fp32, the batched
gather equal to the naive concatenation, and a bf16 training epoch on a tiny synthetic dataset."""

import pytest
import torch
from synthetic_data import write_synthetic_dataset

from covpr.cli import main
from covpr.config import load_config
from covpr.errors import ConfigError
from covpr.evaluation.descriptors import embed
from covpr.models.placenet import build_placenet
from covpr.models.precision import prepare_model
from covpr.training.trainer import Trainer


def test_unknown_precision_is_a_config_error():
    with pytest.raises(ConfigError, match=r"train\.precision: expected one of fp32, bf16, auto, got 'fp16'"):
        load_config("smoke", ["train.precision=fp16"])
    assert load_config("smoke").train.precision == "fp32"


def test_bad_precision_on_the_command_line_is_exit_2(tmp_path, capsys):
    code = main(["train", "smoke", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                 "--set", "train.precision=half"])
    assert code == 2
    assert "train.precision" in capsys.readouterr().err


def test_bf16_embedding_matches_fp32_and_rows_select():
    torch.manual_seed(0)
    net = build_placenet("layer3", 4, "none")
    images = torch.randint(0, 256, (6, 3, 48, 48), dtype=torch.uint8)
    ref = embed(net, images, batch_size=4)
    rows = torch.tensor([5, 0, 3])
    assert torch.equal(embed(net, images, batch_size=2, rows=rows), embed(net, images[rows], batch_size=2))
    prepare_model(net, "bf16")
    assert net.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    got = embed(net, images, batch_size=4, precision="bf16")
    assert got.dtype == torch.float32 and got.shape == ref.shape
    torch.testing.assert_close(got.norm(dim=1), torch.ones(6))
    assert (got * ref).sum(1).min() > 0.98  # cosine similarity of the bf16 and fp32 descriptors


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "test": 1}, size=32,
                                   queries_per_scene=4, max_collaborators=1)


def test_bf16_epoch_trains_fp32_weights(data, tmp_path):
    cfg = load_config("smoke", ["train.precision=bf16", "train.kmeans_images=20", "data.val_fraction=0",
                                "data.image_size=32", "train.margin=10"])  # a wide margin: every query steps
    tr = Trainer(cfg, data, tmp_path / "run", progress=False)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    agent_rows, db_rows = torch.tensor([3, 0, 3]), torch.tensor([7, 1])
    got = tr.gather_images(agent_rows, db_rows)
    naive = torch.cat([tr.images.agents[agent_rows], tr.images.database[db_rows]])
    assert torch.equal(got, naive) and got.is_contiguous(memory_format=torch.channels_last)
    rec = tr.run_epoch()
    assert rec["images"] > 0 and rec["loss"] > 0
    after = tr.model.state_dict()
    assert all(v.dtype == before[k].dtype for k, v in after.items())
    assert any(not torch.equal(after[k], before[k]) for k in before if before[k].is_floating_point())
