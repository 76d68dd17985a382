"""GeM pooling against its direct formula, PlaceNet with GeM, and tiny training runs with GeM and with
srf-learned (real trainer, shrunk config)."""

import json

import pytest
import torch
import torch.nn.functional as F
from synthetic_data import write_synthetic_dataset

from covpr.cli import main
from covpr.config import ConfigError, config_from_dict
from covpr.models.checkpoint import load_checkpoint
from covpr.models.fusion import INITIAL_GATE, fuse
from covpr.models.gem import GeM
from covpr.models.placenet import PlaceNet, model_from_config


def direct_gem(x, p, eps):
    """The formula, one channel and one image at a time: (mean_i max(x_ic / ||x_i||, eps)^p)^(1/p)."""
    b, c, h, w = x.shape
    out = torch.zeros(b, c, dtype=x.dtype)
    for i in range(b):
        cols = x[i].reshape(c, h * w)
        cols = cols / cols.norm(dim=0, keepdim=True)
        for k in range(c):
            v = torch.clamp(cols[k], min=eps)
            out[i, k] = (v ** p).mean() ** (1.0 / p)
    return out


def test_gem_pool_equals_direct_formula():
    g = torch.Generator().manual_seed(0)
    x = torch.relu(torch.randn(2, 6, 3, 4, generator=g, dtype=torch.float64)) + 0.01  # no all-zero pixel
    gem = GeM(6, 5, p=2.5).double()
    torch.testing.assert_close(gem.pool(x), direct_gem(x, 2.5, gem.eps))
    want = F.normalize(direct_gem(x, 2.5, gem.eps) @ gem.proj.weight.T + gem.proj.bias, dim=1)
    got = gem(x)
    torch.testing.assert_close(got, want)
    assert got.shape == (2, 5)


def test_gem_limits_average_and_max():
    g = torch.Generator().manual_seed(1)
    x = torch.relu(torch.randn(2, 4, 5, 5, generator=g, dtype=torch.float64)) + 0.1
    xn = F.normalize(x, dim=1)
    gem = GeM(4, 4, p=1.0).double()
    torch.testing.assert_close(gem.pool(x), xn.mean(dim=(2, 3)))
    with torch.no_grad():
        gem.p.fill_(200.0)
    torch.testing.assert_close(gem.pool(x), xn.amax(dim=(2, 3)), rtol=0.05, atol=0.0)
    with torch.no_grad():
        gem.p.fill_(0.2)  # clamped to p = 1
    torch.testing.assert_close(gem.pool(x), xn.mean(dim=(2, 3)))


def test_square_projection_starts_as_a_rotation():
    gem = GeM(8, 8).double()
    w = gem.proj.weight
    torch.testing.assert_close(w @ w.T, torch.eye(8, dtype=torch.float64), atol=1e-6, rtol=0)  # float32 init
    x = torch.rand(3, 8, 2, 2, dtype=torch.float64)
    pooled = F.normalize(gem.pool(x), dim=1)
    out = gem(x)
    torch.testing.assert_close(out @ out.T, pooled @ pooled.T, atol=1e-6, rtol=0)


def test_p_gets_a_gradient():
    gem = GeM(4, 3)
    gem(torch.rand(2, 4, 3, 3)).sum().backward()
    assert gem.p.grad is not None and torch.isfinite(gem.p.grad)


def test_placenet_with_gem():
    cfg = config_from_dict({"model": {"layer": "layer3", "aggregator": "gem", "gem_dim": 32},
                            "train": {"fusion": "srf-learned"}})
    net = model_from_config(cfg).eval()
    assert net.output_dim == 32 and net.num_clusters is None and not hasattr(net, "netvlad")
    img = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    with torch.no_grad():
        y = net(img)
    assert y.shape == (3, 32)
    torch.testing.assert_close(y.norm(dim=1), torch.ones(3))
    assert {"gem.p", "gem.proj.weight", "fusion_gate.b"} <= set(net.state_dict())
    assert len(net.scalar_parameters()) == 3  # p, a_raw, b
    fused = net.fuse_agents(y.unsqueeze(0))
    assert fused.shape == (1, 32)
    with pytest.raises(ValueError, match="srf-cluster"):
        net.fuse_agents(y.unsqueeze(0), method="srf-cluster")


def test_gem_refuses_srf_cluster_training():
    with pytest.raises(ConfigError, match="train.fusion: srf-cluster needs NetVLAD cluster blocks"):
        config_from_dict({"model": {"aggregator": "gem"}, "train": {"fusion": "srf-cluster"}})
    with pytest.raises(ConfigError, match="model.aggregator: expected one of netvlad, gem"):
        config_from_dict({"model": {"aggregator": "vlad"}})
    with pytest.raises(ConfigError, match="srf-cluster needs NetVLAD"):
        PlaceNet("layer3", fusion="srf-cluster", aggregator="gem")


# --- tiny training runs --------------------------------------------------------------------------------
FAST = ["--no-progress"] + [x for kv in ("train.epochs=1", "train.kmeans_images=20", "train.max_queries_per_epoch=8",
                                          "train.num_negatives=4", "train.neg_pool_size=20", "data.image_size=32")
                             for x in ("--set", kv)]
GEM = ["--set", "model.aggregator=gem", "--set", "model.gem_dim=64"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "val": 1, "test": 1},
                                   size=32, room_m=(3.0, 3.0), queries_per_scene=6)


@pytest.fixture(scope="module")
def gem_single(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "gem_single"
    assert main(["train", "smoke", "--data", str(data), "--out", str(run), *FAST, *GEM]) == 0
    return run


@pytest.mark.e2e
def test_tiny_gem_run_trains_and_evaluates(gem_single, data, tmp_path):
    log = [json.loads(x) for x in (gem_single / "log.jsonl").read_text().splitlines()]
    assert not any(r["event"] == "kmeans" for r in log)  # k-means is NetVLAD's
    assert any(r["event"] == "step" and r["loss"] > 0 for r in log)
    ck = load_checkpoint(gem_single / "checkpoints/best.pt")
    assert ck.config.model.aggregator == "gem" and ck.model["gem.proj.weight"].shape == (64, 256)
    assert float(ck.model["gem.p"]) != 3.0  # p is trained (at train.scalar_lr)
    out = tmp_path / "eval"
    methods = "single,avg,reorder,srf,srf-learned"
    assert main(["eval", "--checkpoint", str(gem_single / "checkpoints/best.pt"), "--data", str(data),
                 "--methods", methods, "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == set(methods.split(",")) and m["model"]["descriptor_dim"] == 64
    assert m["srf_learned_gate"] == {"a": 1.0, "b": 0.0, "trained": False}
    assert m["methods"]["srf-learned"] == m["methods"]["srf"]  # two robots, initial gate: srf itself


@pytest.mark.e2e
def test_gem_eval_refuses_srf_cluster(gem_single, data, tmp_path, capsys):
    rc = main(["eval", "--checkpoint", str(gem_single / "checkpoints/best.pt"), "--data", str(data),
               "--methods", "single,srf-cluster", "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "srf-cluster needs NetVLAD cluster blocks" in err and "\n" not in err


@pytest.mark.e2e
def test_tiny_srf_learned_run(gem_single, data, tmp_path):
    """srf-learned trained end to end from the GeM single-agent weights (train.init_from: the gate starts
    fresh), its gate saved in the checkpoint and used by covpr eval."""
    run = tmp_path / "learned"
    assert main(["train", "smoke", "--data", str(data), "--out", str(run), *FAST, *GEM, "--set",
                 f"train.init_from={gem_single / 'checkpoints/best.pt'}", "--set", "train.fusion=srf-learned"]) == 0
    ck = load_checkpoint(run / "checkpoints/best.pt")
    a_raw, b = float(ck.model["fusion_gate.a_raw"]), float(ck.model["fusion_gate.b"])
    net = model_from_config(ck.config)
    net.load_state_dict(ck.model)
    g = net.gate_params()
    assert g != INITIAL_GATE and abs(g.b - b) < 1e-7 and g.a == pytest.approx(float(F.softplus(torch.tensor(a_raw))))
    # the trained gate keeps the properties: consistency and "a copy of the ego changes nothing"
    d = F.normalize(torch.randn(3, 4, 64, generator=torch.Generator().manual_seed(0)), dim=2)
    d[:, 1:] = F.normalize(d[:, :1] + 0.5 * d[:, 1:], dim=2)
    out = fuse(d[:, 0], d[:, 1:], "srf-learned", gate=g)
    torch.testing.assert_close(fuse(d[:, 0], d[:, :1].repeat(1, 3, 1), "srf-learned", gate=g), d[:, 0])
    torch.testing.assert_close(fuse(d[:, 0], torch.cat([d[:, 1:], d[:, :1]], 1), "srf-learned", gate=g), out)
    torch.testing.assert_close(fuse(d[:, 0], d[:, [3, 1, 2]], "srf-learned", gate=g), out)
    m = json.loads((run / "metrics.json").read_text())
    assert set(m["methods"]) == {"srf-learned"}  # validated with its own fusion
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(run / "checkpoints/best.pt"), "--data", str(data),
                 "--methods", "single,srf,srf-learned", "--out", str(out)]) == 0
    got = json.loads((out / "metrics.json").read_text())["srf_learned_gate"]
    assert got["trained"] and got["a"] == pytest.approx(g.a) and got["b"] == pytest.approx(g.b)
