"""Rendering procedural scenes with the project's renderer: lit, closed (depth everywhere), rooms differ."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scenes import build_mesh, free_space, generate_layout, load_preset

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def rendered():
    from covpr_sim.records import CameraIntrinsics, Pose
    from covpr_sim.render.renderer import Renderer, point_lights

    lay = generate_layout(load_preset("apartment", {"texture_size_px": 64}), np.random.default_rng(11))
    grid = free_space(lay, 0.25)
    xy = grid.free_xy()
    ids = lay.rooms_at(xy)
    rooms = sorted({int(i) for i in ids if i >= 0}, key=lambda r: -lay.rooms[r].area_m2)[:2]
    lights = point_lights(lay.lights)
    out = {}
    with Renderer(build_mesh(lay), CameraIntrinsics(96, 96, 90.0), lights=lights, robot_body=None) as r:
        for rid in rooms:
            room = lay.rooms[rid]
            c = np.array([(room.rect[0] + room.rect[2]) / 2, (room.rect[1] + room.rect[3]) / 2])
            sel = xy[ids == rid]
            p = sel[np.argmin(np.linalg.norm(sel - c, axis=1))]
            out[rid] = [r.render(Pose(float(p[0]), float(p[1]), 1.0, k * math.pi / 2, 0.0)) for k in range(4)]
    return lay, out


def test_views_lit_and_closed(rendered):
    _, views = rendered
    for res_list in views.values():
        for res in res_list:
            # every ray hits a wall, floor, ceiling or object (up to rare single-pixel rasterisation cracks
            # where door trim meets the floor: at most 0.1 % of pixels)
            assert (res.depth_m > 0).mean() >= 0.999
            assert res.depth_m.max() < 15.0
            gray = res.rgb.astype(float).mean(axis=2)
            assert 40 < gray.mean() < 235 and gray.std() > 5  # lit, not blank, textured


def test_two_rooms_look_different(rendered):
    _, views = rendered
    a, b = (np.stack([v.rgb for v in views[k]]).astype(float) for k in list(views)[:2])
    assert np.abs(a - b).mean() > 20
