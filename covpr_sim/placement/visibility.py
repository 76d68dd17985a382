"""Who sees whom, and how much of the ego's view a collaborator shares, from rendered depth.

Both tests compare geometry with a rendered depth image (metres along the optical axis, 0 = no hit), so
walls, furniture, occluders and other robots all block the line of sight exactly as in the images.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..geometry import backproject, in_view, project
from ..records import CameraIntrinsics, Pose

MIN_VISIBLE_POINTS = 3
"""A body counts as seen when at least this many of its surface sample points are unoccluded."""


def depth_tolerance_m(depth_m: np.ndarray) -> np.ndarray:
    """Agreement tolerance for two depths of the same surface: 5 cm plus 2 % of the distance."""
    return 0.05 + 0.02 * depth_m


def visible_points(points_world: np.ndarray, pose: Pose, depth_m: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """(P,) bool: each world point is inside the camera's view and not behind the rendered surface.

    points_world : (P, 3) metres. depth_m : (H, W) float32 rendered from ``pose``.
    A point is unoccluded when its depth is at most the rendered depth at its pixel plus the tolerance
    (a no-hit pixel, depth 0, occludes nothing).
    """
    uv, d = project(points_world, pose, intr)
    ok = in_view(uv, d, intr)
    out = np.zeros(len(d), dtype=bool)
    if not ok.any():
        return out
    cols = np.clip(uv[ok, 0].astype(int), 0, intr.width - 1)
    rows = np.clip(uv[ok, 1].astype(int), 0, intr.height - 1)
    surface = depth_m[rows, cols].astype(np.float64)
    out[ok] = (surface == 0) | (d[ok] <= surface + depth_tolerance_m(surface))
    return out


def sees_row(
    i: int, poses: Sequence[Pose], depth_m: np.ndarray, body_points: np.ndarray, intr: CameraIntrinsics,
    camera_height_m: float | None = None,
) -> tuple[bool, ...]:
    """(N+1,) ``row[j]``: agent i's camera sees agent j's body (``row[i]`` is False).

    depth_m : (H, W) float32 rendered from ``poses[i]`` with the other bodies drawn.
    body_points : (P, 3) body surface samples in the robot frame (origin on the floor under the camera).
    camera_height_m : the camera's height above the floor on a robot: bodies stand that far below their
                      camera poses, on the local floor (the renderer's rule). None: every body stands on
                      z = 0 (procedural floors only).
    """
    from ..render.renderer import body_pose, floor_pose  # geometry of the drawn bodies: one definition

    row = []
    for j, p in enumerate(poses):
        if j == i:
            row.append(False)
            continue
        m = floor_pose(p.x_m, p.y_m, p.yaw_rad) if camera_height_m is None else body_pose(p, camera_height_m)
        pts = body_points @ m[:3, :3].T + m[:3, 3]
        row.append(bool(visible_points(pts, poses[i], depth_m, intr).sum() >= MIN_VISIBLE_POINTS))
    return tuple(row)


def sees_matrix(
    poses: Sequence[Pose], depths: Sequence[np.ndarray], body_points: np.ndarray, intr: CameraIntrinsics,
    camera_height_m: float | None = None,
) -> tuple[tuple[bool, ...], ...]:
    """(N+1, N+1) ``sees[i][j]``: agent i's camera sees agent j's body in view and in line of sight.

    poses / depths : per agent, depth rendered from that agent with the other bodies drawn.
    body_points, camera_height_m : as in :func:`sees_row`.
    """
    return tuple(sees_row(i, poses, depths[i], body_points, intr, camera_height_m) for i in range(len(poses)))


def overlap_fraction(
    ego_pose: Pose, ego_depth: np.ndarray, other_pose: Pose, other_depth: np.ndarray, intr: CameraIntrinsics,
    stride: int = 4,
) -> float:
    """Fraction in [0, 1] of the ego's visible surface (its depth pixels, every ``stride``-th) that the other
    camera also sees: the reprojected point lies in the other view and agrees with the other's depth."""
    pts, _ = backproject(ego_depth, ego_pose, intr, stride=stride)
    if len(pts) == 0:
        return 0.0
    uv, d = project(pts, other_pose, intr)
    ok = in_view(uv, d, intr)
    if not ok.any():
        return 0.0
    cols = np.clip(uv[ok, 0].astype(int), 0, intr.width - 1)
    rows = np.clip(uv[ok, 1].astype(int), 0, intr.height - 1)
    surface = other_depth[rows, cols].astype(np.float64)
    agree = (surface > 0) & (np.abs(d[ok] - surface) <= depth_tolerance_m(surface))
    return round(float(agree.sum()) / len(pts), 6)
