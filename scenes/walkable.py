"""Walkable floor of a scan: where a robot can stand, on which levels and storeys, and what was left out.

Everything here works on the scan's triangles in a Z-up frame (metres), before any floor shift, rounded to
0.1 mm (``COORD_DECIMALS``) so that one mesh gives one floor whether its file stores float32 (GLB) or
decimal text (OBJ).

1. **Surfaces.** Upward-facing triangles (normal within 25.8 deg of +Z, so ramps up to that slope count)
   are sampled finer than half a grid cell (:func:`surface_samples`); each grid cell keeps one *node* per distinct
   surface height (heights more than ``LAYER_GAP_M`` apart: a floor, a table top, an upper storey).
2. **Clearance.** A node is walkable when nothing lies above it in its cell up to ``camera_height_m +
   CLEAR_ABOVE_CAMERA_M``: no near-horizontal face (sampled like the floor; either side) from
   ``FLAT_FROM_M`` up, and no steep face from ``OBSTACLE_FROM_M`` up (steep faces are cut by horizontal
   planes every ``SLICE_PITCH_M``; lower ones, such as thresholds and step risers, do not block). So the
   floor under a low platform is covered and the platform's top is the walkable surface there.
   A steep face next to a step up is the step's riser, not an obstacle: for a node, steep faces below the
   top of the highest neighbouring surface within ``max_step_m`` (8-neighbouring cells, the node's own cell
   included) do not block. Otherwise a riser whose cut lands in the lower cell would block the last lower
   cell before the step, and whether it does would depend on where the slicing planes fall (the mesh's
   lowest point) and on which side of a cell boundary the step lies: a hall with a 15 cm step split into
   two storeys when its walls stood on the lower floor, and stayed one when they reached below it.
3. **Regions.** Walkable nodes of 8-neighbouring cells are joined when their heights differ by at most
   ``max_step_m`` (plus ``STEP_TOLERANCE_M``): a hall with a 15 cm step and a ramp is one region, whether its
   walls stand on the lower floor or reach below it; a table top or an upper storey is not.
4. **Storeys.** A region is a storey when its robot free space (eroded by the robot radius, largest
   8-connected part) has at least ``MIN_FREE_AREA_M2`` and it is not above most of the geometry (at least
   ``ROOF_ABOVE_FRACTION`` of the mesh area lies above it: the top of walls or a roof is not a floor).
   Storeys are
   numbered from the lowest (0). **Rule**: unless ``storey`` is given, the lowest storey whose free area is
   at least half that of the largest is used.
5. **Levels.** Within the chosen storey, area-weighted peaks of the floor height (2 cm bins, peaks at
   least 5 cm apart) are reported as levels, e.g. a nave and its raised aisles.
6. **Plausibility.** :class:`ImplausibleFloor` (a :class:`SpecError`) when no storey exists (no upward
   surface, free area under ``MIN_FREE_AREA_M2``, or only roof-like regions), or when more than
   ``OPEN_FRACTION`` of the horizontal sight lines at camera height from the free space leave the mesh
   without hitting anything (no enclosing walls).

Everything dropped on the way (other storeys, small regions such as table tops, roof-like regions, parts of
the chosen storey the robot cannot reach) is listed with its area in :attr:`Walkable.dropped`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import SpecError
from .free_space import OccupancyGrid, erode

NORMAL_UP = 0.9  # cos(25.8 deg): steeper faces are walls, not floor
LAYER_GAP_M = 0.10
OBSTACLE_FROM_M = 0.10
FLAT_FROM_M = 0.05
CLEAR_ABOVE_CAMERA_M = 0.15
SLICE_PITCH_M = 0.10
MIN_FREE_AREA_M2 = 2.0
ROOF_ABOVE_FRACTION = 0.10
OPEN_FRACTION = 0.5
CEILING_ABOVE_M = 1.8  # the ceiling is the lowest downward face at least this far above the floor
COORD_DECIMALS = 4  # triangles are rounded to 0.1 mm before the analysis
MAX_STEP_M = 0.25
"""Default largest height step that joins walkable floor (metres). Ordinary stair risers are up to about
0.2 m (building codes cap them at 0.18 to 0.20 m; old churches and scanned steps run a little higher), so a
limit at 0.2 would sit on the commonest riser height and split ordinary stairs; 0.25 m clears them with
room for scan noise and is still well below a chair seat or a table top (0.4 m and more), which stay
separate regions."""
STEP_TOLERANCE_M = 1e-3
"""Heights within this of ``max_step_m`` still join (metres): a riser of exactly the limit must not fall on
either side by float rounding (a GLB's float32 vertices and an OBJ's decimal text of one mesh did, and gave
318 vs 411 m^2 of floor)."""
MAX_EXTENT_M = 500.0
"""Largest side of a scan's bounding box (metres, along each axis). Indoor scans span tens of metres (a
Gibson or Matterport building under 100 m); a scan in millimetres or centimetres, or scaled by mistake (a 6 m
room at 1e6 would need a 3.46 TiB floor raster), is refused with this limit named instead of exhausting
memory or overflowing float32."""
MAX_GRID_CELLS = 6_000_000
"""Most cells of the floor grid (extent over ``resolution_m``, both axes): 120 m x 50 m at 5 cm, 240 m x
240 m at 10 cm. The analysis holds a few dozen values per cell at once (measured: about 0.6 KiB per cell
for a box room, 1.1 KiB for a floor of 0.5 m triangles, see ``BYTES_PER_CELL``), so this cap keeps its
peak memory under about 4 GiB; a larger grid is refused before anything is sized by it, naming the cells
it would need and a resolution that fits (the cap was 40,000,000: a 250 m x 250 m scan at 5 cm, inside
it, needed over 14 GiB)."""
BYTES_PER_CELL = 700
"""Peak bytes of the analysis per grid cell, as measured (rounded up) on a 60 m x 60 m box room with a
floor of 0.5 m triangles at 5 cm after the samples' deduplication; what the refusal estimates with."""
MAX_SURFACE_SAMPLES = 4 * MAX_GRID_CELLS
"""Most distinct (cell, height) surface samples (:func:`surface_samples`) of the upward or the downward
faces: four surface heights per cell of the largest grid. A mesh of sloped or stacked surfaces needing more
is refused (use a coarser resolution) instead of holding them all."""
SAMPLE_BLOCK = 1 << 22
"""Surface samples made at once (a block of lattice points, a band of raster rows): bounds the
temporaries of :func:`surface_samples` whatever the triangle count and sizes."""
MAX_SCAN_TRIANGLES = 4_000_000
"""Most triangles of a scan (all its parts, each node of an instanced mesh counted): loading, the floor
analysis and the lit render mesh hold about 1 KiB per triangle, so this keeps a scan under about 4 GiB.
Indoor scans hold well under that (Gibson and Replica meshes: up to about 1-2 M); a larger one is refused
when it is read, before any per-triangle array is built (decimate it, e.g. with trimesh or Blender)."""


SUMMARY_DROPPED = 4
"""The one-line summary (``covpr-sim scene``) lists at most this many dropped items; beyond that it gives
their count and area and the largest few (scene.json's ``dropped`` keeps every entry: each other storey,
region above most geometry and the unreachable part, and the small regions as one entry with their count)."""


UP_AXIS_HINTS = {"python": 'up_axis="{axis}"', "cli": "--up-axis {axis}", "spec": 'scenes.up_axis = "{axis}"'}
"""How a hint names the up-axis setting where the error reaches the user: the keyword of ``load_external``
and ``Simulator`` (Python), the flag of ``covpr-sim scene`` / ``render`` (cli), the spec key (spec)."""


class ImplausibleFloor(SpecError):
    """The mesh cannot be an interior a robot stands in (as read with the given up axis).

    ``axes``: up axes worth trying instead; the message then ends with a hint naming them in ``style`` (a key
    of :data:`UP_AXIS_HINTS`): the Python keyword as raised, and the command line re-raises it
    :meth:`restyled` for its flag or the spec key."""

    def __init__(self, reason: str, axes: tuple[str, ...] = (), style: str = "python"):
        self.reason, self.axes, self.style = reason, tuple(axes), style
        hint = ""
        if self.axes:
            hint = " (hint: try " + " or ".join(UP_AXIS_HINTS[style].format(axis=a) for a in self.axes) + ")"
        super().__init__(reason + hint)

    def restyled(self, style: str) -> ImplausibleFloor:
        """The same error with its hint naming the setting as ``style`` says."""
        return ImplausibleFloor(self.reason, self.axes, style)

    def __reduce__(self):  # worker processes send it back pickled
        return ImplausibleFloor, (self.reason, self.axes, self.style)


def check_coordinates(points: np.ndarray, name: str = "mesh") -> None:
    """SpecError naming ``name`` unless every coordinate of ``points`` (..., 3) is finite and the bounding box
    spans at most ``MAX_EXTENT_M`` along each axis."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise SpecError(f"mesh: {name}: {int(bad.sum())} vertices have a NaN or infinite coordinate (the first: "
                        f"vertex {k} = {tuple(float(v) for v in p[k])}); every coordinate must be a finite number of "
                        "metres")
    ext = p.max(axis=0) - p.min(axis=0)
    if not (ext <= MAX_EXTENT_M).all():
        raise SpecError(f"mesh: {name}: spans {' x '.join(f'{v:.4g}' for v in ext)} m; a scan may span at most "
                        f"{MAX_EXTENT_M:g} m along each axis (hint: is it in millimetres or centimetres? scale it to "
                        "metres)")


@dataclass(frozen=True)
class Level:
    """A floor height within the chosen storey: z_m (source frame, Z up) and its walkable area (m^2)."""

    z_m: float
    area_m2: float


@dataclass(frozen=True)
class Storey:
    """A walkable region large enough for robots. z_m: median floor height; area_m2: walkable area before
    eroding by the robot radius; free_m2: robot free space (largest connected part)."""

    z_m: float
    area_m2: float
    free_m2: float


@dataclass(frozen=True)
class Dropped:
    """Walkable area left out. what: "storey", "small regions", "above most geometry" or "unreachable";
    z_m: height (median, for regions); area_m2: walkable area; count: how many regions."""

    what: str
    z_m: float
    area_m2: float
    count: int = 1


@dataclass(frozen=True, eq=False)
class Walkable:
    """The walkable analysis of a scan (heights in the source's Z-up frame, metres).

    free        : robot free space of the chosen storey; ``free.floor_z_m`` (H, W) float32 holds the floor
                  height under every free cell (NaN elsewhere).
    floor_z_m   : height of the chosen storey's largest level (the world floor, z = 0, after the shift).
    storey      : index of the chosen storey in ``storeys`` (lowest first).
    levels      : floor levels of the chosen storey, largest first.
    dropped     : what was left out, with areas.
    open_fraction : share of horizontal sight lines at camera height that leave the mesh.
    ceiling_z_m : (H, W) float32, the ceiling above each free cell (NaN: none found).
    walkable_cells : (H, W) bool, the chosen storey's walkable cells before eroding by the robot radius.
    """

    free: OccupancyGrid
    floor_z_m: float
    storey: int
    storeys: tuple[Storey, ...]
    levels: tuple[Level, ...]
    dropped: tuple[Dropped, ...]
    open_fraction: float
    ceiling_z_m: np.ndarray
    walkable_cells: np.ndarray

    def summary(self) -> str:
        """One line: the storey used, its levels, the other storeys and what was dropped."""
        s = self.storeys[self.storey]
        lv = ", ".join(f"{lv.z_m - self.floor_z_m:+.2f} m: {lv.area_m2:.1f} m^2" for lv in self.levels)
        text = f"storey {self.storey} of {len(self.storeys)} ({s.free_m2:.1f} m^2 free; levels {lv})"
        if self.dropped:
            def item(d: Dropped) -> str:
                return (f"{d.what}{f' x{d.count}' if d.count > 1 else ''} at {d.z_m - self.floor_z_m:+.2f} m "
                        f"({d.area_m2:.1f} m^2)")

            if len(self.dropped) <= SUMMARY_DROPPED:
                text += "; dropped " + ", ".join(item(d) for d in self.dropped)
            else:  # a large scan drops dozens of regions: their count and area, then the largest few
                n = sum(d.count for d in self.dropped)
                total = sum(d.area_m2 for d in self.dropped)
                largest = sorted(self.dropped, key=lambda d: -d.area_m2)[:SUMMARY_DROPPED - 1]
                text += (f"; dropped {n} regions ({total:.1f} m^2) as {len(self.dropped)} entries of scene.json's "
                         "dropped (small regions counted in one), the largest: " + ", ".join(item(d) for d in largest))
        return text


@dataclass(frozen=True)
class _Grid:
    origin: np.ndarray
    res: float
    shape: tuple[int, int]

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """(P,) flat cell index of points (all inside by construction)."""
        c = np.floor((xy[:, 0] - self.origin[0]) / self.res).astype(np.int64)
        r = np.floor((xy[:, 1] - self.origin[1]) / self.res).astype(np.int64)
        h, w = self.shape
        return np.clip(r, 0, h - 1) * w + np.clip(c, 0, w - 1)


# --- sampling ----------------------------------------------------------------------------------------


def _normals(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) unit-normal z and (F,) triangle area (m^2)."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    a2 = np.linalg.norm(n, axis=1)
    return np.where(a2 > 0, n[:, 2] / np.maximum(a2, 1e-300), 0.0), 0.5 * a2


def _lattice(k: int) -> np.ndarray:
    """(Q, 3) barycentric weights of the points i/k, j/k of a triangle (Q = (k+1)(k+2)/2)."""
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    m = i + j <= k
    a, b = i[m] / k, j[m] / k
    return np.stack([1 - a - b, a, b], axis=1)


class _Samples:
    """Collects (cell, height) samples in blocks and keeps them distinct once they are many: exact
    duplicates (the ~8 lattice samples of a flat triangle per cell) say nothing more to any later step,
    which only asks whether a height occurs in a cell. More than ``MAX_SURFACE_SAMPLES`` distinct ones is a
    SpecError naming ``name``."""

    def __init__(self, grid: _Grid, name: str) -> None:
        self.grid, self.name = grid, name
        self.cells: list[np.ndarray] = []
        self.zs: list[np.ndarray] = []
        self.pending = 0

    def add(self, cells: np.ndarray, zs: np.ndarray) -> None:
        self.cells.append(cells)
        self.zs.append(zs)
        self.pending += len(cells)
        if self.pending > 2 * SAMPLE_BLOCK:
            self._compact()

    def _compact(self) -> None:
        c, z = _distinct(np.concatenate(self.cells), np.concatenate(self.zs))
        if len(c) > MAX_SURFACE_SAMPLES:
            h, w = self.grid.shape
            raise SpecError(f"mesh: {self.name}: its near-horizontal faces need more than {MAX_SURFACE_SAMPLES:,} "
                            f"distinct surface samples on a {w} x {h} grid at resolution_m = {self.grid.res:g} m "
                            "(sloped or stacked surfaces); use a coarser resolution or a smaller scan")
        self.cells, self.zs, self.pending = [c], [z], len(c)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.cells:
            return np.zeros(0, np.int64), np.zeros(0)
        if len(self.cells) > 1 and self.pending > SAMPLE_BLOCK:
            self._compact()
        return np.concatenate(self.cells), np.concatenate(self.zs)


def _distinct(cells: np.ndarray, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct (cell, height) pairs, sorted by cell then height."""
    order = np.lexsort((zs, cells))
    c, z = cells[order], zs[order]
    keep = np.r_[True, (c[1:] != c[:-1]) | (z[1:] != z[:-1])]
    return c[keep], z[keep]


def surface_samples(tris: np.ndarray, grid: _Grid, big_cells: float = 16.0,
                    name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """((P,) flat cell index, (P,) height): samples of near-horizontal triangles covering every cell they
    cover.

    Triangles with every edge under half a cell are sampled at their vertices (such a triangle holding a
    cell's centre has its vertices inside that cell); medium ones on a barycentric lattice of sub-triangles
    under half a cell; large ones (an edge over ``big_cells`` cells) are rasterised, one sample per cell at
    its centre, on the triangle's plane. Samples are made ``SAMPLE_BLOCK`` at a time; once there are many,
    exact duplicates are merged (no later step counts them), and more than ``MAX_SURFACE_SAMPLES`` distinct
    ones is a SpecError naming ``name``. The order of the samples is unspecified.
    """
    if len(tris) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    edge = np.max(np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=2), axis=1)
    k = np.maximum(np.ceil(edge / (0.5 * grid.res)).astype(np.int64), 1)
    out = _Samples(grid, name)
    large = edge > big_cells * grid.res
    small_t, small_k = tris[~large], k[~large]
    for kv in np.unique(small_k):
        t_all = small_t[small_k == kv]
        w = _lattice(int(kv))
        step = max(1, SAMPLE_BLOCK // len(w))
        for i in range(0, len(t_all), step):
            t = t_all[i:i + step]
            p = (w[None, :, 0, None] * t[:, None, 0] + w[None, :, 1, None] * t[:, None, 1]
                 + w[None, :, 2, None] * t[:, None, 2]).reshape(-1, 3)
            out.add(grid.cells(p), p[:, 2])
    if large.any():
        _raster(tris[large], grid, out.add)
    return out.result()


def _raster(tris: np.ndarray, grid: _Grid, add=None) -> tuple[np.ndarray, np.ndarray] | None:
    """Cells of each near-horizontal triangle (cv2.fillPoly, 4 bits sub-pixel), heights on its plane. The
    filled cells are read in bands of rows (``SAMPLE_BLOCK`` cells at a time) and handed to ``add(cells,
    heights)``; without ``add`` they are returned concatenated."""
    if add is None:
        cells, zs = [], []
        _raster(tris, grid, lambda c, z: (cells.append(c), zs.append(z)))
        return (np.concatenate(cells), np.concatenate(zs)) if cells else (np.zeros(0, np.int64), np.zeros(0))
    h, w = grid.shape
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    uv = (tris[:, :, :2] - grid.origin) / grid.res - 0.5  # pixel coordinates, pixel centres at integers
    lo = np.maximum(np.floor(uv.min(axis=1)).astype(np.int64) - 1, 0)
    hi = np.minimum(np.ceil(uv.max(axis=1)).astype(np.int64) + 1, [w - 1, h - 1])
    pts = np.round((uv - lo[:, None, :]) * 16).astype(np.int32)
    zlo, zhi = tris[:, :, 2].min(axis=1), tris[:, :, 2].max(axis=1)
    for i in range(len(tris)):
        (c0, r0), (c1, r1) = lo[i], hi[i]
        if c1 < c0 or r1 < r0:
            continue
        sub = np.zeros((r1 - r0 + 1, c1 - c0 + 1), np.uint8)  # 1 byte per cell of the triangle's box
        cv2.fillPoly(sub, [pts[i]], 1, lineType=cv2.LINE_8, shift=4)
        t, nn = tris[i], n[i]
        band = max(1, SAMPLE_BLOCK // sub.shape[1])
        for b in range(0, sub.shape[0], band):
            rr, cc = np.nonzero(sub[b:b + band])
            rr += r0 + b
            cc += c0
            x = grid.origin[0] + (cc + 0.5) * grid.res
            y = grid.origin[1] + (rr + 0.5) * grid.res
            z = t[0, 2] - (nn[0] * (x - t[0, 0]) + nn[1] * (y - t[0, 1])) / nn[2]
            add(rr * w + cc, np.clip(z, zlo[i], zhi[i]))


def slice_points(tris: np.ndarray, z0: float, ks: np.ndarray, pitch_m: float, spacing_m: float) -> np.ndarray:
    """(P, 3) points along the cuts of the planes z = z0 + k * pitch_m (k in ``ks``) through ``tris``,
    spaced at most ``spacing_m`` along each cut segment."""
    if len(tris) == 0 or len(ks) == 0:
        return np.zeros((0, 3))
    zmin, zmax = tris[:, :, 2].min(axis=1), tris[:, :, 2].max(axis=1)
    lo = np.floor((zmin - z0) / pitch_m).astype(np.int64) + 1
    hi = np.ceil((zmax - z0) / pitch_m).astype(np.int64) - 1
    n = np.clip(hi - lo + 1, 0, None)
    tri_idx = np.repeat(np.arange(len(tris)), n)
    k = lo[tri_idx] + (np.arange(len(tri_idx)) - np.repeat(np.cumsum(n) - n, n))
    wanted = np.zeros(max(int(ks.max()), int(k.max(initial=0))) + 2, bool)
    wanted[ks] = True
    keep = (k >= 0) & wanted[np.clip(k, 0, len(wanted) - 1)]
    tri_idx, k = tri_idx[keep], k[keep]
    if len(k) == 0:
        return np.zeros((0, 3))
    t = tris[tri_idx]
    h = z0 + k * pitch_m
    d = t[:, :, 2] - h[:, None]
    ends = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        da, db = d[:, a], d[:, b]
        hit = (da < 0) != (db < 0)
        s = np.where(hit, da / np.where(hit, da - db, 1.0), 0.0)
        ends.append((hit, t[:, a, :2] + s[:, None] * (t[:, b, :2] - t[:, a, :2])))
    hits = np.stack([e[0] for e in ends], 1)
    ps = np.stack([e[1] for e in ends], 1)
    ok = hits.sum(axis=1) == 2
    order = np.argsort(~hits[ok], axis=1, kind="stable")[:, :2]
    seg = np.take_along_axis(ps[ok], order[..., None], axis=1)  # (S, 2, 2)
    hs = h[ok]
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    m = np.ceil(length / spacing_m).astype(np.int64) + 1
    sid = np.repeat(np.arange(len(seg)), m)
    frac = (np.arange(len(sid)) - np.repeat(np.cumsum(m) - m, m)) / np.maximum(m[sid] - 1, 1)
    xy = seg[sid, 0] + frac[:, None] * (seg[sid, 1] - seg[sid, 0])
    return np.column_stack([xy, hs[sid]])


# --- the analysis -------------------------------------------------------------------------------------


def _sorted_keys(cell: np.ndarray, z: np.ndarray, z0: float, span: float) -> np.ndarray:
    return np.sort(cell * span + (z - z0))


def _any_in(keys: np.ndarray, cell: np.ndarray, lo: np.ndarray, hi: np.ndarray, z0: float, span: float) -> np.ndarray:
    """(N,) bool: a key of ``cell`` with height in (lo, hi]."""
    if len(keys) == 0:
        return np.zeros(len(cell), bool)
    a = cell * span + (lo - z0)
    b = cell * span + (hi - z0)
    i = np.searchsorted(keys, a, side="right")
    return (i < len(keys)) & (keys[np.minimum(i, len(keys) - 1)] <= b)


def _first_above(keys: np.ndarray, cell: np.ndarray, lo: np.ndarray, z0: float, span: float) -> np.ndarray:
    """(N,) the lowest height above ``lo`` among the keys of ``cell`` (NaN if none)."""
    out = np.full(len(cell), np.nan)
    if len(keys) == 0:
        return out
    i = np.searchsorted(keys, cell * span + (lo - z0), side="right")
    j = np.minimum(i, len(keys) - 1)
    ok = (i < len(keys)) & (np.floor(keys[j] / span) == cell)
    out[ok] = keys[j[ok]] - cell[ok] * span + z0
    return out


def _step_top(node_cell: np.ndarray, node_z: np.ndarray, shape: tuple[int, int], reach: float) -> np.ndarray:
    """(N,) for each node (sorted by cell, then height): the highest node height in its 3 x 3 cell
    neighbourhood (its own included) that is at most ``reach`` above it: the top of a step it can climb."""
    h, w = shape
    start = np.searchsorted(node_cell, np.arange(h * w))
    count = np.bincount(node_cell, minlength=h * w)
    r, c = np.divmod(node_cell, w)
    top = node_z.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            rr, cc = r + dr, c + dc
            ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            nb = np.where(ok, rr * w + cc, 0)
            for s in range(int(count.max())):
                m = ok & (s < count[nb])
                zj = node_z[np.where(m, start[nb] + s, 0)]
                m &= zj <= node_z + reach
                top = np.where(m, np.maximum(top, zj), top)
    return top


def analyse_walkable(tris: np.ndarray, robot_radius_m: float = 0.25, resolution_m: float = 0.05,
                     camera_height_m: float = 1.0, max_step_m: float = MAX_STEP_M, storey: int | None = None,
                     name: str = "mesh") -> Walkable:
    """Walkable analysis of ``tris`` (F, 3, 3) float64, Z up, metres (see the module docstring).

    Raises :class:`ImplausibleFloor` naming ``name`` when the result cannot be a robot's interior, and
    SpecError when ``storey`` is out of range.
    """
    res = float(resolution_m)
    # one mesh, one floor: coordinates at 0.1 mm, so float32 (GLB) and decimal text (OBJ) of the same
    # vertices land on the same side of every cell boundary and height limit
    tris = np.asarray(tris, dtype=np.float64)
    check_coordinates(tris, name)
    tris = np.round(tris, COORD_DECIMALS)
    nz, area = _normals(tris)
    up = nz > NORMAL_UP
    if not up.any():
        raise ImplausibleFloor(f"{name}: no upward-facing surfaces, so no floor")
    flat = np.abs(nz) > NORMAL_UP
    lo_xyz, hi_xyz = tris.reshape(-1, 3).min(axis=0), tris.reshape(-1, 3).max(axis=0)
    origin = np.array([lo_xyz[0] - 2 * res, lo_xyz[1] - 2 * res])
    shape = (int(np.ceil((hi_xyz[1] - lo_xyz[1]) / res)) + 4, int(np.ceil((hi_xyz[0] - lo_xyz[0]) / res)) + 4)
    if shape[0] * shape[1] > MAX_GRID_CELLS:  # refused before any array is sized by the grid
        fits = res * math.sqrt(shape[0] * shape[1] / MAX_GRID_CELLS)
        raise SpecError(f"mesh: {name}: a floor grid of {shape[1]} x {shape[0]} cells at resolution_m = {res:g} m "
                        f"exceeds {MAX_GRID_CELLS:,} cells (about {shape[0] * shape[1] * BYTES_PER_CELL / 2**30:.0f} "
                        f"GiB of memory); use a resolution of at least {math.ceil(fits * 100) / 100:g} m or a "
                        "smaller scan")
    g = _Grid(origin, res, shape)
    spacing = 0.5 * res
    z0 = float(lo_xyz[2]) - 1.0
    span = float(hi_xyz[2] - lo_xyz[2]) + camera_height_m + 4.0

    # 1. surface nodes: per cell, one per distinct upward surface height
    up_cell, up_z = surface_samples(tris[up], g, name=name)
    order = np.lexsort((up_z, up_cell))
    uc, uz = up_cell[order], up_z[order]
    new = np.r_[True, (uc[1:] != uc[:-1]) | (np.diff(uz) > LAYER_GAP_M)]
    last = np.r_[new[1:], True]
    node_cell, node_z = uc[last], uz[last]  # the top of each layer

    # 2. clearance: flat samples (either side) plus steep faces cut by horizontal planes
    down_cell, down_z = surface_samples(tris[flat & ~up], g, name=name)
    hi_clear = camera_height_m + CLEAR_ABOVE_CAMERA_M
    reach = max_step_m + STEP_TOLERANCE_M
    kmin = np.ceil((node_z + OBSTACLE_FROM_M - z0) / SLICE_PITCH_M - 1e-6).astype(np.int64)
    kmax = np.floor((node_z + hi_clear - z0) / SLICE_PITCH_M).astype(np.int64)
    need = np.zeros(int(kmax.max()) + 2, np.int64)
    np.add.at(need, kmin, 1)
    np.add.at(need, kmax + 1, -1)
    ks = np.flatnonzero(np.cumsum(need) > 0)  # every plane inside some node's window
    steep_pts = slice_points(tris[~flat], z0, ks, SLICE_PITCH_M, spacing)
    steep_cell = g.cells(steep_pts)
    flat_keys = _sorted_keys(np.concatenate([up_cell, down_cell]), np.concatenate([up_z, down_z]), z0, span)
    steep_keys = _sorted_keys(steep_cell, steep_pts[:, 2], z0, span)
    # a step's riser (steep faces up to the top of a neighbouring surface within reach) does not block
    steep_from = np.maximum(node_z + OBSTACLE_FROM_M - 1e-9, _step_top(node_cell, node_z, shape, reach) + 1e-3)
    clear = ~(_any_in(flat_keys, node_cell, node_z + FLAT_FROM_M, node_z + hi_clear, z0, span)
              | _any_in(steep_keys, node_cell, steep_from, node_z + hi_clear, z0, span))
    obst_cell = np.concatenate([up_cell, down_cell, steep_cell])
    obst_z = np.concatenate([up_z, down_z, steep_pts[:, 2]])
    node_cell, node_z = node_cell[clear], node_z[clear]
    if len(node_cell) == 0:
        raise ImplausibleFloor(f"{name}: no upward surface has {hi_clear:.2f} m of clearance above it for the "
                               "robot's camera, so no floor")

    # 3. regions: nodes of neighbouring cells within max_step_m
    n = len(node_cell)
    h, w = shape
    start = np.searchsorted(node_cell, np.arange(h * w))
    count = np.bincount(node_cell, minlength=h * w)
    r, c = np.divmod(node_cell, w)
    rows, cols = [np.arange(n)], [np.arange(n)]
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        rr, cc = r + dr, c + dc
        ok = (rr < h) & (cc >= 0) & (cc < w)
        nb = np.where(ok, rr * w + cc, 0)
        for s in range(int(count.max())):
            j = start[nb] + s
            m = ok & (s < count[nb])
            m[m] &= np.abs(node_z[m] - node_z[j[m]]) <= reach
            rows.append(np.flatnonzero(m))
            cols.append(j[m])
    ri, ci = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(ri), np.int8), (ri, ci)), shape=(n, n))
    n_reg, label = connected_components(graph, directed=False)

    # per region: cells, median height, areas
    reg_cells = np.bincount(label, minlength=n_reg)  # nodes, ~ cells (a cell rarely holds 2 of one region)
    total_area = float(area.sum())
    tri_z = tris[:, :, 2].mean(axis=1)
    area_by_z = area[np.argsort(tri_z)].cumsum()
    z_sorted = np.sort(tri_z)
    min_cells = MIN_FREE_AREA_M2 / res**2
    storeys: list[tuple[Storey, int, np.ndarray, np.ndarray]] = []
    dropped: list[Dropped] = []
    small = (0, 0.0, [])
    roofs = []
    largest_free = 0.0
    for lab in np.argsort(-reg_cells, kind="stable"):
        k_cells = int(reg_cells[lab])
        sel = label == lab
        z_med = float(np.median(node_z[sel]))
        a = k_cells * res**2
        if k_cells < min_cells:
            small = (small[0] + 1, small[1] + a, small[2] + [z_med])
            continue
        i = np.searchsorted(z_sorted, z_med + 0.05, side="right")
        above = 1.0 - (float(area_by_z[i - 1]) / total_area if i > 0 else 0.0)
        if above < ROOF_ABOVE_FRACTION:
            roofs.append(Dropped("above most geometry", z_med, a))
            continue
        floor = np.full(h * w, np.inf)
        np.minimum.at(floor, node_cell[sel], node_z[sel])
        mask = np.isfinite(floor).reshape(h, w)
        free = OccupancyGrid(erode(mask, robot_radius_m, res), origin, res).largest_component()
        fm2 = float(free.free.sum()) * res**2
        largest_free = max(largest_free, fm2)
        if fm2 < MIN_FREE_AREA_M2:
            small = (small[0] + 1, small[1] + a, small[2] + [z_med])
            continue
        storeys.append((Storey(z_med, a, fm2), lab, floor.reshape(h, w), free.free))
    if not storeys:
        if roofs:
            d = max(roofs, key=lambda x: x.area_m2)
            raise ImplausibleFloor(f"{name}: the only floor large enough lies at z = {d.z_m:.2f} m, above "
                                   f"more than {100 * (1 - ROOF_ABOVE_FRACTION):.0f}% of the geometry (the top "
                                   "of walls or a roof, not a floor)")
        raise ImplausibleFloor(f"{name}: the largest walkable floor gives {largest_free:.1f} m^2 of free space "
                               f"for a robot of radius {robot_radius_m:g} m (at least {MIN_FREE_AREA_M2:g} m^2 "
                               "needed)")
    storeys.sort(key=lambda s: s[0].z_m)
    best = max(s[0].free_m2 for s in storeys)
    if storey is None:
        chosen = next(i for i, s in enumerate(storeys) if s[0].free_m2 >= 0.5 * best)
    else:
        if not 0 <= storey < len(storeys):
            listing = ", ".join(f"{i}: z = {s[0].z_m:.2f} m, {s[0].free_m2:.0f} m^2" for i, s in enumerate(storeys))
            raise SpecError(f"storey: {name} has storeys {listing}; got {storey}")
        chosen = storey
    st, _, floor_grid, free_mask = storeys[chosen]
    for i, s in enumerate(storeys):
        if i != chosen:
            dropped.append(Dropped("storey", s[0].z_m, s[0].area_m2))
    if small[0]:
        dropped.append(Dropped("small regions", float(np.median(small[2])), small[1], small[0]))
    dropped += roofs
    walk = np.isfinite(floor_grid)
    unreach = float((erode(walk, robot_radius_m, res) & ~free_mask).sum()) * res**2
    if unreach > 0:
        dropped.append(Dropped("unreachable", st.z_m, unreach))

    floor_z = np.where(free_mask, floor_grid, np.nan).astype(np.float32)
    levels = _levels(floor_z[free_mask].astype(np.float64), res)
    main_z = levels[0].z_m
    free = OccupancyGrid(free_mask, origin, res, floor_z)

    # 4. enclosure: horizontal sight lines at camera height
    cam = main_z + camera_height_m
    wall = np.zeros(h * w, bool)
    wall[obst_cell[np.abs(obst_z - cam) <= 0.5]] = True
    extra = slice_points(tris[~flat], cam, np.array([0]), SLICE_PITCH_M, spacing)
    wall[g.cells(extra)] = True
    open_fraction = _open_fraction(wall.reshape(h, w), free_mask)
    if open_fraction > OPEN_FRACTION:
        raise ImplausibleFloor(f"{name}: no enclosing walls: {100 * open_fraction:.0f}% of the horizontal sight "
                               f"lines at camera height leave the mesh without hitting anything")

    # 5. ceiling over free cells: the lowest downward face well above the floor
    dkeys = _sorted_keys(down_cell, down_z, z0, span)
    fc = np.flatnonzero(free_mask.ravel())
    ceil = np.full(h * w, np.nan, np.float32)
    ceil[fc] = _first_above(dkeys, fc, floor_z.ravel()[fc] + CEILING_ABOVE_M, z0, span)
    return Walkable(free, main_z, chosen, tuple(s[0] for s in storeys), levels, tuple(dropped), open_fraction,
                    ceil.reshape(h, w), walk)


def _levels(z: np.ndarray, res: float, bin_m: float = 0.02, min_gap_m: float = 0.05) -> tuple[Level, ...]:
    """Area-weighted height peaks of the free cells' floor heights (largest first); every cell counts to
    its nearest peak."""
    edges = np.arange(z.min() - bin_m, z.max() + 2 * bin_m, bin_m)
    hist, _ = np.histogram(z, bins=edges)
    centres = edges[:-1] + bin_m / 2
    peaks: list[int] = []
    for i in np.argsort(-hist, kind="stable"):
        if hist[i] * res**2 < max(0.5, 0.02 * len(z) * res**2):
            break
        if all(abs(centres[i] - centres[j]) >= min_gap_m for j in peaks):
            peaks.append(int(i))
    pz = np.array([float(np.median(z[np.abs(z - centres[i]) <= bin_m])) for i in peaks])
    nearest = np.argmin(np.abs(z[:, None] - pz[None]), axis=1)
    area = np.bincount(nearest, minlength=len(pz)) * res**2
    order = np.argsort(-area, kind="stable")
    return tuple(Level(round(float(pz[i]), 4), round(float(area[i]), 3)) for i in order)


def _open_fraction(wall: np.ndarray, free: np.ndarray, n_from: int = 64, n_dirs: int = 32) -> float:
    """Share of rays (from up to ``n_from`` free cells, ``n_dirs`` directions) that leave the grid without
    crossing a ``wall`` cell."""
    cells = np.argwhere(free)
    if len(cells) == 0:
        return 1.0
    pick = cells[np.linspace(0, len(cells) - 1, num=min(n_from, len(cells))).astype(int)]
    ang = np.arange(n_dirs) * 2 * math.pi / n_dirs
    d = np.stack([np.sin(ang), np.cos(ang)], 1)  # (row, col) steps
    h, w = wall.shape
    steps = np.arange(1, int(math.hypot(h, w)) + 2) * 0.5
    hit = np.zeros((len(pick), n_dirs), bool)
    for i in range(0, len(steps), 256):
        s = steps[i : i + 256]
        p = pick[:, None, None, :] + 0.5 + s[None, None, :, None] * d[None, :, None, :]
        rr, cc = np.floor(p[..., 0]).astype(np.int64), np.floor(p[..., 1]).astype(np.int64)
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        hit |= (inside & wall[np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)]).any(axis=2)
    return float(1.0 - hit.mean())
