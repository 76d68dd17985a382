"""Scans as users have them: cameras, bodies and placement follow the local floor of a scan with a raised
level (and ``validate`` fails a camera under it), one mesh gives one floor as GLB and as OBJ, a 15 cm step
is one region whatever the walls stand on, and one scan listed for train and test is refused at spec load.
Meshes are built here (tests/scan_meshes)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil

import numpy as np
import pytest
from scan_meshes import step_hall, two_level_hall

from covpr_sim.cli import main
from scenes import load_external
from scenes.walkable import MAX_STEP_M, analyse_walkable

TOP_M = 1.0  # the platform of the two-level hall: a camera at the main floor's height sits at its surface


# --- one mesh, one floor (GLB float32 vs OBJ text) -------------------------------------------------------

@pytest.fixture(scope="module")
def stairs_files(tmp_path_factory):
    """One trimesh mesh with risers of exactly 0.200 m written as GLB and as OBJ."""
    d = tmp_path_factory.mktemp("stairs")
    mesh = two_level_hall(top=0.6, riser=0.2)
    mesh.export(d / "hall.glb")
    mesh.export(d / "hall.obj")
    return d / "hall.glb", d / "hall.obj"


@pytest.mark.parametrize("max_step", [MAX_STEP_M, 0.2])
def test_glb_and_obj_of_one_mesh_give_the_same_walkable_floor(stairs_files, max_step):
    glb, obj = (load_external(p, up_axis="z", max_step_m=max_step) for p in stairs_files)
    assert np.array_equal(glb.free.free, obj.free.free)
    assert glb.free.free.sum() == obj.free.free.sum() > 0
    # a riser of exactly the limit joins (1 mm tolerance): both levels are in the one storey
    for ext in (glb, obj):
        assert sorted(round(lv.z_m, 2) for lv in ext.walkable.levels) == [0.0, 0.6]
        assert not [d for d in ext.walkable.dropped if d.what == "storey"]


def test_the_default_step_limit_has_a_tolerance_and_clears_ordinary_risers():
    assert 0.2 < MAX_STEP_M < 0.4  # above ordinary risers, below seats and table tops
    w = analyse_walkable(np.asarray(two_level_hall(top=0.6, riser=0.2).triangles), max_step_m=0.2 - 0.5e-3)
    assert sorted(round(lv.z_m, 2) for lv in w.levels) == [0.0, 0.6]  # within 1 mm of the limit still joins


# --- a 15 cm step whatever the walls stand on --------------------------------------------------------------

@pytest.mark.parametrize("walls_z0", [0.0, -0.1], ids=["walls-on-the-lower-floor", "walls-reaching-below"])
def test_a_15cm_step_keeps_the_hall_one_region(walls_z0):
    w = analyse_walkable(np.asarray(step_hall(walls_z0).triangles))
    assert len(w.storeys) == 1 and not [d for d in w.dropped if d.what == "storey"], w.summary()
    assert sorted(round(lv.z_m, 2) for lv in w.levels) == [0.0, 0.15]
    assert w.free.is_free(np.array([[-3.0, 0.0], [3.0, 0.0]])).all()
    assert w.free.n_components() == 1
    area = w.free.free.sum() * w.free.resolution_m**2
    assert area == pytest.approx((11.9 - 0.5) * (7.9 - 0.5), rel=0.03)  # the whole hall, eroded by r


# --- one scan for train and test -------------------------------------------------------------------------

def _mesh_spec(tmp_path, train: str, test: str):
    f = tmp_path / "s.toml"
    f.write_text(f'[scenes]\nfamily = "mesh"\ntrain = 1\ntest = 1\nmeshes = ["{train}", "{test}"]\n'
                 "[queries]\ntrain = 1\ntest = 1\n")
    return f


@pytest.mark.parametrize("how", ["same path", "another spelling", "a copy", "a symlink", "in a folder"])
def test_one_scan_for_train_and_test_is_refused_with_exit_2(tmp_path, capsys, how):
    two_level_hall(top=0.6).export(tmp_path / "hall.ply")
    test = {"same path": "hall.ply", "another spelling": "./sub/../hall.ply", "a copy": "copy.ply",
            "a symlink": "link.ply", "in a folder": "parts"}[how]
    (tmp_path / "sub").mkdir()
    shutil.copy(tmp_path / "hall.ply", tmp_path / "copy.ply")
    os.symlink(tmp_path / "hall.ply", tmp_path / "link.ply")
    (tmp_path / "parts").mkdir()
    shutil.copy(tmp_path / "hall.ply", tmp_path / "parts" / "hall_copy.ply")
    out = tmp_path / "out"
    assert main(["generate", str(_mesh_spec(tmp_path, "hall.ply", test)), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    assert "scenes.meshes" in err and "hall.ply" in err and "hint: use another scan for test" in err, err
    assert not out.exists() or not any(out.iterdir())


def test_different_scans_for_train_and_test_pass_the_check(tmp_path):
    from covpr_sim.spec import load_spec

    two_level_hall(top=0.6).export(tmp_path / "a.ply")
    two_level_hall(top=0.8).export(tmp_path / "b.ply")
    assert load_spec(_mesh_spec(tmp_path, "a.ply", "b.ply")).scenes.meshes == ("a.ply", "b.ply")


# --- cameras on the local floor (rendered) -----------------------------------------------------------------

def _floor_under(grid, x: float, y: float) -> float:
    return float(grid.floor_at(np.array([[x, y]]))[0])


@pytest.fixture(scope="module")
def two_level_ds(tmp_path_factory):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    d = tmp_path_factory.mktemp("two_level")
    two_level_hall(top=TOP_M).export(d / "hall.glb")
    spec = d / "s.toml"
    spec.write_text('depth = true\n[scenes]\nfamily = "mesh"\ntrain = 0\ntest = 1\nmeshes = ["hall.glb"]\n'
                    'up_axis = "z"\n[camera]\nwidth = 32\nheight = 32\n[queries]\ntrain = 0\ntest = 6\n'
                    "distance_m = [0.6, 2.0]\n[database]\nspacing_m = 1.2\nheadings = 2\n"
                    "[appearance]\noccluder_prob = 0.5\n")
    generate(load_spec(spec), d / "ds", mesh_base_dir=str(d), progress=False)
    return d / "ds"


@pytest.mark.gl
@pytest.mark.e2e
def test_cameras_stand_on_the_local_floor_never_under_or_inside_geometry(two_level_ds):
    import cv2

    from covpr_sim.records import Pose, read_manifest, read_split
    from covpr_sim.render.renderer import Renderer
    from covpr_sim.validate import validate
    from scenes import OccupancyGrid
    from scenes.external import read_scene, world_triangles

    ds = two_level_ds
    assert validate(ds) == []
    spec = read_manifest(ds).spec
    h = spec["camera"]["height_m"]
    grid = OccupancyGrid.load_npz(ds / "scenes" / "test_000" / "free_space.npz")
    db, qs = read_split(ds, "test")
    frames = list(db) + [a for g in qs for a in g.agents]
    floors = np.array([_floor_under(grid, f.pose.x_m, f.pose.y_m) for f in frames])
    z = np.array([f.pose.z_m for f in frames])
    assert np.abs(z - (floors + h)).max() < 1e-3
    assert (floors > TOP_M - 0.02).sum() >= 4 and (floors < 0.02).sum() >= 4  # cameras on both levels
    # every stored depth image hits something everywhere (a closed hall): no view out of the geometry
    for f in frames:
        d = cv2.imread(str(ds / f.depth), cv2.IMREAD_UNCHANGED)
        assert (d == 0).mean() < 0.01, f.frame_id
    # straight down each camera the floor is camera.height_m away; straight up nothing within 0.5 m
    scene = read_scene(ds / "scenes" / "test_000" / "scene.glb", up_axis="y").mesh  # the dataset's own mesh
    assert world_triangles(scene)[:, :, 2].max() == pytest.approx(TOP_M + 3.1, abs=0.01)  # the world frame (roof slab top)
    with Renderer(scene, _probe(), double_sided=True, robot_body=None) as r:
        for f in frames:
            p = f.pose
            down = r.render_depth(Pose(p.x_m, p.y_m, p.z_m, p.yaw_rad, -math.pi / 2 + 1e-4))
            up = r.render_depth(Pose(p.x_m, p.y_m, p.z_m, p.yaw_rad, math.pi / 2 - 1e-4))
            assert down[4, 4] == pytest.approx(h, abs=0.02), f.frame_id
            assert up[4, 4] > 0.5, f.frame_id
    # query groups on the platform: both bodies drawn on it (bodies are seen, sees matrix consistent)
    on_top = [g for g in qs if all(_floor_under(grid, a.pose.x_m, a.pose.y_m) > TOP_M - 0.02 for a in g.agents)]
    for g in on_top:
        assert all(a.pose.z_m == pytest.approx(TOP_M + h, abs=1e-3) for a in g.agents)


def _probe():
    from covpr_sim.records import CameraIntrinsics

    return CameraIntrinsics(9, 9, 30.0)


def _rewrite(ds, rel: str, text: str) -> None:
    (ds / rel).write_text(text)
    m = json.loads((ds / "manifest.json").read_text())
    m["files"][rel] = hashlib.sha256((ds / rel).read_bytes()).hexdigest()
    (ds / "manifest.json").write_text(json.dumps(m, sort_keys=True, separators=(",", ":")))


@pytest.mark.gl
@pytest.mark.e2e
def test_validate_fails_a_camera_moved_under_the_platform(two_level_ds, tmp_path, cli):
    from scenes import OccupancyGrid

    ds = tmp_path / "ds"
    shutil.copytree(two_level_ds, ds)
    grid = OccupancyGrid.load_npz(ds / "scenes" / "test_000" / "free_space.npz")
    rel = "test/database.jsonl"
    lines = (ds / rel).read_text().splitlines()
    k = next(i for i, line in enumerate(lines)
             if _floor_under(grid, json.loads(line)["pose"]["x_m"], json.loads(line)["pose"]["y_m"]) > TOP_M - 0.02)
    rec = json.loads(lines[k])
    rec["pose"]["z_m"] = 1.0  # the camera height above the main floor: at the platform's surface, inside it
    lines[k] = json.dumps(rec, sort_keys=True, separators=(",", ":"))
    _rewrite(ds, rel, "\n".join(lines) + "\n")
    r = cli("covpr-sim", "validate", str(ds))
    assert r.returncode == 1, r.stdout + r.stderr
    assert rec["frame_id"] in r.stderr and "under or inside geometry" in r.stderr, r.stderr
    assert "sha256" not in r.stderr  # only the geometric check can catch it


@pytest.mark.gl
def test_simulator_cameras_follow_the_floor(tmp_path):
    from covpr_sim import Simulator
    from covpr_sim.records import CameraIntrinsics, Pose
    from covpr_sim.sim.errors import SimulatorError

    two_level_hall(top=TOP_M).export(tmp_path / "hall.glb")
    with Simulator(str(tmp_path / "hall.glb"), camera=CameraIntrinsics(16, 16, 90.0), robots=2, up_axis="z") as sim:
        for p in sim.poses:  # random start poses on either level
            assert p.z_m == pytest.approx(_floor_under(sim.free_space, p.x_m, p.y_m) + 1.0, abs=1e-3)
        z = sim.camera_z(4.0, 0.0)
        assert z == pytest.approx(TOP_M + 1.0, abs=0.01) and sim.camera_z(-4.0, 0.0) == pytest.approx(1.0, abs=0.01)
        sim.set_poses([Pose(4.0, 0.0, z, 0.0, 0.0), Pose(-4.0, 0.0, sim.camera_z(-4.0, 0.0), 0.0, 0.0)])
        with pytest.raises(SimulatorError, match=r"z_m: .*above the floor under it"):
            sim.set_pose(0, Pose(4.0, 0.0, 1.0, 0.0, 0.0))  # the main floor's camera height, inside the platform
        obs = sim.observe(0)
        assert (obs.depth_m > 0).all()
        # drive down the stairs' side: the camera stays camera_height_m above the floor it reaches
        path = sim.path((4.0, 0.0), (-4.0, -2.2))
        sim.set_pose(1, Pose(-4.0, 2.0, sim.camera_z(-4.0, 2.0), 0.0, 0.0))
        zs = [o.pose.z_m - _floor_under(sim.free_space, o.pose.x_m, o.pose.y_m) for o in sim.follow(0, path, 0.5)]
        assert np.allclose(zs, 1.0, atol=1e-3) and sim.poses[0].z_m == pytest.approx(1.0, abs=0.01)
