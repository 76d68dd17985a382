"""Portal culling: the door walk in top view, and pixels identical to drawing everything."""

from __future__ import annotations

import math

import numpy as np
import pytest

from covpr_sim.records import CameraIntrinsics, Pose
from covpr_sim.render.culling import Cells, horizontal_half_angle, visible_cells

INTR = CameraIntrinsics(64, 48, 90.0)


def _row_of_rooms() -> Cells:
    """Rooms A | B | C along x (4 m each), doors A-B at x = 4 and B-C at x = 8, both at y in [1.5, 2.5]."""
    rects = np.array([[0.0, 0.0, 4.0, 4.0], [4.0, 0.0, 8.0, 4.0], [8.0, 0.0, 12.0, 4.0]])

    def door(x):
        return np.array([[x - 0.06, 1.5], [x + 0.06, 1.5], [x + 0.06, 2.5], [x - 0.06, 2.5]])

    return Cells(rects, ((0, 1, door(4.0)), (1, 2, door(8.0))))


def test_door_walk_follows_the_line_of_sight():
    cells = _row_of_rooms()
    looking_through = visible_cells(cells, Pose(1.0, 2.0, 1.0, 0.0), INTR, 0.05)
    assert looking_through.tolist() == [True, True, True]  # both doors line up with the view
    away = visible_cells(cells, Pose(1.0, 2.0, 1.0, math.pi), INTR, 0.05)
    assert away.tolist() == [True, False, False]
    # from a corner of A the door to B is in view but the door to C is hidden behind B's wall
    corner = visible_cells(cells, Pose(3.0, 3.8, 1.0, -math.radians(70)), INTR, 0.05)
    assert corner.tolist() == [True, True, False]
    assert visible_cells(cells, Pose(-5.0, 2.0, 1.0, 0.0), INTR, 0.05) is None  # outside every room


def test_pitch_widens_the_wedge_until_unbounded():
    flat = horizontal_half_angle(Pose(0, 0, 1, 0, 0.0), INTR)
    tilted = horizontal_half_angle(Pose(0, 0, 1, 0, -0.5), INTR)
    assert flat == pytest.approx(math.pi / 4, abs=2e-3) and tilted > flat
    assert horizontal_half_angle(Pose(0, 0, 1, 0, -1.2), INTR) == math.pi


@pytest.mark.gl
@pytest.mark.parametrize("family", ["apartment", "office", "hall"])
def test_culling_never_removes_a_visible_room(family):
    """50 random poses (yaw, some pitch): culled frames equal frames that draw every triangle."""
    import scenes
    from covpr_sim.render.culling import cells_from_layout
    from covpr_sim.render.renderer import Renderer, point_lights

    lay = scenes.generate_layout(scenes.load_preset(family), np.random.default_rng(1))
    mesh = scenes.build_mesh(lay)
    xy = scenes.free_space(lay, 0.2).free_xy()
    rng = np.random.default_rng(7)
    poses = [Pose(float(p[0]), float(p[1]), 1.0, float(rng.uniform(-math.pi, math.pi)),
                  float(rng.choice([0.0, 0.0, -0.35, 0.35]))) for p in xy[rng.choice(len(xy), 50)]]
    frames = {}
    cells = cells_from_layout(lay)
    for name, c in (("culled", cells), ("all", None)):
        with Renderer(mesh, INTR, lights=point_lights(lay.lights), robot_body=None, cells=c) as r:
            frames[name] = [r.render(p) for p in poses]
    if family == "office":  # the walk really culls: most rooms of an office are hidden from any pose
        assert np.mean([visible_cells(cells, p, INTR, 0.05).mean() for p in poses]) < 0.5
    for a, b in zip(frames["culled"], frames["all"], strict=True):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m)
