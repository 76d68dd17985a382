"""What building a scan is, from its geometry rather than its bytes: the train/test leak check's key.

The same building reaches a spec in many spellings: a GLB and the folder of OBJ parts it was exported
from, a copy with a comment line added, a re-export with other float formatting, the file moved or the
whole mesh translated. Their bytes differ; the triangles the generator renders do not. So a scan is
identified by the geometry the generator uses:

1. every vertex of every triangle of the parts (:func:`scenes.external.read_parts`, node transforms
   applied; unreferenced vertices, materials, textures, comments and file names play no part),
2. turned upright by each up axis the generator may choose (:func:`scenes.frames.up_to_world`: the spec's
   axis, or both for "auto"),
3. moved so that its bounding box starts at the origin (the generator's floor shift is a translation, so
   this takes it out, and any translation of the whole file with it),
4. snapped to :data:`CELL_M` cells (offset by :data:`CELL_OFFSET` of a cell, so geometry on round decimal
   coordinates does not sit on cell boundaries where float32 and decimal text would fall on either side),
5. reduced to a bottom-k MinHash sketch of the set of occupied cells (:data:`SKETCH_SIZE` hashes).

Two scans are the same building when their sketches estimate a Jaccard similarity of at least
:data:`SAME_BUILDING_JACCARD` for some pair of up axes (:func:`same_building`). A GLB's float32 vertices and
an OBJ's six-decimal text of one mesh share over 99% of their cells; two different buildings share almost
none. Rotations other than the up axis, rescaling and re-meshing (decimation) are not recognised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .frames import UP_AXES, up_to_world

CELL_M = 0.01
"""Cell size of the vertex set, metres: coarse enough that float32 against decimal text of one mesh lands in
the same cell for all but a fraction of a percent of vertices, fine enough that two buildings' furniture and
walls do not share cells by chance."""
CELL_OFFSET = 0.3719
"""Cells start this fraction of a cell off the bounding-box corner, so coordinates on a decimal grid (1 mm,
1 cm) never lie on a cell boundary."""
SKETCH_SIZE = 2048
"""Hashes kept per sketch: the Jaccard estimate's standard error is at most 1 / (2 sqrt(k)), about 0.011."""
SAME_BUILDING_JACCARD = 0.5
"""Estimated Jaccard similarity of the occupied cells from which two scans count as one building (one mesh
in two encodings: above 0.97; two different buildings: near 0)."""
EXTENT_TOLERANCE_M = 0.05
"""Bounding boxes differing by more than this along any axis (metres) are not compared further."""
_MASK21 = np.uint64((1 << 21) - 1)  # 21 bits per axis: 2^21 cells of 1 cm = 20 km, far above MAX_EXTENT_M


@dataclass(frozen=True)
class UprightSketch:
    """One up-axis reading of a scan.

    up_axis  : "y" or "z", the axis turned to world +Z.
    extent_m : (3,) float64, the bounding box's size in the world frame (x, y, z), metres.
    sketch   : (<= SKETCH_SIZE,) uint64, sorted: the smallest hashes of the occupied cells.
    cells    : number of distinct occupied cells (the set's exact size).
    """

    up_axis: str
    extent_m: np.ndarray
    sketch: np.ndarray
    cells: int


@dataclass(frozen=True)
class ScanIdentity:
    """The geometry key of one scan: one :class:`UprightSketch` per up axis the generator may use."""

    uprights: tuple[UprightSketch, ...]


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser over a uint64 array: a bijection that scatters neighbouring cell keys."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def upright_sketch(points: np.ndarray, up_axis: str) -> UprightSketch:
    """The sketch of ``points`` ((N, 3) float, source coordinates, metres) read with ``up_axis``."""
    r = up_to_world(up_axis)[:3, :3]
    p = np.asarray(points, dtype=np.float64) @ r.T
    lo = p.min(axis=0)
    idx = np.floor((p - lo) / CELL_M + CELL_OFFSET).astype(np.int64).astype(np.uint64)
    keys = np.unique((idx[:, 0] & _MASK21) << np.uint64(42) | (idx[:, 1] & _MASK21) << np.uint64(21)
                     | (idx[:, 2] & _MASK21))
    hashed = _mix(keys)
    k = min(SKETCH_SIZE, len(hashed))
    sketch = np.sort(np.partition(hashed, k - 1)[:k]) if k else hashed
    return UprightSketch(up_axis, p.max(axis=0) - lo, sketch, int(len(keys)))


def scan_identity(sources, up_axis: str = "auto") -> ScanIdentity:
    """The identity of the scan made of ``sources`` (what :func:`scenes.load_external` takes) for the spec's
    ``up_axis`` ("auto": both axes). SpecError for unreadable input, as :func:`load_external` raises it."""
    from .external import read_parts, world_triangles

    scene, _ = read_parts(sources)
    points = world_triangles(scene).reshape(-1, 3)
    axes = UP_AXES if up_axis == "auto" else (up_axis,)
    return ScanIdentity(tuple(upright_sketch(points, a) for a in axes))


def jaccard(a: UprightSketch, b: UprightSketch) -> float:
    """Bottom-k estimate of the Jaccard similarity of the two cell sets (exact when both are small)."""
    union = np.union1d(a.sketch, b.sketch)[:SKETCH_SIZE]  # the k smallest hashes of the union of the two sets
    k = len(union)
    if k == 0:
        return 0.0
    both = np.isin(union, a.sketch, assume_unique=True) & np.isin(union, b.sketch, assume_unique=True)
    return float(both.sum()) / k


def same_building(a: ScanIdentity, b: ScanIdentity) -> float:
    """The highest estimated Jaccard similarity over the up-axis readings of ``a`` and ``b`` whose bounding
    boxes agree within :data:`EXTENT_TOLERANCE_M` (0.0 when none do); ``>= SAME_BUILDING_JACCARD`` means
    the same building."""
    best = 0.0
    for ua in a.uprights:
        for ub in b.uprights:
            if np.all(np.abs(ua.extent_m - ub.extent_m) <= EXTENT_TOLERANCE_M):
                best = max(best, jaccard(ua, ub))
    return best


def first_same_building(ids: list[ScanIdentity], groups: list[str]) -> tuple[int, int, float] | None:
    """(i, j, similarity) of the first pair i < j (in order of j, then i) of scans in different ``groups``
    (e.g. their splits) that are the same building, or None. Bounding boxes are compared first for all pairs
    at once, so only scans of matching size are compared by sketch."""
    owner = np.array([i for i, s in enumerate(ids) for _ in s.uprights], dtype=np.int64)
    if len(owner) == 0:
        return None
    ext = np.stack([u.extent_m for s in ids for u in s.uprights])  # (U, 3)
    label = np.array([groups[i] for i in owner])
    pairs: set[tuple[int, int]] = set()
    for a in range(len(owner)):  # one row at a time: U x 3 memory, not U x U x 3
        near = np.all(np.abs(ext - ext[a]) <= EXTENT_TOLERANCE_M, axis=1) & (owner > owner[a]) & (label != label[a])
        pairs.update((int(owner[a]), int(owner[b])) for b in np.flatnonzero(near))
    for i, j in sorted(pairs, key=lambda p: (p[1], p[0])):
        share = same_building(ids[i], ids[j])
        if share >= SAME_BUILDING_JACCARD:
            return i, j, share
    return None
