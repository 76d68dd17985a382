"""Separable objects of a scan, and the scan with some of them moved (``appearance.move_prob`` on scans).

An object is a connected component of a mesh part (triangles joined through shared vertex positions,
welded at 1 mm; small components whose bounding boxes touch are one object, e.g. a table top on its legs)
that stands on the floor: its lowest point lies within ``FLOOR_TOL_M`` of the floor height
of the chosen storey under it, its horizontal extent is between ``MIN_SIZE_M`` and ``max_size_m``, it is
at most ``MAX_HEIGHT_M`` tall and it stands over the walkable floor. Scanner meshes that fuse furniture
and floor into one surface have no such objects; callers refuse ``move_prob`` for them.

A move shifts an object by up to ``shift_m`` and turns it by up to ``rotate_rad`` about a vertical axis
through its footprint centre; a move is kept only when its whole (bounding-box) footprint still lies over
the walkable floor or the object's own old footprint (so objects do not enter walls or each other), else it
is redrawn (at most ``MOVE_TRIES`` times; then the object stays).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .free_space import OccupancyGrid

FLOOR_TOL_M = 0.10
MIN_SIZE_M = 0.10
MAX_HEIGHT_M = 2.2
MOVE_TRIES = 20
TOUCH_M = 0.01


@dataclass(frozen=True, eq=False)
class ScanObject:
    """node: the scene node holding it; faces: (K,) int64 indices into that node's geometry faces;
    lo_m, hi_m: (3,) world bounding box; centre_xy_m: (2,) footprint centre."""

    node: str
    faces: np.ndarray
    lo_m: np.ndarray
    hi_m: np.ndarray

    @property
    def centre_xy_m(self) -> np.ndarray:
        return (self.lo_m[:2] + self.hi_m[:2]) / 2


def _node_world(scene: trimesh.Scene, node: str) -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    transform, name = scene.graph[node]
    g = scene.geometry[name]
    t = np.asarray(transform, dtype=np.float64)
    return g, t, np.asarray(g.vertices, dtype=np.float64) @ t[:3, :3].T + t[:3, 3]


def face_components(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) component label of every face; faces touching at a vertex position (1 mm) share a label."""
    q = np.round(vertices / 1e-3).astype(np.int64)
    q -= q.min(axis=0)
    if q.max(initial=0) < 1 << 21:  # one int64 key per position: 21 bits per axis (2 km at 1 mm)
        _, vid = np.unique((q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2], return_inverse=True)
    else:
        _, vid = np.unique(q, axis=0, return_inverse=True)
    vid = vid.ravel()
    f = vid[faces]
    n = int(vid.max()) + 1 if len(vid) else 0
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    _, lab = connected_components(coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n)),
                                  directed=False)
    return lab[f[:, 0]]


def separable_objects(scene: trimesh.Scene, free: OccupancyGrid, floor_cells: np.ndarray, max_size_m: float
                      ) -> tuple[ScanObject, ...]:
    """Objects standing on the floor (see the module docstring). ``scene`` is in the world frame;
    ``floor_cells`` (H, W) bool, the walkable floor on ``free``'s grid before eroding by the robot radius."""
    out = []
    floor_z = free.floor_z_m if free.floor_z_m is not None else np.where(free.free, 0.0, np.nan)
    known = np.isfinite(floor_z)
    if not known.any():
        return ()
    known_rc = np.argwhere(known)
    for node in sorted(scene.graph.nodes_geometry):
        g, _, v = _node_world(scene, node)
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        faces = np.asarray(g.faces)
        for part in _clusters(v, faces, max_size_m):
            pv = v[faces[part].ravel()]
            lo, hi = pv.min(axis=0), pv.max(axis=0)
            size = float(max(hi[0] - lo[0], hi[1] - lo[1]))
            if not (MIN_SIZE_M <= size <= max_size_m) or hi[2] - lo[2] > MAX_HEIGHT_M:
                continue
            c = free.world_to_cell(((lo[:2] + hi[:2]) / 2)[None])[0]
            d = np.abs(known_rc - c).max(axis=1)  # nearest cell with a known floor height (Chebyshev)
            i = int(np.argmin(d))
            if d[i] * free.resolution_m > size / 2 + 1.0:
                continue  # not over this storey's floor
            fz = float(floor_z[known_rc[i, 0], known_rc[i, 1]])
            if abs(lo[2] - fz) > FLOOR_TOL_M:
                continue
            out.append(ScanObject(node, part.astype(np.int64), lo, hi))
    return tuple(out)


def _clusters(v: np.ndarray, faces: np.ndarray, max_size_m: float) -> list[np.ndarray]:
    """Face index arrays of the node's objects: connected components, with small components (at most
    ``max_size_m`` across) whose bounding boxes touch (within ``TOUCH_M``) merged, since modelled furniture
    is often several pieces (a table top on four legs) that touch without sharing vertices. Large
    components (floor, walls) never absorb anything."""
    lab = face_components(v, faces)
    order = np.argsort(lab, kind="stable")
    parts = np.split(order, np.flatnonzero(np.diff(lab[order])) + 1)
    lo = np.array([v[faces[p].ravel()].min(axis=0) for p in parts])
    hi = np.array([v[faces[p].ravel()].max(axis=0) for p in parts])
    small = np.flatnonzero(np.max(hi[:, :2] - lo[:, :2], axis=1) <= max_size_m)
    if len(small) > 1:
        a, b = lo[small] - TOUCH_M, hi[small] + TOUCH_M
        rows, cols = [], []
        for i0 in range(0, len(small), 2048):
            ov = np.all((a[i0 : i0 + 2048, None] <= b[None]) & (a[None] <= b[i0 : i0 + 2048, None]), axis=2)
            r, c = np.nonzero(ov)
            rows.append(r + i0)
            cols.append(c)
        r, c = np.concatenate(rows), np.concatenate(cols)
        _, group = connected_components(coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(len(small),) * 2),
                                        directed=False)
        merged = [np.concatenate([parts[small[i]] for i in np.flatnonzero(group == k)]) for k in range(group.max() + 1)]
        parts = [parts[i] for i in np.setdiff1d(np.arange(len(parts)), small)] + merged
    return parts


def _footprint(lo: np.ndarray, hi: np.ndarray, step: float) -> np.ndarray:
    """(P, 2) points covering the xy box [lo, hi] at ``step`` spacing (edges included)."""
    xs = np.linspace(lo[0], hi[0], max(2, int(np.ceil((hi[0] - lo[0]) / step)) + 1))
    ys = np.linspace(lo[1], hi[1], max(2, int(np.ceil((hi[1] - lo[1]) / step)) + 1))
    return np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)


def _over(free: OccupancyGrid, allowed: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(P,) bool: the points lie over ``allowed`` cells of ``free``'s grid."""
    rc = free.world_to_cell(xy)
    h, w = allowed.shape
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    ok = np.zeros(len(rc), bool)
    ok[inside] = allowed[rc[inside, 0], rc[inside, 1]]
    return ok


def move_objects(scene: trimesh.Scene, objects: tuple[ScanObject, ...], free: OccupancyGrid, floor_cells: np.ndarray,
                 rng: np.random.Generator, fraction: float, shift_m: float, rotate_rad: float
                 ) -> tuple[trimesh.Scene, int]:
    """(the scene with ``round(fraction * len(objects))`` (at least one) objects moved, how many moved).
    Nodes whose objects move get a copy of their geometry; all other geometry is shared."""
    if not objects:
        return scene, 0
    n = max(1, int(round(fraction * len(objects))))
    pick = sorted(rng.choice(len(objects), size=min(n, len(objects)), replace=False).tolist())
    new_vertices: dict[str, np.ndarray] = {}
    moved = 0
    for k in pick:
        obj = objects[k]
        g, t, _ = _node_world(scene, obj.node)
        verts = new_vertices.get(obj.node, np.asarray(g.vertices, dtype=np.float64).copy())
        idx = np.unique(np.asarray(g.faces)[obj.faces].ravel())
        world = verts[idx] @ t[:3, :3].T + t[:3, 3]
        foot = _footprint(obj.lo_m[:2], obj.hi_m[:2], free.resolution_m / 2)
        allowed = floor_cells.copy()  # the walkable floor plus the object's own old footprint
        own = free.world_to_cell(foot)
        ok = (own[:, 0] >= 0) & (own[:, 0] < allowed.shape[0]) & (own[:, 1] >= 0) & (own[:, 1] < allowed.shape[1])
        allowed[own[ok, 0], own[ok, 1]] = True
        c = obj.centre_xy_m
        for _ in range(MOVE_TRIES):
            a = float(rng.uniform(-rotate_rad, rotate_rad))
            r, phi = shift_m * np.sqrt(rng.random()), float(rng.uniform(0, 2 * np.pi))
            off = np.array([r * np.cos(phi), r * np.sin(phi)])
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            if _over(free, allowed, (foot - c) @ rot.T + c + off).all():
                break
        else:
            continue
        world[:, :2] = (world[:, :2] - c) @ rot.T + c + off
        inv = np.linalg.inv(t)
        verts[idx] = world @ inv[:3, :3].T + inv[:3, 3]
        new_vertices[obj.node] = verts
        moved += 1
    out = trimesh.Scene()
    for node in sorted(scene.graph.nodes_geometry):
        transform, name = scene.graph[node]
        g = scene.geometry[name]
        if node in new_vertices:
            g = g.copy()
            g.vertices = new_vertices[node]
        out.add_geometry(g, node_name=node, geom_name=f"{name}@moved" if node in new_vertices else name,
                         transform=np.asarray(transform, dtype=np.float64))
    return out, moved
