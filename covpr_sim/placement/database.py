"""Database poses: a lattice over the free space with several headings, or random trajectories."""

from __future__ import annotations

import math

import numpy as np

from ..records import Pose
from ..spec import CameraSpec, DatabaseSpec
from .floor import camera_z


def grid_poses(grid, spec: DatabaseSpec, camera: CameraSpec, rng: np.random.Generator) -> list[Pose]:
    """Lattice positions (spacing ``spec.spacing_m``, random per-scene offset) that lie in free space,
    each with ``spec.headings`` evenly spaced yaws (random per-scene phase). Order: y, then x, then yaw.
    Cameras stand ``camera.height_m`` above the floor under them (:func:`.floor.camera_z`)."""
    free = grid.free
    h, w = free.shape
    res = grid.resolution_m
    ox, oy = (float(v) for v in grid.origin_xy_m)
    off = rng.uniform(0.0, spec.spacing_m, size=2)
    phase = float(rng.uniform(0.0, 2 * math.pi / spec.headings))
    xs = ox + off[0] + np.arange(0.0, w * res, spec.spacing_m)
    ys = oy + off[1] + np.arange(0.0, h * res, spec.spacing_m)
    gx, gy = np.meshgrid(xs, ys)
    xy = np.round(np.stack([gx.ravel(), gy.ravel()], axis=1), 4)  # round first: the stored pose is tested
    xy = xy[grid.is_free(xy)]
    yaws = [math.remainder(phase + 2 * math.pi * k / spec.headings, 2 * math.pi) for k in range(spec.headings)]
    pitch = math.radians(camera.pitch_deg)
    return [Pose(float(x), float(y), camera_z(grid, float(x), float(y), camera.height_m), round(yaw, 6), pitch)
            for x, y in xy for yaw in yaws]


def trajectory_poses(grid, spec: DatabaseSpec, camera: CameraSpec, rng: np.random.Generator) -> list[Pose]:
    """Poses every ``spec.spacing_m`` along ``spec.trajectories`` random paths through the free space.

    Each path walks shortest routes (8-connected, on the free-space grid) between random goals until it is
    ``spec.trajectory_length_m`` long; the camera looks along the direction of travel.
    """
    cells = np.argwhere(grid.free)
    if len(cells) == 0:
        return []
    pitch = math.radians(camera.pitch_deg)
    poses: list[Pose] = []
    for _ in range(spec.trajectories):
        start = cells[rng.integers(len(cells))]
        path = [grid.cell_to_world(start[None])[0]]
        length, guard = 0.0, 0
        while length < spec.trajectory_length_m and guard < 20:
            guard += 1
            goal = cells[rng.integers(len(cells))]
            seg = shortest_path(grid, path[-1], grid.cell_to_world(goal[None])[0])
            for p in seg[1:]:
                length += float(np.hypot(*(p - path[-1])))
                path.append(p)
                if length >= spec.trajectory_length_m:
                    break
        pts = _resample(np.array(path), spec.spacing_m)
        for k in range(len(pts)):
            d = pts[min(k + 1, len(pts) - 1)] - pts[max(k - 1, 0)]
            yaw = math.atan2(d[1], d[0]) if np.any(d) else 0.0
            x, y = round(float(pts[k, 0]), 4), round(float(pts[k, 1]), 4)
            poses.append(Pose(x, y, _trajectory_z(grid, x, y, camera.height_m), round(yaw, 6), pitch))
    return poses


def _trajectory_z(grid, x: float, y: float, height_m: float) -> float:
    """Camera z at a resampled trajectory point; a point cut across a free-space corner (between two free
    cells) takes the floor of the nearest free cell."""
    z = camera_z(grid, x, y, height_m)
    if z == z:  # not NaN
        return z
    cells = np.argwhere(grid.free)
    xy = grid.cell_to_world(cells)
    rc = cells[int(np.argmin(np.hypot(xy[:, 0] - x, xy[:, 1] - y)))]
    return round(float(grid.floor_z_m[rc[0], rc[1]]) + height_m, 4)


def shortest_path(grid, a_xy: np.ndarray, b_xy: np.ndarray) -> list[np.ndarray]:
    """World points along a shortest free-space path from a to b (descending b's distance field)."""
    dist = grid.geodesic_from(np.asarray(b_xy, dtype=float))
    r, c = grid.world_to_cell(np.asarray(a_xy, dtype=float)[None])[0]
    h, w = dist.shape
    if not np.isfinite(dist[r, c]):
        return [np.asarray(a_xy, dtype=float)]
    out = [np.asarray(a_xy, dtype=float)]
    steps = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    for _ in range(h * w):
        best, best_rc = dist[r, c], None
        for dr, dc in steps:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and dist[rr, cc] < best:
                best, best_rc = dist[rr, cc], (rr, cc)
        if best_rc is None:
            break
        r, c = best_rc
        out.append(grid.cell_to_world(np.array([[r, c]]))[0])
    return out


def _resample(path: np.ndarray, step: float) -> np.ndarray:
    """(K, 2) points every ``step`` metres of arc length along a (M, 2) polyline."""
    seg = np.hypot(*np.diff(path, axis=0).T) if len(path) > 1 else np.zeros(0)
    s = np.r_[0.0, np.cumsum(seg)]
    if s[-1] == 0:
        return path[:1]
    t = np.arange(0.0, s[-1] + 1e-9, step)
    return np.stack([np.interp(t, s, path[:, 0]), np.interp(t, s, path[:, 1])], axis=1)
