"""ResNet18 key layout, NetVLAD against a naive per-cluster loop, PlaceNet shapes."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from covpr.errors import UsageError
from covpr.models.backbone import ResNet18, load_backbone_weights
from covpr.models.netvlad import NetVLAD
from covpr.models.placenet import PlaceNet


def torchvision_resnet18_layout() -> dict[str, tuple[int, ...]]:
    """torchvision.models.resnet18().state_dict() keys and shapes, written out by hand."""
    out: dict[str, tuple[int, ...]] = {}

    def bn(prefix, c):
        for name, shape in (("weight", (c,)), ("bias", (c,)), ("running_mean", (c,)), ("running_var", (c,)),
                            ("num_batches_tracked", ())):
            out[f"{prefix}.{name}"] = shape

    out["conv1.weight"] = (64, 3, 7, 7)
    bn("bn1", 64)
    cin = 64
    for li, cout in enumerate((64, 128, 256, 512), start=1):
        for bi in range(2):
            p = f"layer{li}.{bi}"
            first_in = cin if bi == 0 else cout
            out[f"{p}.conv1.weight"] = (cout, first_in, 3, 3)
            bn(f"{p}.bn1", cout)
            out[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
            bn(f"{p}.bn2", cout)
            if bi == 0 and li > 1:
                out[f"{p}.downsample.0.weight"] = (cout, cin, 1, 1)
                bn(f"{p}.downsample.1", cout)
        cin = cout
    out["fc.weight"] = (1000, 512)
    out["fc.bias"] = (1000,)
    return out


def fake_torchvision_state(seed=0):
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, shape in torchvision_resnet18_layout().items():
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(7)
        elif k.endswith("running_var"):
            state[k] = torch.rand(shape, generator=g) + 0.5
        else:
            state[k] = torch.randn(shape, generator=g)
    return state


def test_full_resnet18_has_exact_torchvision_layout():
    ours = {k: tuple(v.shape) for k, v in ResNet18(truncate=None).state_dict().items()}
    assert ours == torchvision_resnet18_layout()


@pytest.mark.parametrize("layer,channels", [("layer3", 256), ("layer4", 512)])
def test_torchvision_state_loads_into_truncated_resnet(tmp_path, layer, channels):
    state = fake_torchvision_state()
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    net = ResNet18(truncate=layer)
    load_backbone_weights(net, str(path))
    own = net.state_dict()
    assert "fc.weight" not in own and ("layer4.0.conv1.weight" in own) == (layer == "layer4")
    for k, v in own.items():
        assert torch.equal(v, state[k]), k
    net.eval()
    y = net(torch.randn(2, 3, 64, 64))
    stride = 16 if layer == "layer3" else 32
    assert y.shape == (2, channels, 64 // stride, 64 // stride)


def test_wrong_shape_weights_rejected(tmp_path):
    state = fake_torchvision_state()
    state["conv1.weight"] = torch.zeros(32, 3, 7, 7)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(UsageError, match="conv1.weight"):
        load_backbone_weights(ResNet18("layer3"), str(path))
    with pytest.raises(UsageError, match="model.weights"):
        load_backbone_weights(ResNet18("layer3"), str(tmp_path / "missing.pth"))


def naive_netvlad(x, conv_w, conv_b, centroids):
    """Per-sample, per-cluster loop straight from the paper's definition."""
    b, c, h, w = x.shape
    k = centroids.shape[0]
    out = []
    for i in range(b):
        feats = x[i].reshape(c, h * w).T  # (HW, C)
        feats = feats / feats.norm(dim=1, keepdim=True)
        logits = feats @ conv_w.T + conv_b  # (HW, K)
        a = torch.softmax(logits, dim=1)
        blocks = []
        for kk in range(k):
            v = torch.zeros(c, dtype=x.dtype)
            for p in range(h * w):
                v += a[p, kk] * (feats[p] - centroids[kk])
            blocks.append(v / v.norm())
        vec = torch.cat(blocks)
        out.append(vec / vec.norm())
    return torch.stack(out)


def test_vectorised_netvlad_equals_naive_loop():
    torch.manual_seed(0)
    nv = NetVLAD(num_clusters=5, dim=8).double()
    x = torch.randn(3, 8, 4, 3, dtype=torch.float64)
    ref = naive_netvlad(x, nv.conv.weight[:, :, 0, 0], nv.conv.bias, nv.centroids)
    got = nv(x)
    assert got.shape == (3, 40)
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(got.norm(dim=1), torch.ones(3, dtype=torch.float64))


def test_netvlad_init_gives_sharp_assignment_to_nearest_centroid():
    rng = np.random.default_rng(0)
    cent = rng.normal(size=(4, 16)).astype(np.float32)
    cent /= np.linalg.norm(cent, axis=1, keepdims=True)
    feats = cent[rng.integers(0, 4, 200)] + 0.05 * rng.normal(size=(200, 16)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    nv = NetVLAD(4, 16)
    alpha = nv.init_params(cent, feats)
    assert alpha > 0
    x = torch.as_tensor(feats).T.reshape(1, 16, 200, 1)
    with torch.no_grad():
        a = F.softmax(nv.conv(x).flatten(2), dim=1)[0]  # (K, M)
    nearest = torch.cdist(torch.as_tensor(feats), torch.as_tensor(cent)).argmin(1)
    assert torch.equal(a.argmax(0), nearest)
    assert float(a.max(0).values.mean()) > 0.9


def test_placenet_descriptor_shape_and_norm():
    net = PlaceNet("layer3", num_clusters=4).eval()
    imgs = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        d = net(imgs)
    assert d.shape == (2, 4 * 256)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2))


class _Payload:
    """A pickle that creates a folder when unpickled: what a planted file in the hub cache could run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os
        return (os.mkdir, (self.marker,))


def test_planted_hub_cache_file_is_neither_run_nor_loaded(tmp_path, monkeypatch):
    from covpr.models import backbone

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    planted = backbone.imagenet_weights_path()
    assert planted.startswith(str(tmp_path))
    import os
    os.makedirs(os.path.dirname(planted))
    marker = tmp_path / "payload_ran"
    torch.save({"conv1.weight": _Payload(marker)}, planted)
    with pytest.raises(UsageError, match="sha256"):
        load_backbone_weights(ResNet18("layer3"), "imagenet")
    assert not marker.exists()
    # Even a file whose hash matched would be unpickled with weights_only=True: the payload cannot run.
    with pytest.raises(UsageError, match="cannot read"):
        backbone._load_state_file(planted, "model.weights = 'imagenet'")
    assert not marker.exists()
    with pytest.raises(UsageError, match="cannot read"):
        load_backbone_weights(ResNet18("layer3"), planted)  # the same file given as a path
    assert not marker.exists()
