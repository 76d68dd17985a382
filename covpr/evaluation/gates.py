"""The gates of gated SRF (``srf-tau``, ``srf-range``, ``srf-consistent``, ``srf-learned-gate``; the fusion itself is
:func:`covpr.models.fusion.fuse`): which collaborators an ego fuses, and how each gate's one parameter is
chosen on data that is never the test split.

Per collaborator n of a query group (c_n = Y0 . Yn, r_n the true ego-to-collaborator distance, metres):

- ``srf-tau``: fuse when ``c_n > tau``. Needs collaborator n's descriptor (no bytes saved).
- ``srf-range``: fuse when the *measured* range ``|r_n + e_n| <= r_max``, ``e_n ~ N(0, sigma^2)`` with
  ``sigma = eval.range_noise_m`` (UWB ranging or shared odometry; 0.3 m by default), drawn reproducibly
  from the dataset's seed, the query id and n (:func:`measured_range`). Decided before anything is sent: a
  closed gate saves the whole descriptor.
- ``srf-consistent``: fuse when the two robots' own retrievals agree: one of the collaborator's top-k
  database images lies within ``eval.threshold_m`` of one of the ego's top-k (database poses are known to
  every robot). Each robot retrieves with its own descriptor; the collaborator sends its k database
  indices (4k bytes) first and its descriptor only when asked.
- ``srf-learned-gate``: fuse when a logistic score of query-time evidence ``p_n = sigmoid(w . z_n + b) >
  p_min``; ``z_n`` are the standardised :data:`LEARNED_FEATURES` (the similarity c_n, each robot's top-1
  database similarity, each robot's descriptor against the other's top-1 database image, and how far apart
  the two robots' top-5 database images lie). ``w, b`` are fit (ridge-regularised logistic regression,
  Newton steps, deterministic) to predict a shared view (``overlap_n >= SHARED_OVERLAP``) on the calibration
  splits, a mix of near and far collaborators; ``p_min`` is then chosen like ``tau``. Needs collaborator n's
  descriptor (no bytes saved).
- ``srf-confidence`` (not a 0/1 gate: a weight, :func:`confidence_weights`; the fusion is
  :func:`covpr.models.fusion.fuse`, ``Y = s(Y0 + w_1 Y1)`` for one collaborator, average pooling at ``w =
  1``): ``w_n = min(1, s * p_n)`` when ``p_n > p_min``, else 0, with ``p_n = sigmoid(w . z_n + b)`` a logistic
  score of :data:`CONFIDENCE_FEATURES`, what the robots can know without comparing their descriptors: the
  measured range (with its noise, as ``srf-range``), each robot's own retrieval confidence (top-1 similarity
  and top-1 minus top-2 margin against the database) and how far apart their top-5 database images lie.
  Never the similarity ``c_n`` to the ego: srf weights by it and so discounts a good view exactly when the
  ego's view is the degraded one. ``w, b`` are fit to predict that the collaborator's own top-1 database
  image lies within ``eval.threshold_m`` of the ego (the collaborator alone would localise it) on the
  calibration splits; ``p_min`` (the percentiles of the calibration scores, and -1) and ``s`` (1, 2 or 4) are
  then chosen together by R@1 like ``tau`` (ties: the least total weight). Before its descriptor the
  collaborator sends its two similarities and its 5 database indices (about 30 bytes; the range the robots
  measure themselves), and its descriptor is needed only when ``w_n > 0``.
- ``avg-range`` (fused as ``srf-confidence`` with 0/1 weights, so one collaborator at weight 1 is average
  pooling): ``w_n = 1`` when the measured range (as ``srf-range``) is at most its own ``r_max``, chosen on the
  same grid by the R@1 of *this* fusion. Averaging gains most where the views are shared and loses most where
  they are not; the range is what the robots know of that before anything is sent.
- ``avg-range-margin``: ``avg-range`` with the *widest* ``r_max`` of the grid whose calibration R@1 is within
  :data:`GATE_MARGIN` (one point) of the best: it fuses wherever the val splits do not show a loss beyond the
  non-inferiority margin, instead of wherever they show a gain (a val split without degraded ego views, where
  averaging pays, otherwise closes the gate). Added after the quality curve showed that closing.

Calibration (:func:`calibrate`): on calibration splits (the study: the val splits of ``gibson_like``,
collaborators within 1 m, and ``gibson_far``, 0.5 to 8 m, both in held-out buildings, so the gates see
collaborators that share the view and ones that do not; ``covpr eval``: the evaluated dataset's val split,
else its train split, or ``--calibrate-on``), each gate's parameter is the value of a fixed grid that
maximises R@1 of the fused descriptor over all their groups; ties go to the value that fuses least. The grid for ``tau`` is the 0, 5, ..., 100th
percentiles of the calibration similarities (and -1: always fuse); ``r_max`` 0 to 8 m in 0.5 m steps;
``k`` 1, 3, 5 or 10; ``p_min`` the percentiles of the calibration scores. The chosen values and the whole objective are recorded (:class:`GateCalibration`).
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..models.fusion import GATED
from .descriptors import Descriptors
from .recall import hits_at_k

TAU_PERCENTILES = tuple(range(0, 101, 5))
RANGE_GRID_M = tuple(x / 2 for x in range(17))
K_GRID = (1, 3, 5, 10)
DEFAULT_RANGE_NOISE_M = 0.3
LEARNED_FEATURES = ("similarity", "ego_top1", "collaborator_top1", "collaborator_vs_ego_top1",
                    "ego_vs_collaborator_top1", "log_top5_gap_m")
"""The learned gate's inputs per collaborator n (cosines; the gap is log(1 + metres), capped at AGREE_CAP_M)."""
SHARED_OVERLAP = 0.3
AGREE_K = 5
AGREE_CAP_M = 20.0
RIDGE = 1e-2
CONFIDENCE_FEATURES = ("log_range_m", "ego_top1", "collaborator_top1", "ego_margin", "collaborator_margin",
                       "log_top5_gap_m")
"""srf-confidence's inputs per collaborator n: log(1 + measured range in metres); each robot's own top-1
database similarity and its top-1 minus top-2 margin; log(1 + metres between the two robots' closest top-5
database images, capped at AGREE_CAP_M). No similarity between the two robots' descriptors."""
GATE_MARGIN = 0.01
"""avg-range-margin: the widest gate whose calibration R@1 is at most this far (recall fraction) below the best."""
CONFIDENCE_SCALES = (1.0, 2.0, 4.0)
"""The grid of srf-confidence's scale s: ``w = min(1, s p)`` above the threshold."""


@dataclass(frozen=True)
class GateCalibration:
    """The gates' parameters and where they were chosen.

    tau          : srf-tau's cosine threshold.
    range_max_m  : srf-range's largest measured range fused, metres.
    consistent_k : srf-consistent's list length.
    range_noise_m: sigma of the range noise, metres (calibration and evaluation use the same).
    learned      : srf-learned-gate's model: ``features``, ``mean``, ``std``, ``weights`` (per feature),
                   ``bias``, ``threshold`` (p_min), ``positives`` / ``collaborators`` it was fit on.
    source       : what they were calibrated on (dataset, split, groups).
    objective    : method -> {"grid": [...], "recall@1": [...], "fused": [...]} on the calibration split.
    confidence   : srf-confidence's model: as ``learned`` (of :data:`CONFIDENCE_FEATURES`), plus ``scale``.
    avg_range_max_m: avg-range's largest measured range averaged, metres (nan: a calibration made before it).
    avg_margin_max_m: avg-range-margin's, metres (nan likewise).
    """

    tau: float
    range_max_m: float
    consistent_k: int
    range_noise_m: float = DEFAULT_RANGE_NOISE_M
    learned: Mapping[str, Any] = field(default_factory=dict)
    source: str = ""
    objective: Mapping[str, Mapping[str, list]] = field(default_factory=dict, repr=False)
    confidence: Mapping[str, Any] = field(default_factory=dict)
    avg_range_max_m: float = math.nan
    avg_margin_max_m: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def covers(self, methods: Sequence[str]) -> bool:
        """Does this calibration hold the parameters of every gated method of ``methods`` (one made before a
        method existed lacks it)?"""
        lacks = {"srf-learned-gate": not self.learned, "srf-confidence": not self.confidence,
                 "avg-range": not math.isfinite(self.avg_range_max_m),
                 "avg-range-margin": not math.isfinite(self.avg_margin_max_m)}
        return not any(lacks.get(m, False) for m in methods)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GateCalibration:
        return cls(float(d["tau"]), float(d["range_max_m"]), int(d["consistent_k"]), float(d["range_noise_m"]),
                   dict(d.get("learned", {})), str(d.get("source", "")), dict(d.get("objective", {})),
                   dict(d.get("confidence", {})), float(d.get("avg_range_max_m", math.nan)),
                   float(d.get("avg_margin_max_m", math.nan)))


def similarities(desc: Descriptors) -> np.ndarray:
    """(Q, N) cosine c_n = Y0 . Yn of each collaborator (0 where there is none)."""
    c = np.einsum("qd,qnd->qn", desc.agents[:, 0].astype(np.float64), desc.agents[:, 1:].astype(np.float64))
    return np.where(desc.valid[:, 1:], c, 0.0)


def measured_range(split, noise_m: float) -> np.ndarray:
    """(Q, N) ranges a robot would measure to each collaborator, metres: ``|r_n + e_n|``, ``e_n ~ N(0,
    noise_m^2)`` drawn from (the dataset's seed, query id, n), so every evaluation of a dataset sees the
    same noise; inf where there is no collaborator."""
    q = len(split.queries)
    n = max(split.max_agents - 1, 0)
    out = np.full((q, n), np.inf)
    seed = int(split.manifest.spec.get("seed", 0)) if isinstance(split.manifest.spec, Mapping) else 0
    for i, g in enumerate(split.queries):
        for j, r in enumerate(g.distance_m):
            h = hashlib.sha256(f"range:{seed}:{g.query_id}:{j}".encode()).digest()
            e = np.random.default_rng(int.from_bytes(h[:8], "little")).standard_normal() * noise_m
            out[i, j] = abs(float(r) + e)
    return out


def agreement(desc: Descriptors, split, k: int, radius_m: float) -> np.ndarray:
    """(Q, N) bool: does one of collaborator n's own top-k database images lie within ``radius_m`` of one of
    the ego's own top-k (same scene)?"""
    from .retrieval import retrieve

    q, a, d = desc.agents.shape
    idx = retrieve(desc.database, desc.agents.reshape(q * a, d), k)[1].reshape(q, a, k)
    pos, scene = split.db_position, split.db_scene
    out = np.zeros((q, a - 1), bool)
    for i in range(q):
        e = idx[i, 0][idx[i, 0] >= 0]
        for j in range(1, a):
            if not desc.valid[i, j]:
                continue
            c = idx[i, j][idx[i, j] >= 0]
            if len(e) and len(c):
                near = np.linalg.norm(pos[e][:, None] - pos[c][None], axis=2) <= radius_m
                out[i, j - 1] = bool((near & (scene[e][:, None] == scene[c][None])).any())
    return out


def learned_features(desc: Descriptors, split) -> np.ndarray:
    """(Q, N, F) the learned gate's :data:`LEARNED_FEATURES` of each collaborator (0 where there is none)."""
    from .retrieval import retrieve

    q, a, d = desc.agents.shape
    sims, idx = retrieve(desc.database, desc.agents.reshape(q * a, d), AGREE_K)
    sims, idx = sims.reshape(q, a, AGREE_K), idx.reshape(q, a, AGREE_K)
    db = desc.database.astype(np.float64)
    ego, coll = desc.agents[:, 0].astype(np.float64), desc.agents[:, 1:].astype(np.float64)
    top1 = db[np.maximum(idx[:, :, 0], 0)]  # (Q, A, D) each agent's best database image
    gap = _top_gap(desc, split, idx)
    f = np.stack([similarities(desc),
                  np.repeat(sims[:, :1, 0].astype(np.float64), a - 1, axis=1),
                  sims[:, 1:, 0].astype(np.float64),
                  np.einsum("qnd,qd->qn", coll, top1[:, 0]),
                  np.einsum("qd,qnd->qn", ego, top1[:, 1:]),
                  np.log1p(gap)], axis=2)
    return np.where(desc.valid[:, 1:, None], np.nan_to_num(f, neginf=-1.0), 0.0)


def _top_gap(desc: Descriptors, split, idx: np.ndarray) -> np.ndarray:
    """(Q, N) metres between the closest pair of the ego's and collaborator n's own top-k database images
    (idx (Q, A, k), -1 = none), :data:`AGREE_CAP_M` across scenes, without a list or without a collaborator."""
    q, a = idx.shape[:2]
    pos, scene = split.db_position, split.db_scene
    gap = np.full((q, a - 1), AGREE_CAP_M)
    for i in range(q):
        e = idx[i, 0][idx[i, 0] >= 0]
        for j in range(1, a):
            c = idx[i, j][idx[i, j] >= 0]
            if desc.valid[i, j] and len(e) and len(c):
                dist = np.linalg.norm(pos[e][:, None] - pos[c][None], axis=2)
                dist = np.where(scene[e][:, None] == scene[c][None], dist, AGREE_CAP_M)
                gap[i, j - 1] = min(float(dist.min()), AGREE_CAP_M)
    return gap


def _own_retrieval(desc: Descriptors) -> tuple[np.ndarray, np.ndarray]:
    """Each agent's own top :data:`AGREE_K` database similarities and indices, (Q, A, k) each."""
    from .retrieval import retrieve

    q, a, d = desc.agents.shape
    sims, idx = retrieve(desc.database, desc.agents.reshape(q * a, d), AGREE_K)
    return sims.reshape(q, a, AGREE_K), idx.reshape(q, a, AGREE_K)


def confidence_features(desc: Descriptors, split, range_noise_m: float) -> np.ndarray:
    """(Q, N, F) srf-confidence's :data:`CONFIDENCE_FEATURES` of each collaborator (0 where there is none)."""
    q, a, _ = desc.agents.shape
    sims, idx = _own_retrieval(desc)
    top = np.nan_to_num(sims.astype(np.float64), neginf=-1.0)                # (Q, A, k)
    margin = top[:, :, 0] - (top[:, :, 1] if top.shape[2] > 1 else -1.0)  # (Q, A)
    rng = measured_range(split, range_noise_m)[:, : a - 1]
    f = np.stack([np.log1p(np.minimum(rng, 1e6)),
                  np.repeat(top[:, :1, 0], a - 1, axis=1), top[:, 1:, 0],
                  np.repeat(margin[:, :1], a - 1, axis=1), margin[:, 1:],
                  np.log1p(_top_gap(desc, split, idx))], axis=2)
    return np.where(desc.valid[:, 1:, None], f, 0.0)


def collaborator_hits(desc: Descriptors, split, threshold_m: float) -> np.ndarray:
    """(Q, N) bool: collaborator n's own top-1 database image lies within ``threshold_m`` of the *ego*'s
    position, same scene (the collaborator alone would localise the ego): srf-confidence's training label."""
    _, idx = _own_retrieval(desc)
    top = idx[:, 1:, 0]                                                      # (Q, N)
    ok = (top >= 0) & desc.valid[:, 1:]
    t = np.maximum(top, 0)
    dist = np.linalg.norm(split.db_position[t] - split.query_position[:, None], axis=2)
    same = split.db_scene[t] == np.asarray(split.query_scene)[:, None]
    return ok & same & (dist <= threshold_m)


def confidence_weights(features: np.ndarray, model: Mapping[str, Any]) -> np.ndarray:
    """(...) srf-confidence's weights of features (..., F): ``min(1, scale p)`` where ``p > threshold``, else 0
    (``p`` the logistic score, :func:`learned_scores`)."""
    p = learned_scores(features, model)
    return np.where(p > float(model["threshold"]), np.minimum(1.0, float(model["scale"]) * p), 0.0)


def fit_logistic(x: np.ndarray, y: np.ndarray, ridge: float = RIDGE, steps: int = 100) -> dict[str, Any]:
    """Ridge-regularised logistic regression of y (n,) bool on x (n, F) by Newton steps on the standardised
    features (the bias is not penalised); returns ``mean``, ``std``, ``weights`` (F,), ``bias``. With one
    class only (or no rows) the weights are 0 and the bias 0: a constant score that no threshold splits."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    f = x.shape[1]
    mean = x.mean(0) if len(x) else np.zeros(f)
    std = x.std(0) if len(x) else np.ones(f)
    std = np.where(std > 1e-12, std, 1.0)
    beta = np.zeros(f + 1)
    if 0 < y.sum() < len(y):
        a = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
        pen = np.full(f + 1, ridge * len(x))
        pen[-1] = 0.0
        for _ in range(steps):
            p = 1.0 / (1.0 + np.exp(-(a @ beta)))
            grad = a.T @ (y - p) - pen * beta
            hess = (a * (p * (1 - p))[:, None]).T @ a + np.diag(pen) + 1e-9 * np.eye(f + 1)
            step = np.linalg.solve(hess, grad)
            beta += step
            if np.abs(step).max() < 1e-10:
                break
    return {"mean": mean.tolist(), "std": std.tolist(), "weights": beta[:f].tolist(), "bias": float(beta[f])}


def learned_scores(features: np.ndarray, model: Mapping[str, Any]) -> np.ndarray:
    """(...) the learned gate's p = sigmoid(w . (x - mean) / std + b) of features (..., F)."""
    z = (features - np.asarray(model["mean"])) / np.asarray(model["std"])
    return 1.0 / (1.0 + np.exp(-(z @ np.asarray(model["weights"]) + float(model["bias"]))))


def shared_view(split, n: int) -> np.ndarray:
    """(Q, n) bool: collaborator j shares the ego's view (overlap >= :data:`SHARED_OVERLAP`)."""
    out = np.zeros((len(split.queries), n), bool)
    for i, g in enumerate(split.queries):
        ov = list(g.overlap)[:n]
        out[i, : len(ov)] = np.asarray(ov) >= SHARED_OVERLAP
    return out


def keep_mask(method: str, desc: Descriptors, split, cal: GateCalibration, radius_m: float) -> np.ndarray:
    """(Q, N) bool gate of ``method`` (one of :data:`~covpr.models.fusion.GATED`) under ``cal``; for
    srf-confidence (Q, N) float weights in [0, 1] (0 where there is no collaborator)."""
    valid = desc.valid[:, 1:]
    if method == "srf-confidence":
        if not cal.confidence:
            raise ValueError("srf-confidence: the calibration holds no confidence model (recalibrate)")
        w = confidence_weights(confidence_features(desc, split, cal.range_noise_m), cal.confidence)
        return np.where(valid, w, 0.0)
    if method in ("avg-range", "avg-range-margin"):
        r_max = cal.avg_range_max_m if method == "avg-range" else cal.avg_margin_max_m
        if not math.isfinite(r_max):
            raise ValueError(f"{method}: the calibration holds no {method} r_max (recalibrate)")
        keep = measured_range(split, cal.range_noise_m)[:, : valid.shape[1]] <= r_max
        return np.where(valid & keep, 1.0, 0.0)
    if method == "srf-tau":
        keep = similarities(desc) > cal.tau
    elif method == "srf-range":
        keep = measured_range(split, cal.range_noise_m)[:, : valid.shape[1]] <= cal.range_max_m
    elif method == "srf-consistent":
        keep = agreement(desc, split, cal.consistent_k, radius_m)
    elif method == "srf-learned-gate":
        if not cal.learned:
            raise ValueError("srf-learned-gate: the calibration holds no learned gate (recalibrate)")
        keep = learned_scores(learned_features(desc, split), cal.learned) > float(cal.learned["threshold"])
    else:
        raise ValueError(f"gate: expected one of {', '.join(GATED)}, got {method!r}")
    return keep & valid


def fused_fraction(keep: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(Q,) share of each group's collaborators the gate fused (for srf-confidence's weights: their mean
    weight), nan for a group without collaborators."""
    n = valid.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(valid, keep, 0).sum(1) / np.maximum(n, 1), np.nan)


def _hits1(desc: Descriptors, split, keep: np.ndarray, threshold_m: float, method: str = "srf-tau") -> int:
    import torch

    from ..models.fusion import fuse
    from .retrieval import retrieve

    agents = torch.from_numpy(desc.agents)
    fused = fuse(agents[:, 0], agents[:, 1:], method, valid=torch.from_numpy(desc.valid[:, 1:]),
                 keep=torch.from_numpy(np.asarray(keep))).numpy()
    ranked = retrieve(desc.database, fused, 1)[1]
    hits = hits_at_k(ranked, split.query_position, split.db_position, (1,), threshold_m, split.query_scene,
                     split.db_scene)
    return int(hits[:, 0].sum())


def _choose(grid: Sequence[Any], masks: Sequence[Sequence[np.ndarray]], parts, threshold_m: float,
            method: str = "srf-tau") -> tuple[Any, dict[str, list]]:
    """The grid value whose masks (one per calibration part; weights for srf-confidence) give the most R@1
    hits over all parts (ties: the value that fuses least), and the objective."""
    total = sum(len(split.queries) for _, split in parts)
    n_coll = sum(int(d.valid[:, 1:].sum()) for d, _ in parts)
    r1 = [sum(_hits1(d, s, m, threshold_m, method) for (d, s), m in zip(parts, ms, strict=True)) / max(total, 1)
          for ms in masks]
    fused = [sum(float(np.where(d.valid[:, 1:], m, 0).sum()) for (d, _), m in zip(parts, ms, strict=True))
             / max(n_coll, 1) for ms in masks]
    best = max(range(len(grid)), key=lambda i: (round(r1[i], 12), -round(fused[i], 12)))
    return grid[best], {"grid": [float(g) if np.ndim(g) == 0 else [float(x) for x in g] for g in grid],
                        "recall@1": [round(v, 6) for v in r1], "fused": [round(v, 6) for v in fused]}


def calibrate(parts, threshold_m: float, range_noise_m: float = DEFAULT_RANGE_NOISE_M,
              source: str = "") -> GateCalibration:
    """Choose every gate's parameter on the calibration splits ``parts`` (a list of (descriptors, split);
    never a test split) by R@1 of the fused descriptor over all their groups."""
    parts = list(parts)
    for _, split in parts:
        if getattr(split, "split", "") == "test":
            raise ValueError("gate calibration: the test split must not choose the gates' parameters")
    sims = [similarities(d) for d, _ in parts]
    known = np.concatenate([c[d.valid[:, 1:]] for c, (d, _) in zip(sims, parts, strict=True)])
    taus = sorted({-1.0, *(float(np.percentile(known, p)) for p in TAU_PERCENTILES)} if known.size else {-1.0})
    taus = taus[::-1]  # from fusing least to fusing most: ties go to the first
    tau, obj_tau = _choose(taus, [[c > t for c in sims] for t in taus], parts, threshold_m)
    ranges = [measured_range(s, range_noise_m)[:, : d.valid.shape[1] - 1] for d, s in parts]
    rmax, obj_range = _choose(list(RANGE_GRID_M), [[r <= x for r in ranges] for x in RANGE_GRID_M], parts,
                              threshold_m)
    amax, obj_avg = _choose(list(RANGE_GRID_M), [[(r <= x).astype(np.float64) for r in ranges] for x in RANGE_GRID_M],
                            parts, threshold_m, "avg-range")
    best = max(obj_avg["recall@1"])  # the same fusion on the same grid: the widest r_max within the margin
    wide = max(i for i, v in enumerate(obj_avg["recall@1"]) if v >= best - GATE_MARGIN - 1e-9)
    k, obj_k = _choose(list(K_GRID), [[agreement(d, s, k, threshold_m) for d, s in parts] for k in K_GRID], parts,
                       threshold_m)
    learned, obj_learned = _calibrate_learned(parts, threshold_m)
    confidence, obj_confidence = _calibrate_confidence(parts, threshold_m, range_noise_m)
    where = ", ".join(f"{s.manifest.name}:{s.split}" for _, s in parts)
    return GateCalibration(float(tau), float(rmax), int(k), float(range_noise_m), learned,
                           source or f"{where}, {sum(len(s.queries) for _, s in parts)} groups",
                           {"srf-tau": obj_tau, "srf-range": obj_range, "srf-consistent": obj_k,
                            "srf-learned-gate": obj_learned, "srf-confidence": obj_confidence, "avg-range": obj_avg,
                            "avg-range-margin": obj_avg}, confidence, float(amax), float(RANGE_GRID_M[wide]))


def _calibrate_confidence(parts, threshold_m: float, range_noise_m: float) -> tuple[dict[str, Any], dict[str, list]]:
    """Fit srf-confidence's logistic score to "the collaborator's own top-1 localises the ego" on every
    calibration collaborator, then choose its threshold and scale together by R@1 (module docstring)."""
    feats = [confidence_features(d, s, range_noise_m) for d, s in parts]
    labels = [collaborator_hits(d, s, threshold_m) for d, s in parts]
    valid = [d.valid[:, 1:] for d, _ in parts]
    f = len(CONFIDENCE_FEATURES)
    x = np.concatenate([a[v] for a, v in zip(feats, valid, strict=True)]) if parts else np.zeros((0, f))
    y = np.concatenate([b[v] for b, v in zip(labels, valid, strict=True)]) if parts else np.zeros(0, bool)
    model = fit_logistic(x, y)
    scores = [learned_scores(a, model) for a in feats]
    known = np.concatenate([p[v] for p, v in zip(scores, valid, strict=True)]) if parts else np.zeros(0)
    cuts = sorted({-1.0, *(float(np.percentile(known, q)) for q in TAU_PERCENTILES)} if known.size else {-1.0})
    grid = [(t, sc) for t in cuts[::-1] for sc in CONFIDENCE_SCALES]  # from the least weight to the most
    weights = [[confidence_weights(a, {**model, "threshold": t, "scale": sc}) for a in feats] for t, sc in grid]
    (p_min, scale), objective = _choose(grid, weights, parts, threshold_m, "srf-confidence")
    return {"features": list(CONFIDENCE_FEATURES), **model, "threshold": float(p_min), "scale": float(scale),
            "label": f"the collaborator's own top-1 within {threshold_m:g} m of the ego",
            "positives": int(y.sum()), "collaborators": int(len(y))}, objective


def _calibrate_learned(parts, threshold_m: float) -> tuple[dict[str, Any], dict[str, list]]:
    """Fit the learned gate's logistic model to the shared-view labels of every calibration collaborator,
    then choose its threshold by R@1 (as ``tau``)."""
    feats = [learned_features(d, s) for d, s in parts]
    labels = [shared_view(s, d.valid.shape[1] - 1) for d, s in parts]
    valid = [d.valid[:, 1:] for d, _ in parts]
    x = np.concatenate([f[v] for f, v in zip(feats, valid, strict=True)]) if parts else np.zeros((0, 6))
    y = np.concatenate([lab[v] for lab, v in zip(labels, valid, strict=True)]) if parts else np.zeros(0, bool)
    model = fit_logistic(x, y)
    scores = [learned_scores(f, model) for f in feats]
    known = np.concatenate([p[v] for p, v in zip(scores, valid, strict=True)]) if parts else np.zeros(0)
    grid = sorted({-1.0, *(float(np.percentile(known, q)) for q in TAU_PERCENTILES)} if known.size else {-1.0})
    grid = grid[::-1]
    p_min, objective = _choose(grid, [[p > t for p in scores] for t in grid], parts, threshold_m)
    return {"features": list(LEARNED_FEATURES), **model, "threshold": float(p_min),
            "label": f"overlap >= {SHARED_OVERLAP:g}", "positives": int(y.sum()), "collaborators": int(len(y))}, \
        objective


def calibrate_model(model, roots, split: str, image_size: int, batch_size: int, threshold_m: float,
                    range_noise_m: float = DEFAULT_RANGE_NOISE_M) -> GateCalibration:
    """Embed ``split`` of each dataset in ``roots`` (one folder or several) with ``model`` and
    :func:`calibrate` on all of them together."""
    from ..data.reader import open_split
    from .descriptors import compute_descriptors

    roots = [roots] if isinstance(roots, str | os.PathLike) else list(roots)
    parts = []
    for root in roots:
        data = open_split(root, split)
        parts.append((compute_descriptors(model, data, image_size, batch_size), data))
    return calibrate(parts, threshold_m, range_noise_m)


def calibration_split(manifest) -> str:
    """The split of a dataset that calibrates the gates: val when it has query groups, else train."""
    return "val" if (manifest.counts.get("val") or {}).get("queries") else "train"


def check_calibration(cal: GateCalibration | None, methods: Sequence[str]) -> None:
    if cal is None and any(m in GATED for m in methods):
        raise ValueError(f"{', '.join(m for m in methods if m in GATED)}: need a gate calibration "
                         "(covpr.evaluation.gates.calibrate)")


def describe(cal: GateCalibration) -> str:
    """One line for logs and reports."""
    learned = f", learned gate p > {cal.learned['threshold']:.3f}" if cal.learned else ""
    conf = (f", confidence weight min(1, {cal.confidence['scale']:g} p) above p > {cal.confidence['threshold']:.3f}"
            if cal.confidence else "")
    avg = f", avg-range r_max = {cal.avg_range_max_m:g} m" if math.isfinite(cal.avg_range_max_m) else ""
    avg += f" (margin variant {cal.avg_margin_max_m:g} m)" if math.isfinite(cal.avg_margin_max_m) else ""
    return (f"tau = {cal.tau:.4f}, r_max = {cal.range_max_m:g} m (range noise sigma {cal.range_noise_m:g} m), "
            f"k = {cal.consistent_k}{learned}{conf}{avg}; calibrated on {cal.source}")

