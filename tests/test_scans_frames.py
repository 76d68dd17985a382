"""Frames: every scene.glb is valid Y-up glTF that trimesh re-imports upright, the same file from ``scene``
and ``generate``; scene.json holds the source-to-world transform; procedural free space bytes unchanged."""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest
import trimesh
from scan_meshes import parts_folder, vertex_coloured_room

import scenes
from covpr_sim.cli import main
from scenes.external import load_external, read_parts, world_triangles
from scenes.frames import export_scene_glb
from scenes.walkable import NORMAL_UP

# sha256 of free_space.npz of apartment seed 0 at robot radius 0.25 m, as written before scans got levels
# (floor_z_m): procedural datasets must keep their bytes. Change only with a deliberate format change.
APARTMENT_0_FREE_SPACE_SHA256 = "cfaccd6295ec96686672c57ad908835edf43946566cf95861abf659593eb95f6"


def test_procedural_free_space_bytes_are_unchanged(tmp_path):
    layout = scenes.generate_layout(scenes.load_preset("apartment", {"texture_size_px": 32}),
                                    np.random.default_rng(0))
    grid = scenes.free_space(layout, 0.25)
    assert grid.floor_z_m is None
    grid.save_npz(tmp_path / "f.npz")
    assert hashlib.sha256((tmp_path / "f.npz").read_bytes()).hexdigest() == APARTMENT_0_FREE_SPACE_SHA256
    with np.load(tmp_path / "f.npz") as z:
        assert sorted(z.files) == ["free", "origin_xy_m", "resolution_m"]


def _upright(glb: bytes, height_m: float) -> trimesh.Scene:
    """Re-import a GLB with trimesh (glTF coordinates: +Y up) and check the floor is the lowest large
    +Y-facing surface at y = 0 and the scene is ``height_m`` tall along +Y."""
    s = trimesh.load(io.BytesIO(glb), file_type="glb")
    lo, hi = s.bounds
    assert lo[1] == pytest.approx(0.0, abs=0.11) and hi[1] == pytest.approx(height_m, abs=0.11)
    tris = world_triangles(s)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    a = np.linalg.norm(n, axis=1)
    up = n[:, 1] > NORMAL_UP * a  # facing +Y
    floor = up & (np.abs(tris[:, :, 1].mean(axis=1)) < 0.02)
    assert a[floor].sum() / 2 > 10.0  # metres^2 of floor facing up at y = 0
    return s


def test_procedural_scene_glb_is_y_up():
    layout = scenes.generate_layout(scenes.load_preset("apartment", {"texture_size_px": 32}),
                                    np.random.default_rng(0))
    mesh = scenes.build_mesh(layout)
    back = _upright(export_scene_glb(mesh), layout.spec.ceiling_height_m)
    assert sorted(back.graph.nodes_geometry) == sorted(mesh.graph.nodes_geometry)


def test_source_to_world_maps_the_source_mesh_onto_the_world_mesh(tmp_path):
    room = vertex_coloured_room()
    room.apply_translation([1.0, 2.0, 0.5])  # floor at z = 0.5 in the file
    room.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # stored Y-up
    room.export(tmp_path / "room.glb")
    ext = load_external(tmp_path / "room.glb")
    src = world_triangles(read_parts(tmp_path / "room.glb")[0]).reshape(-1, 3)
    m = ext.source_to_world
    assert np.allclose(src @ m[:3, :3].T + m[:3, 3], world_triangles(ext.mesh).reshape(-1, 3), atol=1e-9)
    assert world_triangles(ext.mesh)[:, :, 2].min() == pytest.approx(-0.1, abs=1e-6)  # floor slab top at z = 0


def test_scan_scene_folder_has_y_up_glb_and_scene_json(tmp_path, capsys):
    parts_folder(tmp_path / "living")
    out = tmp_path / "out"
    assert main(["scene", "--mesh", str(tmp_path / "living"), "--out", str(out), "--views", "0"]) == 0
    printed = capsys.readouterr().out
    assert "up axis y (auto: z:" in printed and "floor: storey 0 of 1" in printed
    _upright((out / "scene.glb").read_bytes(), 2.5)
    info = json.loads((out / "scene.json").read_text())
    assert info["kind"] == "external" and info["up_axis"] == "y" and len(info["sources"]) == 3
    m = np.array(info["source_to_world"])
    assert np.allclose(m[:3, :3], trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])[:3, :3])
    assert info["levels"][0]["z_m"] == 0.0 and info["separable_objects"] >= 1
    grid = scenes.OccupancyGrid.load_npz(out / "free_space.npz")
    assert np.nanmax(np.abs(grid.floor_z_m)) < 0.01 and np.isnan(grid.floor_z_m[~grid.free]).all()


@pytest.mark.gl
def test_scene_and_generate_write_the_same_scene_glb(tmp_path):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    parts_folder(tmp_path / "living")
    assert main(["scene", "--mesh", str(tmp_path / "living"), "--out", str(tmp_path / "one"), "--views", "0"]) == 0
    spec_file = tmp_path / "s.toml"
    spec_file.write_text('[scenes]\nfamily = "mesh"\ntrain = 0\ntest = 1\nmeshes = ["living"]\n'
                         "[camera]\nwidth = 32\nheight = 32\n[queries]\ntrain = 0\ntest = 2\n"
                         "[database]\nspacing_m = 1.5\nheadings = 1\n")
    generate(load_spec(spec_file), tmp_path / "ds", mesh_base_dir=str(tmp_path), progress=False)
    scene_dir = tmp_path / "ds" / "scenes" / "test_000"
    assert (scene_dir / "scene.glb").read_bytes() == (tmp_path / "one" / "scene.glb").read_bytes()
    info = json.loads((scene_dir / "scene.json").read_text())
    assert info["sources"] == ["living/floor.obj", "living/table.obj", "living/walls.obj"]  # no machine paths
    assert main(["preview", str(tmp_path / "ds"), "--out", str(tmp_path / "montage.png")]) == 0  # reads scans too
