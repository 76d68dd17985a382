"""fuse(): the formulas on hand-made vectors and the constraints of docs/architecture.md section 7."""

import math

import pytest
import torch
import torch.nn.functional as F

from covpr.models.fusion import fuse

METHODS = ("avg", "srf", "srf-cluster")


def unit(*rows):
    t = torch.tensor(rows, dtype=torch.float64)
    return F.normalize(t, dim=-1)


def netvlad_like(b, n, k, c, seed=0):
    """Random descriptors with NetVLAD structure: K intra-normalised blocks, then L2."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, k, c, generator=g, dtype=torch.float64)
    return F.normalize(F.normalize(x, dim=3).reshape(b, n, k * c), dim=2)


def test_srf_formula_on_hand_made_vectors():
    y0 = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    y1 = [0.6, 0.8, 0.0]  # g1 = 0.6
    y2 = [-1.0, 0.0, 0.0]  # g2 = max(-1, 0) = 0
    coll = torch.tensor([[y1, y2]], dtype=torch.float64)
    got = fuse(y0, coll, "srf")
    raw = torch.tensor([1.0 + 0.5 * 0.6 * 0.6, 0.5 * 0.6 * 0.8, 0.0], dtype=torch.float64)
    torch.testing.assert_close(got[0], raw / raw.norm())


def test_avg_formula_on_hand_made_vectors():
    y0 = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    coll = torch.tensor([[[0.0, 1.0]]], dtype=torch.float64)
    got = fuse(y0, coll, "avg")
    torch.testing.assert_close(got[0], torch.tensor([1.0, 1.0], dtype=torch.float64) / math.sqrt(2))


def test_srf_cluster_formula_on_hand_made_vectors():
    # D = 4, K = 2 blocks of 2. Ego blocks (1,0),(0,1); collaborator blocks (0.6,0.8),(0,-1).
    y0 = unit([1.0, 0.0, 0.0, 1.0])
    c = unit([0.6, 0.8, 0.0, -1.0]).unsqueeze(1)
    got = fuse(y0, c, "srf-cluster", num_clusters=2)
    b1 = torch.tensor([1 + 0.6 * 0.6, 0.6 * 0.8], dtype=torch.float64)  # g = 0.6
    b2 = torch.tensor([0.0, 1.0], dtype=torch.float64)  # g = max(-1, 0) = 0
    expect = torch.cat([b1 / b1.norm(), b2 / b2.norm()])
    torch.testing.assert_close(got[0], expect / expect.norm())
    # differs from global srf on the same vectors
    assert not torch.allclose(got, fuse(y0, c, "srf"))


@pytest.mark.parametrize("method", METHODS)
def test_consistency_identical_inputs_give_input(method):
    y = netvlad_like(3, 1, 4, 5)[:, 0]
    coll = y.unsqueeze(1).repeat(1, 3, 1)
    torch.testing.assert_close(fuse(y, coll, method, num_clusters=4), y)


@pytest.mark.parametrize("method", METHODS)
def test_permutation_invariance_and_unit_norm(method):
    d = netvlad_like(4, 4, 4, 5, seed=1)
    ego, coll = d[:, 0], d[:, 1:]
    a = fuse(ego, coll, method, num_clusters=4)
    b = fuse(ego, coll[:, [2, 0, 1]], method, num_clusters=4)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a.norm(dim=1), torch.ones(4, dtype=torch.float64))


@pytest.mark.parametrize("method", ("srf", "srf-cluster"))
def test_swapping_ego_and_collaborator_changes_output(method):
    d = netvlad_like(2, 2, 4, 5, seed=2)
    # make similarities positive so that the collaborator contributes
    d[:, 1] = F.normalize(d[:, 0] + 0.8 * d[:, 1], dim=1)
    a = fuse(d[:, 0], d[:, 1:], method, num_clusters=4)
    b = fuse(d[:, 1], d[:, :1], method, num_clusters=4)
    assert (a - b).abs().max() > 1e-3


@pytest.mark.parametrize("method", ("none", *METHODS))
def test_no_collaborators_returns_ego(method):
    ego = netvlad_like(2, 1, 4, 5)[:, 0]
    out = fuse(ego, ego.new_zeros(2, 0, 20), method, num_clusters=4)
    assert torch.equal(out, ego)


@pytest.mark.parametrize("method", METHODS)
def test_padding_mask_equals_smaller_team(method):
    d = netvlad_like(1, 4, 4, 5, seed=3)
    ego, coll = d[:, 0], d[:, 1:]
    small = fuse(ego, coll[:, :2], method, num_clusters=4)
    padded = fuse(ego, coll, method, num_clusters=4, valid=torch.tensor([[True, True, False]]))
    torch.testing.assert_close(small, padded)
    none_valid = fuse(ego, coll, method, num_clusters=4, valid=torch.zeros(1, 3, dtype=torch.bool))
    assert torch.equal(none_valid, ego)


def test_none_is_ego_and_bad_method_raises():
    d = netvlad_like(2, 3, 4, 5)
    assert torch.equal(fuse(d[:, 0], d[:, 1:], "none"), d[:, 0])
    with pytest.raises(ValueError, match="expected one of"):
        fuse(d[:, 0], d[:, 1:], "max")
    with pytest.raises(ValueError, match="num_clusters"):
        fuse(d[:, 0], d[:, 1:], "srf-cluster", num_clusters=3)
