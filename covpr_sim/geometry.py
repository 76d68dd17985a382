"""Camera geometry in the conventions of :mod:`covpr_sim.records` (Z up, yaw CCW from +X, pitch up).

The camera *body* frame used here is x forward, y left, z up (a robot's frame). Matrices are 4x4
homogeneous, float64, ``world_from_camera`` maps body-frame points to world points. Depth is measured
along the optical axis (body x), in metres.
"""

from __future__ import annotations

import math

import numpy as np

from .records import CameraIntrinsics, Pose


def rotation_world_from_body(yaw_rad: float, pitch_rad: float = 0.0) -> np.ndarray:
    """(3, 3) rotation whose columns are the body axes (forward, left, up) in world coordinates."""
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    forward = np.array([cp * cy, cp * sy, sp])
    left = np.array([-sy, cy, 0.0])
    up = np.array([-sp * cy, -sp * sy, cp])
    return np.stack([forward, left, up], axis=1)


def world_from_camera(pose: Pose) -> np.ndarray:
    """(4, 4) float64: body-frame (x forward, y left, z up) -> world."""
    m = np.eye(4)
    m[:3, :3] = rotation_world_from_body(pose.yaw_rad, pose.pitch_rad)
    m[:3, 3] = pose.position
    return m


def camera_from_world(pose: Pose) -> np.ndarray:
    """(4, 4) float64 inverse of :func:`world_from_camera`."""
    r = rotation_world_from_body(pose.yaw_rad, pose.pitch_rad)
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -r.T @ np.asarray(pose.position)
    return m


def forward_vector(pose: Pose) -> np.ndarray:
    """(3,) unit viewing direction in world coordinates."""
    return rotation_world_from_body(pose.yaw_rad, pose.pitch_rad)[:, 0]


def project(points_world: np.ndarray, pose: Pose, intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the image.

    points_world : (P, 3) float, metres.
    Returns ``uv`` (P, 2) float64 pixel coordinates (u right, v down; pixel centres at +0.5) and
    ``depth_m`` (P,) float64 along the optical axis; points behind the camera have depth <= 0.
    """
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    cam = (camera_from_world(pose) @ np.c_[p, np.ones(len(p))].T).T[:, :3]  # (P, 3) forward, left, up
    depth = cam[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.cx - intr.fx * cam[:, 1] / depth
        v = intr.cy - intr.fy * cam[:, 2] / depth
    return np.stack([u, v], axis=1), depth


def in_view(uv: np.ndarray, depth_m: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """(P,) bool: in front of the camera and inside the image bounds."""
    u, v = uv[:, 0], uv[:, 1]
    return (depth_m > 1e-6) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)


def backproject(depth_m: np.ndarray, pose: Pose, intr: CameraIntrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World points of the pixels that hit something.

    depth_m : (H, W) float, metres along the optical axis, 0 = no hit.
    Returns ``points`` (P, 3) float64 world coordinates and ``pix`` (P, 2) int (row, col) of each point,
    sampling every ``stride``-th pixel in both directions.
    """
    d = np.asarray(depth_m, dtype=np.float64)[::stride, ::stride]
    rows, cols = np.nonzero(d > 0)
    z = d[rows, cols]
    v = rows * stride + 0.5
    u = cols * stride + 0.5
    left = -(u - intr.cx) / intr.fx * z
    up = -(v - intr.cy) / intr.fy * z
    cam = np.stack([z, left, up, np.ones_like(z)], axis=0)
    pts = (world_from_camera(pose) @ cam).T[:, :3]
    return pts, np.stack([rows * stride, cols * stride], axis=1)


def yaw_towards(src_xy: np.ndarray, dst_xy: np.ndarray) -> float:
    """Yaw (rad, in (-pi, pi]) that makes a camera at ``src_xy`` look at ``dst_xy``."""
    d = np.asarray(dst_xy, dtype=float) - np.asarray(src_xy, dtype=float)
    return float(math.atan2(d[1], d[0]))
