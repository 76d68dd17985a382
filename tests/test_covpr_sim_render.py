"""Renderer: analytic depth, the yaw convention, determinism, a golden image, robot bodies, ids."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from covpr_sim.records import CameraIntrinsics, Pose

pytestmark = pytest.mark.gl
GOLDEN = Path(__file__).parent / "golden" / "box_room_32.png"
REGENERATE = os.environ.get("COVPR_REGEN_GOLDEN") == "1"  # COVPR_REGEN_GOLDEN=1 pytest ... rewrites it


def box_room(half=5.0, height=3.0) -> trimesh.Scene:
    """A closed room [-half, half]^2 x [0, height]: +X wall red, +Y green, -X blue, -Y grey."""
    s = trimesh.Scene()

    def slab(name, center, extents, rgb):
        b = trimesh.creation.box(extents)
        b.apply_translation(center)
        b.visual.face_colors = [*rgb, 255]
        s.add_geometry(b, node_name=name, geom_name=name)

    t = 0.2
    slab("wall_px", (half + t / 2, 0, height / 2), (t, 2 * half, height), (255, 0, 0))
    slab("wall_py", (0, half + t / 2, height / 2), (2 * half, t, height), (0, 255, 0))
    slab("wall_nx", (-half - t / 2, 0, height / 2), (t, 2 * half, height), (0, 0, 255))
    slab("wall_ny", (0, -half - t / 2, height / 2), (2 * half, t, height), (128, 128, 128))
    slab("floor", (0, 0, -t / 2), (2 * half, 2 * half, t), (90, 70, 50))
    slab("ceiling", (0, 0, height + t / 2), (2 * half, 2 * half, t), (230, 230, 230))
    return s


@pytest.fixture(scope="module")
def renderer():
    from covpr_sim.render.renderer import Renderer

    with Renderer(box_room(), CameraIntrinsics(32, 32, 90.0), camera_height_m=1.0) as r:
        yield r


@pytest.mark.parametrize("x,yaw_deg,expected", [(0.0, 0, 5.0), (1.5, 0, 3.5), (-2.0, 180, 3.0), (0.0, 90, 5.0)])
def test_centre_depth_equals_wall_distance(renderer, x, yaw_deg, expected):
    res = renderer.render(Pose(x, 0.0, 1.0, math.radians(yaw_deg)))
    centre = res.depth_m[15:17, 15:17]  # the 4 pixels around the optical axis
    assert np.all(np.abs(centre - expected) < 0.01)


def test_yaw_convention_colours(renderer):
    red = renderer.render(Pose(0, 0, 1.0, 0.0)).rgb[16, 16].astype(int)
    green = renderer.render(Pose(0, 0, 1.0, math.pi / 2)).rgb[16, 16].astype(int)
    assert red[0] > 2 * max(red[1], red[2]) and red[0] > 60
    assert green[1] > 2 * max(green[0], green[2]) and green[1] > 60


def test_pitch_up_sees_the_ceiling(renderer):
    d = renderer.render(Pose(0, 0, 1.0, 0.0, math.pi / 2)).depth_m
    assert abs(float(d[16, 16]) - 2.0) < 0.01


def test_same_pose_gives_identical_pixels(renderer):
    a = renderer.render(Pose(0.3, -0.4, 1.0, 0.8))
    b = renderer.render(Pose(0.3, -0.4, 1.0, 0.8))
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m)


def test_golden_image(renderer):
    from covpr_sim.imageio import read_rgb, write_rgb_png

    rgb = renderer.render(Pose(-1.0, -1.0, 1.0, math.radians(45))).rgb
    if REGENERATE or not GOLDEN.exists():
        write_rgb_png(GOLDEN, rgb)
        if not REGENERATE:
            pytest.fail(f"golden image was missing and has been written to {GOLDEN}; commit it")
    ref = read_rgb(GOLDEN)
    diff = np.abs(rgb.astype(int) - ref.astype(int))
    assert diff.mean() < 2.0 and np.percentile(diff, 99) < 24, f"mean {diff.mean():.2f}"


def test_robot_bodies_are_seen_and_occlude(renderer):
    pose = Pose(0, 0, 1.0, 0.0)
    without = renderer.render(pose, ids=True)
    with_robot = renderer.render(pose, ids=True, robots=[Pose(2.0, 0.0, 1.0, 0.0)])
    from covpr_sim.render.renderer import ROBOT_INSTANCE_BASE

    assert not (without.instance_id >= ROBOT_INSTANCE_BASE).any()
    robot_px = with_robot.instance_id == ROBOT_INSTANCE_BASE
    assert robot_px.sum() > 10
    assert (with_robot.depth_m[robot_px] < 2.1).all()  # the body stands 2 m away, in front of the wall
    assert not np.array_equal(without.rgb, with_robot.rgb)


def test_instance_ids_name_the_walls(renderer):
    res = renderer.render(Pose(0, 0, 1.0, 0.0), ids=True)
    name = renderer.instance_names[res.instance_id[16, 16] - 1]
    assert name == "wall_px"


def test_light_scale_darkens(renderer):
    pose = Pose(0, 0, 1.0, 0.3)
    bright = renderer.render(pose).rgb.astype(float).mean()
    dark = renderer.render(pose, light_scale=0.4).rgb.astype(float).mean()
    assert dark < 0.7 * bright


def test_renderer_works_in_spawned_worker_processes():
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        depths = pool.map(_render_centre_depth, [0.0, 1.0])
    assert depths == pytest.approx([5.0, 4.0], abs=0.01)


def _render_centre_depth(x: float) -> float:
    from covpr_sim.render.renderer import Renderer

    with Renderer(box_room(), CameraIntrinsics(16, 16, 60.0), robot_body=None) as r:
        return float(r.render(Pose(x, 0, 1.0, 0.0)).depth_m[7:9, 7:9].mean())


def test_pixels_are_identical_across_processes():
    """pyrender iterates sets of nodes; our OrderedScene makes draw order (so pixels) stable. Also across
    llvmpipe's thread counts (the renderer's default is LP_NUM_THREADS=0)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    hashes = []
    for threads in ("", "", "2"):  # a fresh process each: Mesa reads LP_NUM_THREADS once
        with ctx.Pool(1) as pool:
            hashes.append(pool.apply(_render_hashes, (threads,)))
    assert hashes[0] == hashes[1] == hashes[2]


def _render_hashes(lp_threads: str) -> list[str]:
    import hashlib
    import os

    if lp_threads:
        os.environ["LP_NUM_THREADS"] = lp_threads

    from covpr_sim.render.renderer import PointLight, Renderer

    lights = [PointLight((x, y, 2.8), (1.0, 0.9 + 0.03 * i, 0.8), 6.0)
              for i, (x, y) in enumerate([(-3, -3), (3, -3), (-3, 3), (3, 3)])]
    with Renderer(box_room(), CameraIntrinsics(48, 48, 90.0), lights=lights) as r:
        return [hashlib.sha1(r.render(Pose(0.1 * k, -0.2 * k, 1.0, 0.7 * k), robots=[Pose(1.5, 0.5, 1.0, 0.0)]).rgb
                             .tobytes()).hexdigest() for k in range(6)]


def test_osmesa_fallback_renders(tmp_path):
    """The OSMesa platform (libosmesa6, installed by `make`) renders the same analytic depth as EGL."""
    code = ("from covpr_sim.render.renderer import Renderer; from covpr_sim.records import CameraIntrinsics, Pose;"
            "import trimesh; b = trimesh.creation.box([10, 10, 3]); b.invert(); b.apply_translation([0, 0, 1.5]);"
            "r = Renderer(b, CameraIntrinsics(16, 16, 60.0), robot_body=None);"
            "print(float(r.render(Pose(1, 0, 1, 0)).depth_m[7:9, 7:9].mean())); r.close()")
    env = {**os.environ, "COVPR_GL_PLATFORM": "osmesa"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parents[1], timeout=120)
    assert r.returncode == 0, r.stderr[-500:]
    assert abs(float(r.stdout.strip().splitlines()[-1]) - 4.0) < 0.01


def _textured_room(box_x: float) -> trimesh.Scene:
    """An inverted, checker-textured 6 x 4 x 2.6 m box (its own image object each call) and a box at x."""
    from PIL import Image

    room = trimesh.creation.box([6.0, 4.0, 2.6])
    room.invert()
    room.apply_translation([0, 0, 1.3])
    check = (np.indices((16, 16)).sum(0) % 2 * 180 + 40).astype(np.uint8)
    room.visual = trimesh.visual.TextureVisuals(uv=(room.vertices[:, :2] + room.vertices[:, 1:]) / 4.0,
                                                image=Image.fromarray(np.stack([check] * 3, -1)))
    item = trimesh.creation.box([0.5, 0.5, 1.0])
    item.apply_translation([box_x, 0.0, 0.5])
    item.visual.face_colors = [200, 40, 40, 255]
    s = trimesh.Scene()
    s.add_geometry(room, node_name="room")
    s.add_geometry(item, node_name="item")
    return s


def test_variants_share_their_texture_upload():
    """A variant with the same texture image reuses the default's GL texture (a scene's atlas is uploaded
    once), and each variant still shows its own geometry, as a renderer of that scene alone does."""
    from covpr_sim.render.renderer import Renderer

    intr, pose = CameraIntrinsics(32, 32, 90.0), Pose(-2.0, 0.0, 1.0, 0.0, 0.0)
    with Renderer(_textured_room(1.5), intr, robot_body=None) as r:
        r.add_variant("moved", _textured_room(0.5))
        default, moved = r.render(pose).rgb, r.render(pose, variant="moved").rgb
        textures = {t for node in r._variants.values() for p in node.mesh.primitives for t in p.material.textures}
    with Renderer(_textured_room(0.5), intr, robot_body=None) as alone:
        expected = alone.render(pose).rgb
    assert len(textures) == 1
    assert not np.array_equal(default, moved)
    np.testing.assert_array_equal(moved, expected)
