"""fuse(): the formulas on hand-made vectors and the constraints of docs/architecture.md section 7
(consistency, permutation invariance, asymmetry, unit norm), plus srf-learned's "a copy of the ego changes
nothing" at its initial gate, at other gates and after training steps."""

import math

import pytest
import torch
import torch.nn.functional as F

from covpr.models.fusion import INITIAL_GATE, GateParams, LearnedGate, fuse

METHODS = ("avg", "srf", "srf-cluster", "srf-learned")
GATE = GateParams(1.7, -0.3)  # g = relu(1.7 c + 0.3): open even for the near-orthogonal random vectors below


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
    torch.testing.assert_close(fuse(y, coll, method, num_clusters=4, gate=GATE), y)


@pytest.mark.parametrize("method", METHODS)
def test_permutation_invariance_and_unit_norm(method):
    d = netvlad_like(4, 4, 4, 5, seed=1)
    ego, coll = d[:, 0], d[:, 1:]
    a = fuse(ego, coll, method, num_clusters=4, gate=GATE)
    b = fuse(ego, coll[:, [2, 0, 1]], method, num_clusters=4, gate=GATE)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a.norm(dim=1), torch.ones(4, dtype=torch.float64))


@pytest.mark.parametrize("method", ("srf", "srf-cluster", "srf-learned"))
def test_swapping_ego_and_collaborator_changes_output(method):
    d = netvlad_like(2, 2, 4, 5, seed=2)
    # make similarities positive so that the collaborator contributes
    d[:, 1] = F.normalize(d[:, 0] + 0.8 * d[:, 1], dim=1)
    a = fuse(d[:, 0], d[:, 1:], method, num_clusters=4, gate=GATE)
    b = fuse(d[:, 1], d[:, :1], method, num_clusters=4, gate=GATE)
    assert (a - b).abs().max() > 1e-3


@pytest.mark.parametrize("method", ("none", *METHODS))
def test_no_collaborators_returns_ego(method):
    ego = netvlad_like(2, 1, 4, 5)[:, 0]
    out = fuse(ego, ego.new_zeros(2, 0, 20), method, num_clusters=4, gate=GATE)
    assert torch.equal(out, ego)


@pytest.mark.parametrize("method", METHODS)
def test_padding_mask_equals_smaller_team(method):
    d = netvlad_like(1, 4, 4, 5, seed=3)
    ego, coll = d[:, 0], d[:, 1:]
    small = fuse(ego, coll[:, :2], method, num_clusters=4, gate=GATE)
    padded = fuse(ego, coll, method, num_clusters=4, valid=torch.tensor([[True, True, False]]), gate=GATE)
    torch.testing.assert_close(small, padded)
    none_valid = fuse(ego, coll, method, num_clusters=4, valid=torch.zeros(1, 3, dtype=torch.bool), gate=GATE)
    assert torch.equal(none_valid, ego)


def test_none_is_ego_and_bad_method_raises():
    d = netvlad_like(2, 3, 4, 5)
    assert torch.equal(fuse(d[:, 0], d[:, 1:], "none"), d[:, 0])
    with pytest.raises(ValueError, match="expected one of"):
        fuse(d[:, 0], d[:, 1:], "max")
    with pytest.raises(ValueError, match="num_clusters"):
        fuse(d[:, 0], d[:, 1:], "srf-cluster", num_clusters=3)
    with pytest.raises(ValueError, match="srf-learned: needs the learned gate"):
        fuse(d[:, 0], d[:, 1:], "srf-learned")


# --- srf-learned --------------------------------------------------------------------------------------
def test_srf_learned_formula_on_hand_made_vectors():
    y0 = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    y1 = [0.6, 0.8, 0.0]  # c = 0.6, g = relu(2 * 0.6 - 0.2) = 1, h = 1 / (1 + 0.6) = 0.625, tangent (0, 0.8, 0)
    y2 = [0.0, 0.0, 1.0]  # c = 0, g = relu(-0.2) = 0
    got = fuse(y0, torch.tensor([[y1, y2]], dtype=torch.float64), "srf-learned", gate=GateParams(2.0, 0.2))
    raw = torch.tensor([1.0, 0.625 * 0.8, 0.0], dtype=torch.float64)
    torch.testing.assert_close(got[0], raw / raw.norm())
    # one collaborator: exactly srf with the learned gate, s(Y0 + g Y1)
    one = fuse(y0, torch.tensor([[y1]], dtype=torch.float64), "srf-learned", gate=GateParams(2.0, 0.2))
    srf_with_gate = y0 + 1.0 * torch.tensor([y1], dtype=torch.float64)
    torch.testing.assert_close(one, srf_with_gate / srf_with_gate.norm())


def positively_correlated(b, n, d, seed):
    """(B, N+1, D) unit rows, each collaborator a noisy copy of the ego (cosine > 0, as in a real team)."""
    g = torch.Generator().manual_seed(seed)
    ego = torch.randn(b, 1, d, generator=g, dtype=torch.float64)
    rows = torch.cat([ego, ego + 0.9 * torch.randn(b, n, d, generator=g, dtype=torch.float64)], 1)
    return F.normalize(rows, dim=2)


def test_srf_learned_at_initial_gate_is_srf_for_one_collaborator():
    d = positively_correlated(5, 1, 16, seed=4)
    a = fuse(d[:, 0], d[:, 1:], "srf-learned", gate=INITIAL_GATE)
    torch.testing.assert_close(a, fuse(d[:, 0], d[:, 1:], "srf"))
    torch.testing.assert_close(fuse(d[:, 0], d[:, 1:], "srf-learned", gate=LearnedGate()), a)


def trained_gate(steps=5):
    """A LearnedGate after Adam steps on a triplet-like objective (its values are no longer the initial ones)."""
    gate = LearnedGate()
    opt = torch.optim.Adam(gate.parameters(), lr=0.1)
    d = positively_correlated(8, 2, 16, seed=5).float()
    target = F.normalize(d[:, 0] + 0.5 * d[:, 1], dim=1)
    for _ in range(steps):
        loss = -(fuse(d[:, 0], d[:, 1:], "srf-learned", gate=gate) * target).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return gate


def gates():
    return {"initial": INITIAL_GATE, "custom": GateParams(0.4, 0.3), "open": GATE, "trained": trained_gate()}


def test_training_steps_move_the_gate():
    g = trained_gate()
    assert g.a_raw.grad is not None and g.b.grad is not None
    p = g.params()
    assert abs(p.a - 1.0) > 1e-2 and abs(p.b) > 1e-2 and p.a > 0


@pytest.mark.parametrize("name", ("initial", "custom", "open", "trained"))
def test_srf_learned_properties(name):
    gate = gates()[name]
    d = positively_correlated(4, 3, 16, seed=6)
    if isinstance(gate, LearnedGate):
        d = d.float()
    ego, coll = d[:, 0], d[:, 1:]
    with torch.no_grad():
        out = fuse(ego, coll, "srf-learned", gate=gate)
        # consistency: identical inputs give the ego descriptor
        torch.testing.assert_close(fuse(ego, ego.unsqueeze(1).repeat(1, 3, 1), "srf-learned", gate=gate), ego)
        # permutation invariance and unit norm
        torch.testing.assert_close(fuse(ego, coll[:, [2, 0, 1]], "srf-learned", gate=gate), out)
        torch.testing.assert_close(out.norm(dim=1), torch.ones_like(out[:, 0]))
        # a collaborator identical to the ego changes nothing, for N = 3 (the mean of srf would reweight)
        with_copy = torch.cat([coll, ego.unsqueeze(1)], 1)
        torch.testing.assert_close(fuse(ego, with_copy, "srf-learned", gate=gate), out)
        torch.testing.assert_close(fuse(ego, torch.cat([ego.unsqueeze(1), with_copy], 1), "srf-learned",
                                        gate=gate), out)
        # asymmetric: swapping the ego and a collaborator changes the output
        swapped = fuse(coll[:, 0], torch.cat([ego.unsqueeze(1), coll[:, 1:]], 1), "srf-learned", gate=gate)
        assert (swapped - out).abs().max() > 1e-3
        # the collaborators do contribute
        assert (out - ego).abs().max() > 1e-3


def test_srf_mean_is_changed_by_a_copy_of_the_ego():
    """The property srf-learned adds is not trivial: srf's 1/N reweights the others when a copy joins."""
    d = positively_correlated(4, 3, 16, seed=6)
    ego, coll = d[:, 0], d[:, 1:]
    base = fuse(ego, coll, "srf")
    assert (fuse(ego, torch.cat([coll, ego.unsqueeze(1)], 1), "srf") - base).abs().max() > 1e-3


def test_gate_parameters_live_in_state_dict_and_get_gradients():
    from covpr.models.placenet import PlaceNet

    net = PlaceNet("layer3", num_clusters=2, fusion="srf-learned")
    keys = set(net.state_dict())
    assert {"fusion_gate.a_raw", "fusion_gate.b"} <= keys
    assert "fusion_gate.a_raw" not in PlaceNet("layer3", num_clusters=2, fusion="srf").state_dict()
    d = positively_correlated(3, 2, 16, seed=7).float().requires_grad_(False)
    net.fuse_agents(d).sum().backward()
    assert net.fusion_gate.a_raw.grad is not None and net.fusion_gate.b.grad is not None
    with torch.no_grad():
        net.fusion_gate.b.fill_(0.25)
    other = PlaceNet("layer3", num_clusters=2, fusion="srf-learned")
    other.load_state_dict(net.state_dict())
    assert other.gate_params() == net.gate_params() and abs(other.gate_params().b - 0.25) < 1e-7
    # a model trained without srf-learned evaluates it with srf's gate (cross-evaluation)
    assert PlaceNet("layer3", num_clusters=2, fusion="none").gate_params() == INITIAL_GATE
