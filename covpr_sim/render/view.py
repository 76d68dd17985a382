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

from ..records import Pose
from .renderer import ROBOT_INSTANCE_BASE, Renderer, RenderResult

MOVED_VARIANT = "moved"
"""Name of the renderer variant that shows the scene with furniture moved (``Renderer.add_variant``)."""


@dataclass(frozen=True)
class Appearance:
    """What is changed at render time (the knobs of ``DatasetSpec.appearance``, as applied to one view).

    light_scale : factor on every light (1 = as built).
    tint        : (3,) RGB factor on every light colour ((1, 1, 1) = white).
    moved       : show the variant of the scene with furniture moved (:data:`MOVED_VARIANT`).
    occluders   : (x_m, y_m, yaw_rad) of person-sized occluders standing on the floor, world frame.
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
        if any(len(o) != 3 or not all(math.isfinite(v) for v in o) for o in occ):
            raise ValueError(f"occluders: expected (x_m, y_m, yaw_rad) triples, got {self.occluders!r}")
        object.__setattr__(self, "light_scale", scale)
        object.__setattr__(self, "tint", tint)
        object.__setattr__(self, "moved", bool(self.moved))
        object.__setattr__(self, "occluders", occ)

    @property
    def variant(self) -> str:
        return MOVED_VARIANT if self.moved else "default"


PLAIN = Appearance()
"""No change: database conditions."""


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
    others = [p for j, p in enumerate(poses) if j != k] if bodies else []
    res = renderer.render(poses[k], depth=depth, ids=ids, robots=others, occluders=appearance.occluders,
                          light_scale=appearance.light_scale, light_tint=appearance.tint,
                          variant=appearance.variant)
    if ids and others:
        # the renderer numbers the bodies in the order passed (poses without k): shift those after k by one
        inst = res.instance_id
        after = inst >= ROBOT_INSTANCE_BASE + k
        res = RenderResult(res.rgb, res.depth_m, np.where(after, inst + 1, inst).astype(inst.dtype, copy=False))
    return res
