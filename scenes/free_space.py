"""Free space for robots: an occupancy grid of where a robot's centre may stand, and geodesic distances.

Grid convention: ``free[r, c]`` is the cell whose centre is
``origin_xy_m + ((c + 0.5) * resolution_m, (r + 0.5) * resolution_m)``: rows follow +y, columns +x.
A cell is free when a disc of the robot radius around its centre touches no wall, column or furniture
footprint (rugs and wall-mounted items do not block), i.e. the walkable area eroded by the radius with an
exact Euclidean distance transform.

Geodesic distances: Dijkstra on the 8-connected grid (scipy.sparse.csgraph, graph built once per grid and
cached). Path lengths follow grid moves (1 or sqrt(2) cells), so they overestimate the true shortest path
by at most 8.2 % (the octile-metric bound), typically 2-4 % on room-scale paths, plus half a cell.
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from .layout import Rect, SceneLayout
from .semantics import BLOCKING

_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """free: (H, W) bool, True = a robot centre may stand here. origin_xy_m: (2,) float64, world xy of the
    grid's lower-left corner (cell (0, 0)'s corner). resolution_m: cell side in metres. floor_z_m: None (the
    floor is z = 0 everywhere, procedural scenes) or (H, W) float32, the floor height under each free cell
    (NaN elsewhere; scans with levels)."""

    free: np.ndarray
    origin_xy_m: np.ndarray
    resolution_m: float
    floor_z_m: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape  # type: ignore[return-value]

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """xy: (P, 2) metres -> (P, 2) int64 (row, col); may lie outside the grid."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        cr = np.floor((p - self.origin_xy_m) / self.resolution_m).astype(np.int64)
        return cr[:, ::-1].copy()

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """rc: (P, 2) (row, col) -> (P, 2) float64 metres, cell centres."""
        rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
        return self.origin_xy_m + (rc[:, ::-1] + 0.5) * self.resolution_m

    def _inside(self, rc: np.ndarray) -> np.ndarray:
        h, w = self.free.shape
        return (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """xy: (P, 2) metres -> (P,) bool; False outside the grid."""
        rc = self.world_to_cell(xy)
        ok = self._inside(rc)
        out = np.zeros(len(rc), dtype=bool)
        out[ok] = self.free[rc[ok, 0], rc[ok, 1]]
        return out

    def floor_at(self, xy: np.ndarray) -> np.ndarray:
        """xy: (P, 2) metres -> (P,) float64, the floor height under each point: 0 everywhere when the grid has
        no ``floor_z_m`` (a flat floor at z = 0), else the cell's value (NaN outside the grid or off the free
        space, where no floor height is kept)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.floor_z_m is None:
            return np.zeros(len(p))
        rc = self.world_to_cell(p)
        ok = self._inside(rc)
        out = np.full(len(p), np.nan)
        out[ok] = self.floor_z_m[rc[ok, 0], rc[ok, 1]]
        return out

    def free_xy(self) -> np.ndarray:
        """(F, 2) metres: centres of all free cells, row-major order."""
        return self.cell_to_world(np.argwhere(self.free))

    def largest_component(self) -> OccupancyGrid:
        """The same grid keeping only the largest 8-connected free component (ties: the first found)."""
        labels, n = ndimage.label(self.free, structure=_EIGHT)
        if n <= 1:
            return self
        sizes = np.bincount(labels.ravel())[1:]
        keep = labels == (int(np.argmax(sizes)) + 1)
        floor = None if self.floor_z_m is None else np.where(keep, self.floor_z_m, np.nan).astype(np.float32)
        return OccupancyGrid(keep, self.origin_xy_m.copy(), self.resolution_m, floor)

    def n_components(self) -> int:
        return int(ndimage.label(self.free, structure=_EIGHT)[1])

    @cached_property
    def _graph(self) -> tuple[csr_matrix, np.ndarray]:
        """(sparse 8-connected graph over free cells, (H, W) int64 node index or -1)."""
        h, w = self.free.shape
        index = np.full((h, w), -1, dtype=np.int64)
        cells = np.argwhere(self.free)
        index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
        rows, cols, weights = [], [], []
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            c0, c1 = max(0, -dc), w - max(0, dc)
            a = index[0 : h - dr, c0:c1]
            b = index[dr:h, c0 + dc : c1 + dc]
            m = (a >= 0) & (b >= 0)
            cost = self.resolution_m * (np.sqrt(2.0) if dr and dc else 1.0)
            rows.append(a[m])
            cols.append(b[m])
            weights.append(np.full(int(m.sum()), cost))
        r, c, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        n = len(cells)
        g = csr_matrix((np.r_[wts, wts], (np.r_[r, c], np.r_[c, r])), shape=(n, n))
        return g, index

    def geodesic_from(self, xy, limit_m: float = np.inf) -> np.ndarray:
        """Path distance (metres) from the point xy (2,) to every cell: (H, W) float64, inf where unreachable
        or not free. The start is the cell holding xy (or, if that is not free, the nearest free cell within
        half a metre); all inf if there is none. limit_m: stop at this distance (cells farther are inf; the
        others get the same values as without a limit), much faster for short ranges."""
        out = np.full(self.free.shape, np.inf)
        start = self._start_cell(np.asarray(xy, dtype=np.float64).reshape(2))
        if start is None:
            return out
        g, index = self._graph
        d = dijkstra(g, directed=False, indices=int(index[start]), limit=limit_m)
        out[self.free] = d
        return out

    def geodesic_between(self, a, b) -> float:
        """Path distance in metres between two points (inf if not connected)."""
        d = self.geodesic_from(a)
        rc = self.world_to_cell(np.asarray(b, dtype=np.float64).reshape(1, 2))[0]
        if not self._inside(rc[None])[0]:
            return float("inf")
        return float(d[rc[0], rc[1]])

    def _start_cell(self, xy: np.ndarray) -> tuple[int, int] | None:
        rc = self.world_to_cell(xy[None])[0]
        if self._inside(rc[None])[0] and self.free[rc[0], rc[1]]:
            return int(rc[0]), int(rc[1])
        cells = np.argwhere(self.free)
        if len(cells) == 0:
            return None
        d = np.linalg.norm(self.cell_to_world(cells) - xy, axis=1)
        i = int(np.argmin(d))
        return (int(cells[i, 0]), int(cells[i, 1])) if d[i] <= 0.5 else None

    # -- files --------------------------------------------------------------------------------------
    def save_npz(self, path: str | os.PathLike) -> None:
        """Write ``free``, ``origin_xy_m``, ``resolution_m`` (and ``floor_z_m`` when the grid has one) as an
        uncompressed .npz with fixed zip timestamps, so equal grids give byte-identical files."""
        arrays = {"free": self.free.astype(bool), "origin_xy_m": np.asarray(self.origin_xy_m, dtype=np.float64),
                  "resolution_m": np.asarray(self.resolution_m, dtype=np.float64)}
        if self.floor_z_m is not None:
            arrays["floor_z_m"] = np.asarray(self.floor_z_m, dtype=np.float32)
        with open(path, "wb") as f:
            f.write(npz_bytes(arrays))

    @classmethod
    def load_npz(cls, path: str | os.PathLike) -> OccupancyGrid:
        with np.load(path, allow_pickle=False) as z:
            missing = {"free", "origin_xy_m", "resolution_m"} - set(z.files)
            if missing:
                raise ValueError(f"{os.fspath(path)}: missing arrays {sorted(missing)}")
            floor = z["floor_z_m"].astype(np.float32) if "floor_z_m" in z.files else None
            return cls(z["free"].astype(bool), z["origin_xy_m"].astype(np.float64).reshape(2), float(z["resolution_m"]),
                       floor)


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An .npz archive (np.load reads it) whose bytes depend only on the arrays: fixed 1980 timestamps."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


# --- rasterising layouts ------------------------------------------------------------------------------


def _fill_rect(mask: np.ndarray, r: Rect, origin: np.ndarray, res: float, value: bool) -> None:
    """Set cells whose centres lie inside the rectangle."""
    c0 = int(np.ceil((r[0] - origin[0]) / res - 0.5))
    c1 = int(np.floor((r[2] - origin[0]) / res - 0.5))
    r0 = int(np.ceil((r[1] - origin[1]) / res - 0.5))
    r1 = int(np.floor((r[3] - origin[1]) / res - 0.5))
    h, w = mask.shape
    mask[max(r0, 0) : min(r1 + 1, h), max(c0, 0) : min(c1 + 1, w)] = value


def _fill_polys(mask: np.ndarray, polys: list[np.ndarray], origin: np.ndarray, res: float) -> None:
    """Mark cells covered by convex polygons (each (K, 2) metres) as blocked (False)."""
    if not polys:
        return
    shift = 4  # sub-pixel precision for cv2
    pts = [np.round(((p - origin) / res - 0.5) * (1 << shift)).astype(np.int32) for p in polys]
    blocked = np.zeros(mask.shape, np.uint8)
    cv2.fillPoly(blocked, pts, 1, lineType=cv2.LINE_8, shift=shift)
    mask &= blocked == 0


def walkable_mask(layout: SceneLayout, origin: np.ndarray, shape: tuple[int, int], res: float,
                  room_ids: list[int] | None = None) -> np.ndarray:
    """(H, W) bool: inside room interiors or door openings and not under a blocking footprint."""
    t = layout.spec.wall_thickness_m
    mask = np.zeros(shape, dtype=bool)
    rooms = layout.rooms if room_ids is None else [layout.rooms[i] for i in room_ids]
    for room in rooms:
        _fill_rect(mask, room.interior(t), origin, res, True)
    for door in layout.doors:
        if room_ids is None or door.rooms[0] in room_ids or door.rooms[1] in room_ids:
            _fill_rect(mask, door.opening_rect(t), origin, res, True)
    items = [it for it in layout.furniture if it.cls in BLOCKING and (room_ids is None or it.room_id in room_ids)]
    _fill_polys(mask, [it.corners_xy() for it in items], origin, res)
    return mask


def erode(mask: np.ndarray, radius_m: float, res: float) -> np.ndarray:
    """Cells at least ``radius_m`` (Euclidean) from every blocked cell centre, minus half a cell."""
    dist = ndimage.distance_transform_edt(mask) * res
    return dist > radius_m + 0.5 * res - 1e-9


def free_space(layout: SceneLayout, robot_radius_m: float, resolution_m: float = 0.05,
               reachable_only: bool = True) -> OccupancyGrid:
    """Where a robot of ``robot_radius_m`` may stand in the layout.

    The grid covers ``layout.bounds_xy_m`` plus one cell. ``reachable_only`` (default) keeps the largest
    8-connected component, i.e. drops the odd pocket behind furniture that no robot can drive into; the
    generator guarantees every room and door is in that component.
    """
    if not robot_radius_m > 0 or not resolution_m > 0:
        raise ValueError("robot_radius_m and resolution_m must be > 0")
    (x0, y0), (x1, y1) = layout.bounds_xy_m
    origin = np.array([x0 - resolution_m, y0 - resolution_m])
    shape = (int(np.ceil((y1 - y0) / resolution_m)) + 2, int(np.ceil((x1 - x0) / resolution_m)) + 2)
    free = erode(walkable_mask(layout, origin, shape, resolution_m), robot_radius_m, resolution_m)
    grid = OccupancyGrid(free, origin, float(resolution_m))
    return grid.largest_component() if reachable_only else grid
