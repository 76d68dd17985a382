"""Small 2-D helpers: oriented-rectangle overlap (separating axes) and rectangle containment."""

from __future__ import annotations

import numpy as np

from .layout import Rect


def obb_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """a, b: (4, 2) convex quad corners. True if they overlap or come closer than ``gap`` along some axis."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        pa, pb = a @ normals.T, b @ normals.T  # (4, 4): corner projections per axis
        if np.any((pa.max(0) + gap <= pb.min(0)) | (pb.max(0) + gap <= pa.min(0))):
            return False
    return True


def rect_corners(r: Rect) -> np.ndarray:
    x0, y0, x1, y1 = r
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def inside_rect(corners: np.ndarray, r: Rect, margin: float = 0.0) -> bool:
    x0, y0, x1, y1 = r
    return bool(np.all(corners[:, 0] >= x0 + margin) and np.all(corners[:, 0] <= x1 - margin)
                and np.all(corners[:, 1] >= y0 + margin) and np.all(corners[:, 1] <= y1 - margin))


def rects_overlap(a: Rect, b: Rect) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
