"""Scans under appearance change and light: ``move_prob`` moves a separable object standing on the floor or
is refused with exit 2; scans without lights get default lighting that brightens their views."""

from __future__ import annotations

import numpy as np
import pytest
from scan_meshes import parts_folder, vertex_coloured_room

from covpr_sim.cli import main
from covpr_sim.scene_asset import build_scene_asset, moved_variant
from covpr_sim.spec import load_spec
from scenes import SpecError
from scenes.external import load_external, world_triangles
from scenes.scan_objects import separable_objects


def _spec(tmp_path, mesh: str, move_prob: float, extra: str = ""):
    f = tmp_path / "s.toml"
    f.write_text(f'[scenes]\nfamily = "mesh"\ntrain = 0\ntest = 1\nmeshes = ["{mesh}"]\n'
                 f"[camera]\nwidth = 32\nheight = 32\n[queries]\ntrain = 0\ntest = 4\n"
                 f"[database]\nspacing_m = 1.5\nheadings = 1\n[appearance]\nmove_prob = {move_prob}\n{extra}")
    return f


def test_the_table_of_a_parts_scan_is_found_and_moved(tmp_path):
    parts_folder(tmp_path / "living")
    spec = load_spec(_spec(tmp_path, "living", 1.0, "move_shift_m = 0.5\n"))
    asset = build_scene_asset(spec, "test_000", 0, str(tmp_path))
    assert [o.node.split("/")[0] for o in asset.objects] == ["001_table.obj"]  # top and legs: one object
    (table,) = asset.objects
    assert table.hi_m[2] == pytest.approx(0.75, abs=0.01) and table.lo_m[2] == pytest.approx(0.0, abs=0.01)
    mesh, grid = moved_variant(asset, spec)
    before, after = world_triangles(asset.mesh), world_triangles(mesh)
    changed = np.any(np.abs(before - after) > 1e-9, axis=(1, 2))
    names = sorted(asset.mesh.graph.nodes_geometry)
    sizes = [len(asset.mesh.geometry[asset.mesh.graph[n][1]].faces) for n in names]
    table_rows = np.zeros(len(before), bool)
    start = int(np.sum(sizes[: names.index(table.node)]))
    table_rows[start : start + sizes[names.index(table.node)]] = True
    assert changed.any() and not changed[~table_rows].any()  # only the table moved
    assert np.allclose(after[table_rows][:, :, 2], before[table_rows][:, :, 2])  # it still stands on the floor
    assert not np.array_equal(grid.free, asset.free.free[: grid.free.shape[0], : grid.free.shape[1]]) or \
        grid.free.shape != asset.free.free.shape  # the free space follows the table


def test_move_prob_on_a_fused_scan_is_refused_with_exit_2(tmp_path, capsys):
    vertex_coloured_room().export(tmp_path / "room.ply")  # one surface: nothing separable
    spec_file = _spec(tmp_path, "room.ply", 0.5)
    with pytest.raises(SpecError, match="appearance.move_prob"):
        build_scene_asset(load_spec(spec_file), "test_000", 0, str(tmp_path))
    assert main(["generate", str(spec_file), "--out", str(tmp_path / "ds")]) == 2
    assert "appearance.move_prob: scan 'room.ply' has no separable object" in capsys.readouterr().err


def test_default_lights_follow_the_room_rule(tmp_path):
    vertex_coloured_room(width=8.0, depth=6.0).export(tmp_path / "room.ply")
    ext = load_external(tmp_path / "room.ply")
    # free space 7.4 x 5.4 m = 40 m^2 -> a 2 x 2 grid (one light per ~12 m^2 of the procedural rooms)
    assert len(ext.lights) == 4
    xy = np.array([lt.position_m[:2] for lt in ext.lights])
    assert np.allclose(np.sort(np.abs(xy[:, 0])), 7.4 / 4, atol=0.1) and ext.free.is_free(xy).all()
    assert separable_objects(ext.mesh, ext.free, ext.walkable.walkable_cells, 1.5) == ()


@pytest.mark.gl
def test_a_vertex_coloured_scan_renders_lit(tmp_path):
    from covpr_sim.records import CameraIntrinsics, Pose
    from covpr_sim.render.renderer import Renderer, point_lights

    vertex_coloured_room().export(tmp_path / "room.ply")
    ext = load_external(tmp_path / "room.ply")
    pose = Pose(-2.0, -1.0, 1.0, 0.5, -0.3)  # look across the room and down at the red floor
    lit, dark = [], []
    for lights, out in ((ext.lights, lit), ((), dark)):
        pls = point_lights(lights)
        with Renderer(ext.mesh, CameraIntrinsics(48, 48, 90.0), lights=pls, robot_body=None, double_sided=True) as r:
            out.append(r.render(pose).rgb.astype(np.float64))
    lit, dark = lit[0], dark[0]
    assert lit.mean() > dark.mean() + 10 and 90 < lit.mean() < 240  # the lights add, brightness stays sane
    floor = lit[-8:].reshape(-1, 3).mean(axis=0)
    assert floor[0] > 1.8 * floor[1]  # the vertex colours (red floor) survive the lighting
