"""Open one split of a dataset through :mod:`covpr_sim.records` only.

The reader checks the manifest (presence = complete, ``format_version``, paths that escape the dataset
folder), that the split exists, that its two record files (``database.jsonl``, ``queries.jsonl``) have the
sha256 and the record counts the manifest lists (a truncated or edited file is refused, naming it), and that
every record's scene belongs to the split; it resolves image paths with :func:`covpr_sim.records.resolve_in`.
Images stay lazy: they are checked where they are decoded. Per-frame and per-query arrays live in one record
(:class:`DatasetSplit`) whose subsets are taken with :meth:`DatasetSplit.take_queries` /
:meth:`DatasetSplit.take_scenes`, so filtering can never misalign them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from covpr_sim.records import (
    Frame,
    Manifest,
    QueryGroup,
    RecordError,
    read_manifest,
    read_manifest_with_sha256,
    read_split,
    resolve_in,
)


@dataclass(frozen=True)
class DatasetSplit:
    """One split: database frames and query groups with their poses as arrays (world frame, metres).

    manifest_sha256 : sha256 of the dataset's manifest.json bytes (identifies the dataset, e.g. for --resume).

    database      : (Ndb,) Frame records.
    queries       : (Q,) QueryGroup records (agents[0] = ego).
    scene_ids     : scene ids of this split; ``db_scene`` / ``query_scene`` index into it.
    db_position   : (Ndb, 3) float64 camera positions, metres.
    db_scene      : (Ndb,) int64.
    query_position: (Q, 3) float64 ego camera positions, metres.
    query_scene   : (Q,) int64.
    num_agents    : (Q,) int64, N + 1 (ego included).
    """

    root: Path
    split: str
    manifest: Manifest
    manifest_sha256: str
    scene_ids: tuple[str, ...]
    database: tuple[Frame, ...]
    queries: tuple[QueryGroup, ...]
    db_position: np.ndarray
    db_scene: np.ndarray
    query_position: np.ndarray
    query_scene: np.ndarray
    num_agents: np.ndarray

    @property
    def max_agents(self) -> int:
        return int(self.num_agents.max()) if len(self.queries) else 1

    def image_path(self, frame: Frame) -> Path:
        """Absolute path of a frame's RGB image (checked not to escape the dataset folder)."""
        return resolve_in(self.root, frame.rgb, f"{frame.frame_id}.rgb")

    def take_queries(self, index: np.ndarray) -> DatasetSplit:
        """The same split with only the queries at ``index`` (int array or bool mask), all arrays together."""
        idx = np.arange(len(self.queries))[np.asarray(index)]
        return replace(self, queries=tuple(self.queries[i] for i in idx), query_position=self.query_position[idx],
                       query_scene=self.query_scene[idx], num_agents=self.num_agents[idx])

    def take_scenes(self, scene_ids: tuple[str, ...]) -> DatasetSplit:
        """Only the database frames and queries of ``scene_ids`` (scene indices renumbered)."""
        keep = tuple(s for s in self.scene_ids if s in set(scene_ids))
        return _build(self.root, self.split, self.manifest, self.manifest_sha256, keep,
                      [f for f in self.database if f.scene_id in keep], [q for q in self.queries if q.scene_id in keep])


def _build(root: Path, split: str, manifest: Manifest, manifest_sha256: str, scene_ids: tuple[str, ...],
           db: list[Frame], qs: list[QueryGroup]) -> DatasetSplit:
    index = {s: i for i, s in enumerate(scene_ids)}
    for what, recs in (("database", db), ("queries", qs)):
        for r in recs:
            if r.scene_id not in index:
                raise RecordError(f"{root}/{split}/{what}.jsonl: scene {r.scene_id!r} is not in split {split!r}")

    def pos(f: Frame) -> tuple[float, float, float]:
        return f.pose.position

    return DatasetSplit(
        root=root, split=split, manifest=manifest, manifest_sha256=manifest_sha256, scene_ids=scene_ids,
        database=tuple(db), queries=tuple(qs),
        db_position=np.array([pos(f) for f in db], np.float64).reshape(-1, 3),
        db_scene=np.array([index[f.scene_id] for f in db], np.int64),
        query_position=np.array([pos(q.ego) for q in qs], np.float64).reshape(-1, 3),
        query_scene=np.array([index[q.scene_id] for q in qs], np.int64),
        num_agents=np.array([len(q.agents) for q in qs], np.int64),
    )


def open_split(root: str | os.PathLike, split: str) -> DatasetSplit:
    """Read one split; raises RecordError when the dataset is missing, incomplete or malformed."""
    root = Path(root)
    manifest, sha = read_manifest_with_sha256(root)
    if split not in manifest.splits:
        raise RecordError(f"{root}: no split {split!r}; the dataset has {', '.join(manifest.splits) or 'none'}")
    db, qs = read_split(root, split, manifest)
    if not db:
        raise RecordError(f"{root}/{split}: the database is empty")
    return _build(root, split, manifest, sha, tuple(manifest.splits[split]), db, qs)


def available_splits(root: str | os.PathLike) -> tuple[str, ...]:
    return tuple(read_manifest(root).splits)
