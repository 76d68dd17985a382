import math

import numpy as np
import pytest

from covpr_sim.geometry import backproject, forward_vector, in_view, project, world_from_camera
from covpr_sim.records import CameraIntrinsics, Pose


def test_yaw_zero_looks_along_x_and_yaw_90_along_y():
    assert np.allclose(forward_vector(Pose(0, 0, 1, 0.0)), [1, 0, 0])
    assert np.allclose(forward_vector(Pose(0, 0, 1, math.pi / 2)), [0, 1, 0])
    assert np.allclose(forward_vector(Pose(0, 0, 1, 0.0, math.pi / 2)), [0, 0, 1])


def test_project_then_backproject_is_identity():
    rng = np.random.default_rng(0)
    intr = CameraIntrinsics(40, 30, 70.0)
    pose = Pose(1.0, -2.0, 1.2, 0.7, -0.1)
    depth = rng.uniform(0.5, 6.0, size=(30, 40)).astype(np.float32)
    pts, pix = backproject(depth, pose, intr)
    uv, d = project(pts, pose, intr)
    assert np.allclose(d, depth[pix[:, 0], pix[:, 1]], atol=1e-5)
    assert np.allclose(uv, pix[:, ::-1] + 0.5, atol=1e-4)
    assert in_view(uv, d, intr).all()


def test_point_to_the_left_projects_left_of_centre():
    intr = CameraIntrinsics(64, 64, 90.0)
    uv, d = project(np.array([[2.0, 1.0, 1.0]]), Pose(0, 0, 1, 0.0), intr)
    assert d[0] == pytest.approx(2.0)
    assert uv[0, 0] < 32 and uv[0, 1] == pytest.approx(32)


def test_world_from_camera_is_rigid():
    m = world_from_camera(Pose(1, 2, 3, 0.3, 0.2))
    assert np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3))
    assert np.isclose(np.linalg.det(m[:3, :3]), 1.0)
