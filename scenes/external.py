"""External scans (.glb/.gltf/.obj/.ply: Gibson, Replica, Matterport-style meshes or any textured OBJ).

``load_external`` reads the file with trimesh, rotates Y-up files to our Z-up world (+90 deg about X maps
+Y to +Z), and derives free space from the geometry:

1. floor height: area-weighted histogram (2 cm bins) of the heights of upward-facing triangles
   (normal z > 0.9); the fullest bin is the floor (a room's floor outweighs its table tops).
2. floor support: upward triangles within 8 cm of the floor height, rasterised onto the grid.
3. obstacles: the mesh sliced by horizontal planes every 15 cm from 10 cm above the floor to 15 cm above
   camera height; every cut segment (walls, furniture legs, tables) marks the cells it crosses.
4. free = support minus obstacles, eroded by the robot radius (Euclidean distance transform), largest
   8-connected component.

The mesh keeps its own coordinates (no shift): poses should use z = floor_z_m + camera height.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from .errors import SpecError
from .free_space import OccupancyGrid, erode

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")
Y_UP_TO_Z_UP = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])


@dataclass(frozen=True, eq=False)
class ExternalScene:
    """mesh: the scan in our Z-up world frame. free: robot free space at the floor. floor_z_m: detected
    floor height in that frame. source: the file it came from."""

    mesh: trimesh.Scene
    free: OccupancyGrid
    floor_z_m: float
    source: str


def read_scene(path: str | os.PathLike, up_axis: str = "z") -> trimesh.Scene:
    """Load any mesh file as a Scene in the Z-up world; SpecError for missing, unreadable or empty files."""
    path = os.fspath(path)
    if up_axis == "auto":
        up_axis = "y" if path.lower().endswith((".glb", ".gltf")) else "z"
    if up_axis not in ("y", "z"):
        raise SpecError(f"up_axis: expected 'y' or 'z', got {up_axis!r}")
    if not os.path.isfile(path):
        raise SpecError(f"mesh: no such file {path!r}")
    if not path.lower().endswith(MESH_SUFFIXES):
        raise SpecError(f"mesh: {path!r} has an unsupported suffix; allowed: {', '.join(MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(path, force="scene", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise SpecError(f"mesh: cannot read {path!r} ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(loaded, trimesh.Scene) or not any(
        isinstance(g, trimesh.Trimesh) and len(g.faces) for g in loaded.geometry.values()
    ):
        raise SpecError(f"mesh: {path!r} contains no triangles")
    if up_axis == "y":
        loaded.apply_transform(Y_UP_TO_Z_UP)
    return loaded


def world_triangles(scene: trimesh.Scene) -> np.ndarray:
    """(F, 3, 3) float64: every triangle of the scene in world coordinates."""
    tris = []
    for node in sorted(scene.graph.nodes_geometry):
        transform, name = scene.graph[node]
        g = scene.geometry[name]
        if isinstance(g, trimesh.Trimesh) and len(g.faces):
            v = np.asarray(g.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
            tris.append(v[np.asarray(g.faces)])
    return np.concatenate(tris) if tris else np.zeros((0, 3, 3))


def detect_floor(tris: np.ndarray, bin_m: float = 0.02) -> float:
    """Height of the largest upward-facing area (metres)."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    up = (n[:, 2] > 0.9 * area2) & (area2 > 0)
    if not up.any():
        raise SpecError("mesh: no upward-facing surfaces, cannot find a floor (wrong --up-axis?)")
    z = tris[up, :, 2].mean(axis=1)
    w = area2[up]
    edges = np.arange(z.min() - bin_m, z.max() + 2 * bin_m, bin_m)
    hist, _ = np.histogram(z, bins=edges, weights=w)
    k = int(np.argmax(hist))
    near = np.abs(z - (edges[k] + bin_m / 2)) <= bin_m
    return float(np.average(z[near], weights=w[near]))


def slice_segments(tris: np.ndarray, height: float) -> np.ndarray:
    """(S, 2, 2) xy segments where the plane z = height cuts the triangles."""
    d = tris[:, :, 2] - height
    cross = (d.min(axis=1) < 0) & (d.max(axis=1) > 0)
    t, dd = tris[cross], d[cross]
    pts = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        da, db = dd[:, a], dd[:, b]
        hit = (da < 0) != (db < 0)
        s = np.where(hit, da / np.where(hit, da - db, 1.0), 0.0)
        p = t[:, a, :2] + s[:, None] * (t[:, b, :2] - t[:, a, :2])
        pts.append((hit, p))
    hits = np.stack([h for h, _ in pts], 1)  # (F, 3)
    ps = np.stack([p for _, p in pts], 1)  # (F, 3, 2)
    ok = hits.sum(axis=1) == 2
    order = np.argsort(~hits[ok], axis=1, kind="stable")[:, :2]
    return np.take_along_axis(ps[ok], order[..., None], axis=1)


def load_external(path: str | os.PathLike, up_axis: str = "z", robot_radius_m: float = 0.25,
                  resolution_m: float = 0.05, camera_height_m: float = 1.0) -> ExternalScene:
    """Load a scan and derive its free space (see the module docstring)."""
    if not robot_radius_m > 0 or not resolution_m > 0:
        raise SpecError("robot_radius_m and resolution_m must be > 0")
    scene = read_scene(path, up_axis)
    tris = world_triangles(scene)
    floor_z = detect_floor(tris)
    lo = tris.reshape(-1, 3).min(axis=0)
    hi = tris.reshape(-1, 3).max(axis=0)
    res = float(resolution_m)
    origin = np.array([lo[0] - 2 * res, lo[1] - 2 * res])
    shape = (int(np.ceil((hi[1] - lo[1]) / res)) + 4, int(np.ceil((hi[0] - lo[0]) / res)) + 4)

    def px(xy: np.ndarray) -> np.ndarray:
        return np.round(((xy - origin) / res - 0.5) * 16).astype(np.int32)

    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    floor_tris = tris[(n[:, 2] > 0.9 * area2) & (np.abs(tris[:, :, 2].mean(axis=1) - floor_z) < 0.08)]
    support = np.zeros(shape, np.uint8)
    if len(floor_tris):
        cv2.fillPoly(support, list(px(floor_tris[:, :, :2])), 1, lineType=cv2.LINE_8, shift=4)
    support = cv2.morphologyEx(support, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    blocked = np.zeros(shape, np.uint8)
    for h in np.arange(floor_z + 0.10, floor_z + camera_height_m + 0.15 + 1e-9, 0.15):
        segs = slice_segments(tris, float(h))
        if len(segs):
            cv2.polylines(blocked, list(px(segs)), False, 1, thickness=1, lineType=cv2.LINE_8, shift=4)
    walkable = (support > 0) & (blocked == 0)
    free = OccupancyGrid(erode(walkable, robot_radius_m, res), origin, res).largest_component()
    if not free.free.any():
        raise SpecError(f"mesh: {os.fspath(path)!r} has no free floor for a robot of radius {robot_radius_m} m")
    return ExternalScene(scene, free, floor_z, os.fspath(path))
