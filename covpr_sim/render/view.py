"""One robot's view of a team: the single function that renders what a robot sees.

Both the dataset generator (database frames and query groups) and :class:`covpr_sim.Simulator` render
through :func:`render_view`, so a dataset image and a simulator observation of the same poses and
appearance are the same pixels. Poses follow :mod:`covpr_sim.records`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..geometry import camera_from_world
from ..records import CameraIntrinsics, Pose
from .renderer import ROBOT_INSTANCE_BASE, Renderer, RenderResult, body_pose

MOVED_VARIANT = "moved"
"""Name of the renderer variant that shows the scene with furniture moved (``Renderer.add_variant``)."""


@dataclass(frozen=True)
class Appearance:
    """What is changed at render time (the knobs of ``DatasetSpec.appearance``, as applied to one view).

    light_scale : factor on every light (1 = as built).
    tint        : (3,) RGB factor on every light colour ((1, 1, 1) = white).
    moved       : show the variant of the scene with furniture moved (:data:`MOVED_VARIANT`).
    occluders   : (x_m, y_m, yaw_rad) of person-sized occluders standing on the floor at z = 0, world frame,
                  or (x_m, y_m, yaw_rad, floor_z_m) on a scan's local floor.
    """

    light_scale: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    moved: bool = False
    occluders: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        scale = float(self.light_scale)
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"light_scale: expected a positive factor, got {self.light_scale!r}")
        tint = tuple(float(c) for c in self.tint)
        if len(tint) != 3 or not all(math.isfinite(c) and c >= 0 for c in tint):
            raise ValueError(f"tint: expected three factors >= 0 (R, G, B), got {self.tint!r}")
        occ = tuple(tuple(float(v) for v in o) for o in self.occluders)
        if any(len(o) not in (3, 4) or not all(math.isfinite(v) for v in o) for o in occ):
            raise ValueError(f"occluders: expected (x_m, y_m, yaw_rad) or (x_m, y_m, yaw_rad, floor_z_m), got "
                             f"{self.occluders!r}")
        object.__setattr__(self, "light_scale", scale)
        object.__setattr__(self, "tint", tint)
        object.__setattr__(self, "moved", bool(self.moved))
        object.__setattr__(self, "occluders", occ)

    @property
    def variant(self) -> str:
        return MOVED_VARIANT if self.moved else "default"


PLAIN = Appearance()
"""No change: database conditions."""


def box_in_view(pose: Pose, intr: CameraIntrinsics, corners_world: np.ndarray, margin_m: float = 1e-3) -> bool:
    """False only when a box (its 8 corners, (8, 3) world metres) lies wholly outside the camera's view
    frustum: behind the near plane (0.05 m) or beyond one of the four side planes, with ``margin_m`` to
    spare. True may include boxes just outside a corner of the frustum (the test is conservative)."""
    c = camera_from_world(pose) @ np.c_[np.asarray(corners_world, dtype=np.float64), np.ones(len(corners_world))].T
    x, y, z = c[0], c[1], c[2]  # forward, left, up
    if (x < 0.05 - margin_m).all():
        return False
    a, b = math.radians(intr.hfov_deg) / 2, math.radians(intr.vfov_deg) / 2
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    # signed distances to the left, right, top and bottom planes (inward normals, camera body frame)
    for d in (x * sa - y * ca, x * sa + y * ca, x * sb - z * cb, x * sb + z * cb):
        if (d < -margin_m).all():
            return False
    return True


def bodies_in_view(renderer: Renderer, poses: Sequence[Pose], k: int) -> list[int]:
    """Indices j != k of the robots whose bodies may appear in robot k's view (their bounding boxes)."""
    lo, hi = renderer.robot_mesh.bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    out = []
    for j, p in enumerate(poses):
        if j != k:
            m = body_pose(p, renderer.camera_height_m)
            if box_in_view(poses[k], renderer.intrinsics, corners @ m[:3, :3].T + m[:3, 3]):
                out.append(j)
    return out


def render_view(
    renderer: Renderer,
    poses: Sequence[Pose],
    k: int,
    appearance: Appearance = PLAIN,
    *,
    bodies: bool = True,
    depth: bool = True,
    ids: bool = False,
) -> RenderResult:
    """Render robot ``k``'s view of a team standing at ``poses`` (camera poses, one per robot).

    bodies     : draw the other robots' bodies (never robot k's own: its camera sits inside it).
    appearance : lighting, moved furniture and occluders applied to the view.
    depth, ids : also return depth (metres) / instance ids; robot j's body has id
                 ``ROBOT_INSTANCE_BASE + j`` (its index in ``poses``).
    """
    # bodies wholly outside the view frustum are left out: they would not draw a pixel, and each one costs
    # pyrender a primitive's lighting setup, a visible share of a small frame
    drawn = bodies_in_view(renderer, poses, k) if bodies and len(poses) > 1 else []
    res = renderer.render(poses[k], depth=depth, ids=ids, robots=[poses[j] for j in drawn],
                          occluders=appearance.occluders, light_scale=appearance.light_scale,
                          light_tint=appearance.tint, variant=appearance.variant)
    if ids and drawn:
        # the renderer numbers bodies in the order passed: map them back to their robots' indices
        inst = res.instance_id.copy()
        robot = inst >= ROBOT_INSTANCE_BASE
        inst[robot] = ROBOT_INSTANCE_BASE + np.asarray(drawn, dtype=inst.dtype)[inst[robot] - ROBOT_INSTANCE_BASE]
        res = RenderResult(res.rgb, res.depth_m, inst)
    return res
