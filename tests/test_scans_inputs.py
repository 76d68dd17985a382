"""Scan inputs: a folder of OBJ parts with MTL and PNG texture, several files, vertex-coloured PLY, refused
formats and empty files, spec entries that are folders or lists. Meshes are built here (tests/scan_meshes)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh
from PIL import Image
from scan_meshes import parts_folder, vertex_coloured_room

from covpr_sim.config_loader import ConfigError
from covpr_sim.spec import load_spec, resolve_mesh
from scenes import SpecError, load_external
from scenes.external import mesh_files


def test_folder_of_obj_parts_loads_with_its_texture(tmp_path):
    folder = parts_folder(tmp_path / "living")
    ext = load_external(folder)
    assert [f.rsplit("/", 1)[-1] for f in ext.sources] == ["floor.obj", "table.obj", "walls.obj"]
    assert ext.up_axis == "y"  # OBJ from artist tools: auto finds the Y-up convention
    floor = next(g for n, g in ext.mesh.geometry.items() if "floor" in n)
    tex = np.asarray(floor.visual.material.image.convert("RGB"))
    assert np.array_equal(tex, np.asarray(Image.open(folder / "oak.png").convert("RGB")))  # resolved via the MTL
    g = ext.free
    assert g.n_components() == 1
    area = g.free.sum() * g.resolution_m**2
    expected = (5.9 - 0.5) * (3.9 - 0.5) - (1.0 + 0.5) * (0.6 + 0.5)  # room eroded by r, minus the grown table
    assert area == pytest.approx(expected, rel=0.1)
    assert g.is_free(np.array([[-1.5, -1.0]]))[0] and not g.is_free(np.array([[1.2, 0.5]]))[0]


def test_several_files_make_the_same_scene_as_their_folder(tmp_path):
    folder = parts_folder(tmp_path / "living")
    a = load_external(folder)
    b = load_external([folder / "walls.obj", folder / "floor.obj", folder / "table.obj"])
    assert np.array_equal(a.free.free, b.free.free) and np.allclose(a.source_to_world, b.source_to_world)


def test_vertex_coloured_ply_keeps_its_colours_and_gets_lights(tmp_path):
    room = vertex_coloured_room()
    room.export(tmp_path / "room.ply")
    ext = load_external(tmp_path / "room.ply")
    (geom,) = ext.mesh.geometry.values()
    assert geom.visual.kind == "vertex"
    assert np.array_equal(geom.visual.vertex_colors, room.visual.vertex_colors)
    assert len(ext.lights) >= 2  # 23 m^2 of floor: one light per ~12 m^2
    for lt in ext.lights:  # 0.3 m under the 2.5 m ceiling, scaled with its height squared
        assert lt.position_m[2] == pytest.approx(2.2, abs=0.06)
        assert lt.intensity == pytest.approx(4.0 * (2.5 / 2.6) ** 2, rel=0.05)
    none = load_external(tmp_path / "room.ply", light_intensity=0.0)
    assert none.lights == ()


def _glb_with_extension(src: bytes, ext: str) -> bytes:
    """The GLB with ``ext`` added to extensionsUsed/Required (re-padded JSON chunk)."""
    n = struct.unpack_from("<I", src, 12)[0]
    doc = json.loads(src[20 : 20 + n])
    doc["extensionsUsed"] = doc.get("extensionsUsed", []) + [ext]
    doc["extensionsRequired"] = [ext]
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = src[20 + n :]
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + rest
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def test_textures_that_cannot_be_decoded_are_refused_by_name(tmp_path):
    good = vertex_coloured_room().export(file_type="glb")
    bad = tmp_path / "habitat.glb"
    bad.write_bytes(_glb_with_extension(good, "KHR_texture_basisu"))
    with pytest.raises(SpecError, match=r"habitat\.glb.*KTX2/Basis"):
        load_external(bad)


def test_empty_missing_and_meshless_inputs(tmp_path):
    (tmp_path / "empty.obj").write_bytes(b"")
    with pytest.raises(SpecError, match=r"empty\.obj.*0 bytes"):
        mesh_files(tmp_path / "empty.obj")
    with pytest.raises(SpecError, match="no such file or folder"):
        mesh_files(tmp_path / "nope")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "readme.txt").write_text("x")
    with pytest.raises(SpecError, match="holds no mesh files"):
        mesh_files(tmp_path / "docs")
    with pytest.raises(SpecError, match="unsupported suffix"):
        mesh_files(tmp_path / "docs" / "readme.txt")


def test_spec_entries_are_files_folders_or_lists(tmp_path):
    parts_folder(tmp_path / "living")
    trimesh.creation.box().export(tmp_path / "a.ply")
    spec_file = tmp_path / "s.toml"
    spec_file.write_text('[scenes]\nfamily = "mesh"\ntrain = 2\ntest = 1\n'
                         'meshes = ["living", ["living/floor.obj", "living/walls.obj"], "a.ply"]\n')
    spec = load_spec(spec_file)
    assert spec.scenes.meshes[1] == ("living/floor.obj", "living/walls.obj")
    assert resolve_mesh(tmp_path, spec.scenes.meshes[1]) == (str(tmp_path / "living/floor.obj"),
                                                             str(tmp_path / "living/walls.obj"))
    spec_file.write_text('[scenes]\nfamily = "mesh"\ntrain = 0\ntest = 1\nmeshes = [["living/floor.obj", "x.obj"]]\n[queries]\ntrain = 0\n')
    with pytest.raises(ConfigError, match="scenes.meshes"):
        load_spec(spec_file)


@pytest.mark.gl
def test_render_takes_a_folder_and_finds_its_up_axis(tmp_path, capsys):
    from covpr_sim.cli import main
    from covpr_sim.imageio import read_rgb

    parts_folder(tmp_path / "living")
    out = tmp_path / "v.png"
    assert main(["render", str(tmp_path / "living"), "--pose", "1.0,-1.0,1.0,150", "--out", str(out),
                 "--width", "40", "--height", "30"]) == 0
    assert "up axis y" in capsys.readouterr().out
    rgb = read_rgb(out)
    assert rgb.shape == (30, 40, 3) and rgb[-5:].mean() > 40  # the textured floor, upright at the bottom
