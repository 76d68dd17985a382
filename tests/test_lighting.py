"""Baked lighting: the irradiance formula, light zones, and rendered pixels against the model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from covpr_sim.records import CameraIntrinsics, Pose
from covpr_sim.render.lighting import FILL_DIRECTION, K_DIFFUSE, Lighting, PointLight, frame_gain

UP = np.array([[0.0, 0.0, 1.0]])


def test_irradiance_matches_the_formula_for_one_light():
    lit = Lighting([PointLight((0.0, 0.0, 2.0), (1.0, 0.5, 0.25), 8.0)], ambient=0.4, fill=1.2)
    p = np.array([[1.0, 0.0, 0.0]])
    d2 = 1.0 + 4.0
    cos = 2.0 / math.sqrt(d2)
    expect = 0.4 + K_DIFFUSE * (1.2 * FILL_DIRECTION[2] + 8.0 * np.array([1.0, 0.5, 0.25]) * cos / d2)
    assert np.allclose(lit.irradiance(p, UP), expect)
    assert np.allclose(lit.irradiance(p, UP, point_lights=False), 0.4 + K_DIFFUSE * 1.2 * FILL_DIRECTION[2])


def test_a_zoned_light_stays_in_its_room():
    """A wall at x = 0 between room A (x < 0, lit) and room B: only A's face of the wall is lit."""
    lit = Lighting([PointLight((-2.0, 0.0, 2.0), intensity=8.0, zone=(-4.1, -2.0, 0.05, 2.0))], fill=0.0)
    faces_a = lit.irradiance(np.array([[-0.05, 0.0, 1.0]]), np.array([[-1.0, 0.0, 0.0]]))
    faces_b = lit.irradiance(np.array([[0.05, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    assert faces_a[0, 0] > 0.45 + 0.1 and np.allclose(faces_b, 0.45)


def test_unzoned_lights_take_the_four_nearest():
    lights = [PointLight((float(x), 0.0, 1.0), intensity=1.0) for x in range(6)]
    lit = Lighting(lights, ambient=0.0, fill=0.0)
    p = np.array([[0.0, 0.0, 0.0]])
    expect = sum(K_DIFFUSE * (1.0 / math.sqrt(x * x + 1)) / (x * x + 1) for x in range(4))
    assert np.allclose(lit.irradiance(p, UP), expect)


@pytest.mark.gl
def test_rendered_floor_equals_the_model():
    """Looking straight down at a uniform grey floor lit by ambient + fill only: every pixel is
    255 * albedo * (E * s) ** (1 / 2.2)."""
    from covpr_sim.render.renderer import Renderer

    floor = trimesh.creation.box([20.0, 20.0, 0.1])
    floor.apply_translation([0, 0, -0.05])
    floor.visual.face_colors = [128, 128, 128, 255]
    e = 0.45 + K_DIFFUSE * 1.6 * FILL_DIRECTION[2]
    with Renderer(floor, CameraIntrinsics(16, 16, 60.0), robot_body=None) as r:
        for scale in (1.0, 0.5):
            rgb = r.render(Pose(0.0, 0.0, 2.0, 0.0, -math.pi / 2), light_scale=scale).rgb
            expect = 255 * (128 / 255) ** (1 / 2.2) * (e * scale) ** (1 / 2.2)
            assert np.abs(rgb.astype(float) - expect).max() <= 1.5, (rgb.mean(), expect)


def test_frame_gain_is_the_display_power_of_scale_and_tint():
    assert np.allclose(frame_gain(0.5, (1.0, 0.8, 1.2)), (0.5 * np.array([1.0, 0.8, 1.2])) ** (1 / 2.2))
