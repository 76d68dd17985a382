"""Positives and negatives from poses (never from file names).

Positions of different scenes live in different frames, so a database frame of another scene is never a
positive and always a negative. Distances are Euclidean between camera positions, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .reader import DatasetSplit


def within_radius(query_position: np.ndarray, query_scene: np.ndarray, db_position: np.ndarray,
                  db_scene: np.ndarray, radius_m: float) -> list[np.ndarray]:
    """For each query (Q, 3) the sorted database indices of its scene within ``radius_m`` metres."""
    out = []
    for p, s in zip(query_position, query_scene, strict=True):
        d = np.linalg.norm(db_position - p, axis=1)
        out.append(np.flatnonzero((db_scene == s) & (d <= radius_m)))
    return out


@dataclass(frozen=True)
class TrainingTargets:
    """Per training query: which database frames may serve as positive, which must not be negatives.

    query_index   : (Q',) int, indices into ``split.queries`` of the queries that have a positive.
    positives     : Q' arrays of database indices within ``pos_radius_m`` of the ego (same scene).
    non_negatives : Q' arrays of database indices within ``neg_radius_m`` (never drawn as negatives).
    """

    query_index: np.ndarray
    positives: tuple[np.ndarray, ...]
    non_negatives: tuple[np.ndarray, ...]

    def __len__(self) -> int:
        return len(self.query_index)


def training_targets(split: DatasetSplit, pos_radius_m: float, neg_radius_m: float) -> TrainingTargets:
    pos = within_radius(split.query_position, split.query_scene, split.db_position, split.db_scene, pos_radius_m)
    non = within_radius(split.query_position, split.query_scene, split.db_position, split.db_scene, neg_radius_m)
    keep = np.array([i for i, p in enumerate(pos) if len(p)], np.int64)
    return TrainingTargets(keep, tuple(pos[i] for i in keep), tuple(non[i] for i in keep))
