"""Places with several real views, and batches of P places x K views, for the multi-similarity recipe.

The recipe of GSV-Cities / MixVPR (``train.recipe = "multisimilarity"``) trains on batches of P places with
K images of each, labelled by place, and mines in the batch (no descriptor cache). Our datasets have no place
labels, so a place is built from poses: an *anchor* image (a training query's ego view, rendered at query time
with its light change, moved furniture or occluder, or a database frame) together with the database frames of
the same scene within ``pos_radius_m`` metres whose heading is within ``max_yaw_deg`` of the anchor's, i.e.
views of the same part of the room from nearby positions (at hfov 90 degrees and 45 degrees apart, two views
still share half of their field of view). Database views are rendered at database time, so a place's views
differ in position, heading and, for a query anchor, in appearance.

Two places in one batch must not share a view, nor be confusable: every pair of places in a batch is in
different scenes or farther apart than ``neg_radius_m`` (what the triplet protocol calls a negative), so
every different-label pair the loss sees is a true negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..data.reader import DatasetSplit

ANCHORS = ("queries", "database")


@dataclass(frozen=True)
class PlaceSet:
    """Places of one split (P' of them, those with at least one other view).

    anchor_kind : "queries" (anchors are ego views, rows of ``SplitImages.agents``) or "database".
    anchor_row  : (P',) int64 image row of each place's anchor (agents row or database row).
    views       : P' arrays of database rows of the place's other views (never the anchor itself).
    scene       : (P',) int64 scene index of each place.
    position    : (P', 3) float64 anchor camera position, metres (world frame of its scene).
    """

    anchor_kind: str
    anchor_row: np.ndarray
    views: tuple[np.ndarray, ...]
    scene: np.ndarray
    position: np.ndarray

    def __len__(self) -> int:
        return len(self.anchor_row)


def _yaw_gap(a: np.ndarray | float, b: np.ndarray) -> np.ndarray:
    """Absolute heading difference in radians, in [0, pi]."""
    return np.abs((np.asarray(a) - b + np.pi) % (2 * np.pi) - np.pi)


def build_places(split: DatasetSplit, agent_index: np.ndarray | None, pos_radius_m: float,
                 max_yaw_deg: float = 45.0, anchors: str = "queries") -> PlaceSet:
    """The places of ``split``. ``agent_index``: (Q, N+1) rows of the split's agent images
    (:class:`covpr.data.torch_data.SplitImages`), needed for query anchors. Places without any other view
    within the radius and heading are dropped."""
    if anchors not in ANCHORS:
        raise ValueError(f"anchors: expected one of {', '.join(ANCHORS)}, got {anchors!r}")
    db_yaw = np.array([f.pose.yaw_rad for f in split.database], np.float64)
    if anchors == "queries":
        if agent_index is None:
            raise ValueError("query anchors need the split's agent_index")
        pos, scene = split.query_position, split.query_scene
        yaw = np.array([q.agents[0].pose.yaw_rad for q in split.queries], np.float64)
        rows = np.asarray(agent_index)[:, 0].astype(np.int64)
    else:
        pos, scene, yaw = split.db_position, split.db_scene, db_yaw
        rows = np.arange(len(split.database), dtype=np.int64)
    max_yaw = np.deg2rad(max_yaw_deg)
    by_scene = {s: np.flatnonzero(split.db_scene == s) for s in np.unique(split.db_scene)}
    keep, views = [], []
    for i in range(len(rows)):
        cand = by_scene.get(scene[i], np.zeros(0, np.int64))
        d = np.linalg.norm(split.db_position[cand] - pos[i], axis=1)
        v = cand[(d <= pos_radius_m) & (_yaw_gap(yaw[i], db_yaw[cand]) <= max_yaw)]
        if anchors == "database":
            v = v[v != rows[i]]
        if len(v):
            keep.append(i)
            views.append(v.astype(np.int64))
    keep_a = np.array(keep, np.int64)
    return PlaceSet(anchors, rows[keep_a], tuple(views), scene[keep_a].astype(np.int64),
                    np.asarray(pos, np.float64)[keep_a].reshape(-1, 3))


@dataclass(frozen=True)
class PlaceBatch:
    """One batch: ``anchor_rows`` (n_a,) anchor image rows, ``db_rows`` (n_d,) database rows, and the place
    label of every image in that order, ``labels`` (n_a + n_d,) int64 (0..P-1)."""

    anchor_rows: np.ndarray
    db_rows: np.ndarray
    labels: np.ndarray


def sample_batch(places: PlaceSet, order: np.ndarray, start: int, num_places: int, views_per_place: int,
                 neg_radius_m: float, rng: np.random.Generator, per_scene: int = 0) -> tuple[PlaceBatch, int]:
    """Take places from ``order[start:]`` in turn, skipping any within ``neg_radius_m`` of one already taken
    in the same scene, until ``num_places`` are taken; each place brings its anchor and
    ``views_per_place - 1`` of its other views (drawn without replacement; fewer when it has fewer).
    ``per_scene`` > 0: the batch holds ``num_places // per_scene`` scenes with ``per_scene`` places each (the
    first scenes met in ``order``; places of other scenes are passed over), so that most of a place's
    in-batch negatives are other places of its own building, the look-alike rooms retrieval must tell apart.
    Returns the batch and the position in ``order`` after the last place considered."""
    taken: list[int] = []
    count: dict[int, int] = {}
    max_scenes = max(1, num_places // per_scene) if per_scene else num_places
    pos = start
    while pos < len(order) and len(taken) < num_places:
        i = int(order[pos])
        pos += 1
        sc = int(places.scene[i])
        if per_scene and (count.get(sc, 0) >= per_scene or (sc not in count and len(count) >= max_scenes)):
            continue
        same = [j for j in taken if places.scene[j] == sc]
        if same and np.min(np.linalg.norm(places.position[same] - places.position[i], axis=1)) <= neg_radius_m:
            continue
        taken.append(i)
        count[sc] = count.get(sc, 0) + 1
    anchor_rows = places.anchor_row[taken]
    db_rows, labels = [], list(range(len(taken)))
    for lab, i in enumerate(taken):
        v = places.views[i]
        pick = rng.choice(len(v), size=min(views_per_place - 1, len(v)), replace=False)
        db_rows.append(v[np.sort(pick)])
        labels += [lab] * len(pick)
    db = np.concatenate(db_rows) if db_rows else np.zeros(0, np.int64)
    return PlaceBatch(anchor_rows.astype(np.int64), db.astype(np.int64), np.array(labels, np.int64)), pos
