"""Cameras and bodies on the local floor: a robot's camera stands ``camera.height_m`` above the floor under
it, so on a scan with levels (a raised presbytery, a platform reached by stairs) its pose's ``z_m`` is that
floor's height plus the camera height. Procedural scenes have a flat floor at z = 0 and their free space no
``floor_z_m``: there ``z_m`` is the camera height exactly, as it always was.
"""

from __future__ import annotations

import math

import numpy as np

Z_DECIMALS = 4
"""Camera heights over a scan's floor are stored rounded to 0.1 mm, like the positions."""


def camera_z(grid, x_m: float, y_m: float, camera_height_m: float) -> float:
    """World z of a camera ``camera_height_m`` above the floor of ``grid`` (a ``scenes.OccupancyGrid``) at
    (x, y). NaN where the grid keeps no floor height there (outside its free space)."""
    if grid.floor_z_m is None:
        return camera_height_m
    f = float(grid.floor_at(np.array([[x_m, y_m]]))[0])
    return round(f + camera_height_m, Z_DECIMALS) if math.isfinite(f) else math.nan

