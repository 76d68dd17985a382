"""Descriptor-level fusion of the ego's descriptor with its collaborators' (docs/architecture.md section 7).

With ``s(x) = x / ||x||_2``, unit descriptors Y0 (ego) and Y1..YN (collaborators), and ``c_n = Y0 . Yn``:

- ``none``: ``Y = Y0`` (single agent).
- ``avg``: average pooling ``Y = s(mean(Y0, Y1, ..., YN))``.
- ``srf``: similarity-regularized fusion ``Y = s(Y0 + (1/N) sum_n g_n Yn)``, ``g_n = max(c_n, 0)``.
- ``srf-cluster``: the same per NetVLAD cluster block: D splits into K blocks ``V_k`` (each re-normalised),
  each block fused with its own ``g_{n,k} = max(V0_k . Vn_k, 0)`` and normalised, then concatenated and
  L2-normalised. For NetVLAD descriptors (blocks of equal norm) identical inputs give the input back.
- ``srf-learned``: srf with a learned gate, ``g_n = relu(a c_n - b)`` (``a = softplus(a_raw) > 0`` and ``b``
  learned, :class:`LearnedGate`), each collaborator moving the ego along its own direction orthogonal to Y0::

      Y = s(Y0 + sum_n h_n (Yn - c_n Y0)),   h_n = g_n / (1 + g_n max(c_n, 0))

  For one collaborator with ``c_1 >= 0`` this is exactly ``s(Y0 + g_1 Y1)``: srf with the learned gate (at
  the initial ``a = 1, b = 0`` it is srf itself). For N > 1 the per-collaborator moves are summed, not
  averaged: srf's ``1/N`` means a copy of the ego in the team reweights the other collaborators, while here
  a collaborator identical to the ego adds ``Yn - c_n Y0 = 0`` and changes nothing, for any N and any gate.

- gated SRF, ``srf-tau``, ``srf-range``, ``srf-consistent``, ``srf-learned-gate`` (:mod:`covpr.evaluation.gates` decides the gate):
  srf-learned's form with srf's gate switched by a per-collaborator 0/1 ``keep_n``::

      Y = s(Y0 + sum_n h_n (Yn - c_n Y0)),   g_n = keep_n max(c_n, 0),   h_n = g_n / (1 + g_n max(c_n, 0))

  For one collaborator, an open gate gives exactly srf and a closed one exactly Y0; a closed gate for every
  collaborator gives the single-agent descriptor, whatever they sent. ``keep_n`` depends on collaborator n
  alone (its similarity, its range, its own retrieval, their learned score), so the fusion stays permutation invariant.
- ``srf-confidence`` (beyond the paper; :func:`covpr.evaluation.gates.confidence_weights` computes ``w_n``):
  each collaborator is weighted by what the robots can know about it, ``w_n`` in [0, 1] from the measured
  range, both robots' own retrieval confidence and the agreement of their top-k lists, *not* by its
  similarity to the ego (srf's ``g_n = c_n`` discounts a good view exactly when the ego's is the degraded
  one)::

      Y = s(Y0 + sum_n h_n (Yn - c_n Y0)),   h_n = w_n / (1 + w_n c_n)

  For one collaborator this is exactly ``s(Y0 + w_1 Y1)``: ``w = 1`` is average pooling, ``w = 0`` the ego
  alone. A collaborator identical to the ego adds ``Yn - c_n Y0 = 0`` (changes nothing, for any weight),
  ``w_n`` depends on collaborator n alone (permutation invariance), and zero weights give the single-agent
  descriptor.
- ``avg-range`` (beyond the paper): ``srf-confidence``'s form with ``w_n = 1`` when the *measured* range to
  collaborator n (true distance plus the ranging noise, as ``srf-range``) is at most ``r_max``, else 0: average
  pooling with the collaborators the robots know to be near, the ego alone otherwise. ``r_max`` is chosen on
  val splits (:func:`covpr.evaluation.gates.calibrate`); the gate is decided before anything is sent.
  ``avg-range-margin`` is the same fusion with its own ``r_max``: the widest whose val R@1 is within one point
  of the best.

Properties (tested): identical inputs give the single-agent descriptor; permutation invariance over
collaborators; swapping the ego with a collaborator changes the output; unit norm; N = 0 returns the ego;
for ``srf-learned``, the gated fusions and ``srf-confidence`` also: adding a collaborator identical to the
ego changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..config import GATED_METHODS

GATED = GATED_METHODS
"""Gated SRF, ``srf-confidence`` and ``avg-range``: the gate (``keep``, a weight for srf-confidence) is computed
outside the fusion, see :mod:`covpr.evaluation.gates`."""
WEIGHTED = ("srf-confidence", "avg-range", "avg-range-margin")
"""The methods of :data:`GATED` fused in srf-confidence's form ``s(Y0 + sum_n h_n (Yn - c_n Y0))``: their ``keep``
is a weight in [0, 1] (avg-range's is 0/1)."""
METHODS = ("none", "avg", "srf", "srf-cluster", "srf-learned", *GATED)
_EPS = 1e-12


@dataclass(frozen=True)
class GateParams:
    """The values of srf-learned's gate ``g = relu(a c - b)``: ``a`` > 0 (slope), ``b`` (offset), plain floats."""

    a: float
    b: float


INITIAL_GATE = GateParams(1.0, 0.0)
"""srf-learned's gate at initialisation, ``g = max(c, 0)``: the paper's srf gate."""


def _inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


class LearnedGate(nn.Module):
    """srf-learned's two parameters; state-dict keys ``a_raw`` and ``b`` (``a = softplus(a_raw)``)."""

    def __init__(self, init: GateParams = INITIAL_GATE) -> None:
        super().__init__()
        if not init.a > 0:
            raise ValueError(f"srf-learned gate: a must be > 0, got {init.a}")
        self.a_raw = nn.Parameter(torch.tensor(_inverse_softplus(init.a), dtype=torch.float32))
        self.b = nn.Parameter(torch.tensor(float(init.b), dtype=torch.float32))

    @property
    def a(self) -> torch.Tensor:
        return F.softplus(self.a_raw)

    def params(self) -> GateParams:
        return GateParams(float(self.a.detach()), float(self.b.detach()))


def _gate_tensors(gate: LearnedGate | GateParams, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(gate, LearnedGate):
        return gate.a.to(like.dtype), gate.b.to(like.dtype)  # keeps the autograd graph for training
    if not gate.a > 0:
        raise ValueError(f"srf-learned gate: a must be > 0, got {gate.a}")
    return (torch.tensor(gate.a, dtype=like.dtype, device=like.device),
            torch.tensor(gate.b, dtype=like.dtype, device=like.device))


def fuse(
    ego: torch.Tensor,
    collaborators: torch.Tensor,
    method: str,
    num_clusters: int | None = None,
    valid: torch.Tensor | None = None,
    gate: LearnedGate | GateParams | None = None,
    keep: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fuse ``ego`` (B, D) with ``collaborators`` (B, N, D), both L2-normalised, into (B, D) unit vectors.

    valid : optional (B, N) bool, False marks padding (groups of different team sizes in one batch).
            A row with no valid collaborator returns its ego descriptor. A collaborator whose descriptor
            holds NaN or infinity counts as invalid too (dropped), so it cannot turn the fusion into NaN.
    gate  : srf-learned's gate (a :class:`LearnedGate` while training, :class:`GateParams` to evaluate);
            required for ``srf-learned``, ignored otherwise.
    keep  : (B, N) bool, the gated fusions' gate (True = fuse collaborator n); for ``srf-confidence`` (B, N)
            float weights in [0, 1] (``avg-range``: either); required for them, ignored otherwise.
    """
    if method not in METHODS:
        raise ValueError(f"fusion method: expected one of {', '.join(METHODS)}, got {method!r}")
    if ego.dim() != 2 or collaborators.dim() != 3 or collaborators.shape[::2] != ego.shape:
        raise ValueError(f"fuse: expected ego (B, D) and collaborators (B, N, D), got {tuple(ego.shape)} "
                         f"and {tuple(collaborators.shape)}")
    if method == "srf-learned" and gate is None:
        raise ValueError("srf-learned: needs the learned gate (a model trained with train.fusion = srf-learned)")
    if method in GATED and (keep is None or keep.shape != collaborators.shape[:2]):
        raise ValueError(f"{method}: needs its gate, keep (B, N) bool (covpr.evaluation.gates), got "
                         f"{None if keep is None else tuple(keep.shape)}")
    b, n, d = collaborators.shape
    if method == "none" or n == 0:
        return ego
    if valid is None:
        valid = torch.ones(b, n, dtype=torch.bool, device=ego.device)
    finite = torch.isfinite(collaborators).all(2)  # (B, N)
    if not bool(finite.all()):  # a NaN or infinite message: that collaborator sent nothing usable
        valid = valid & finite
        collaborators = torch.where(finite.unsqueeze(2), collaborators, collaborators.new_zeros(()))
    w = valid.to(ego.dtype)  # (B, N)
    count = w.sum(1, keepdim=True)  # (B, 1) number of valid collaborators
    has = count > 0
    if method == "avg":
        total = ego + (collaborators * w.unsqueeze(2)).sum(1)
        out = F.normalize(total / (1.0 + count), p=2, dim=1, eps=_EPS)
    elif method == "srf":
        g = torch.clamp((collaborators * ego.unsqueeze(1)).sum(2), min=0.0) * w  # (B, N)
        agg = (g.unsqueeze(2) * collaborators).sum(1) / count.clamp(min=1.0)  # (B, D)
        out = F.normalize(ego + agg, p=2, dim=1, eps=_EPS)
    elif method in WEIGHTED:
        c = (collaborators * ego.unsqueeze(1)).sum(2)  # (B, N) cosine to the ego
        wt = keep.to(ego.dtype).clamp(0.0, 1.0) * w  # (B, N) the collaborators' weights
        h = wt / (1.0 + wt * c).clamp(min=_EPS)  # (B, N): Y0 + h (Yn - c Y0) is parallel to Y0 + wt Yn
        tangent = collaborators - c.unsqueeze(2) * ego.unsqueeze(1)  # (B, N, D), orthogonal to the ego
        out = F.normalize(ego + (h.unsqueeze(2) * tangent).sum(1), p=2, dim=1, eps=_EPS)
    elif method == "srf-learned" or method in GATED:
        c = (collaborators * ego.unsqueeze(1)).sum(2)  # (B, N) cosine to the ego
        if method == "srf-learned":
            a, off = _gate_tensors(gate, ego)
            g = F.relu(a * c - off) * w  # (B, N)
        else:
            g = F.relu(c) * w * keep.to(ego.dtype)
        h = g / (1.0 + g * F.relu(c))  # (B, N): the srf move of one collaborator, in the tangent direction
        tangent = collaborators - c.unsqueeze(2) * ego.unsqueeze(1)  # (B, N, D), orthogonal to the ego
        out = F.normalize(ego + (h.unsqueeze(2) * tangent).sum(1), p=2, dim=1, eps=_EPS)
    else:
        if num_clusters is None or num_clusters <= 0 or d % num_clusters:
            raise ValueError(f"srf-cluster: needs NetVLAD cluster blocks (num_clusters dividing D = {d}), "
                             f"got num_clusters = {num_clusters!r}")
        k = num_clusters
        e = F.normalize(ego.reshape(b, k, d // k), p=2, dim=2, eps=_EPS)  # (B, K, D/K)
        c = F.normalize(collaborators.reshape(b, n, k, d // k), p=2, dim=3, eps=_EPS)  # (B, N, K, D/K)
        g = torch.clamp((c * e.unsqueeze(1)).sum(3), min=0.0) * w.unsqueeze(2)  # (B, N, K)
        agg = (g.unsqueeze(3) * c).sum(1) / count.clamp(min=1.0).unsqueeze(2)  # (B, K, D/K)
        blocks = F.normalize(e + agg, p=2, dim=2, eps=_EPS)
        out = F.normalize(blocks.reshape(b, d), p=2, dim=1, eps=_EPS)
    return torch.where(has, out, ego)
