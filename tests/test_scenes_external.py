"""External scans: a textured OBJ and GLBs written here, in both axis conventions; CLI error handling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from covpr_sim.cli import main
from scenes import SpecError, load_external


def _room(width=6.0, depth=4.0, height=2.5, t=0.1) -> trimesh.Trimesh:
    """A Z-up room (floor at z = 0.3) with walls and a table, textured with a checker image."""
    parts = [trimesh.creation.box([width, depth, 0.1], trimesh.transformations.translation_matrix([0, 0, 0.25]))]
    for sx in (-1, 1):
        parts.append(trimesh.creation.box([t, depth, height],
                                          trimesh.transformations.translation_matrix([sx * width / 2, 0, 0.3 + height / 2])))
    for sy in (-1, 1):
        parts.append(trimesh.creation.box([width, t, height],
                                          trimesh.transformations.translation_matrix([0, sy * depth / 2, 0.3 + height / 2])))
    parts.append(trimesh.creation.box([1.0, 0.6, 0.75], trimesh.transformations.translation_matrix([1.5, 0.5, 0.3 + 0.375])))
    room = trimesh.util.concatenate(parts)
    uv = (room.vertices[:, :2] - room.vertices[:, :2].min(0)) / 2.0
    check = (np.indices((32, 32)).sum(0) % 2 * 200 + 30).astype(np.uint8)
    img = Image.fromarray(np.stack([check] * 3, -1))
    room.visual = trimesh.visual.TextureVisuals(uv=uv, image=img)
    return room


def _check(ext, floor_z=0.3):
    assert ext.floor_z_m == pytest.approx(floor_z, abs=0.02)
    g = ext.free
    assert g.n_components() == 1
    area = g.free.sum() * g.resolution_m**2
    # interior (5.9 x 3.9) eroded by the 0.25 m radius, minus the table grown by the radius
    expected = (5.9 - 0.5) * (3.9 - 0.5) - (1.0 + 0.5) * (0.6 + 0.5)
    assert area == pytest.approx(expected, rel=0.12)
    assert g.is_free(np.array([[-1.5, -1.0]]))[0] and not g.is_free(np.array([[1.5, 0.5], [2.95, 0.0]])).any()


def test_textured_obj(tmp_path):
    path = tmp_path / "room.obj"
    _room().export(path)
    assert any(p.suffix == ".png" for p in tmp_path.iterdir())  # the texture was written next to it
    ext = load_external(path)
    _check(ext)
    assert any(g.visual.kind == "texture" for g in ext.mesh.geometry.values())


def test_glb_both_axis_conventions(tmp_path):
    room = _room()
    room.export(tmp_path / "z.glb")
    # the same room stored Y-up (glTF's convention): rotate Z-up -> Y-up, i.e. -90 deg about X
    y_up = room.copy()
    y_up.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    y_up.export(tmp_path / "y.glb")
    a = load_external(tmp_path / "z.glb", up_axis="z")
    b = load_external(tmp_path / "y.glb", up_axis="y")
    _check(a)
    _check(b)
    assert abs(int(a.free.free.sum()) - int(b.free.free.sum())) <= 0.02 * a.free.free.sum()


def test_unreadable_and_missing(tmp_path):
    bad = tmp_path / "broken.glb"
    bad.write_bytes(b"not a mesh at all")
    with pytest.raises(SpecError, match="broken.glb"):
        load_external(bad)
    with pytest.raises(SpecError, match="no such file"):
        load_external(tmp_path / "missing.obj")


def test_cli_errors_exit_2_one_line(tmp_path, capsys):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat garbage\n")
    cases = [
        ["scene", "--family", "office", "--seed", "1", "--out", str(tmp_path / "o1"), "--set", "aliasing=3"],
        ["scene", "--family", "office", "--out", str(tmp_path / "o2"), "--set", "nonsense=1"],
        ["scene", "--family", "castle", "--out", str(tmp_path / "o3")],
        ["scene", "--mesh", str(bad), "--out", str(tmp_path / "o4")],
    ]
    for argv in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o4").exists()


@pytest.mark.gl
def test_cli_writes_scene_folder(tmp_path, capsys):
    out = tmp_path / "apt"
    argv = ["scene", "--family", "apartment", "--seed", "3", "--out", str(out), "--set", "texture_size_px=64",
            "--views", "2"]
    assert main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["free_space.npz", "scene.glb", "scene.json", "topdown.png", "views.png"]
    assert main(argv) == 2  # non-empty folder
    assert "not empty" in capsys.readouterr().err
    mesh_out = tmp_path / "scan"
    _room().export(tmp_path / "room.glb")
    assert main(["scene", "--mesh", str(tmp_path / "room.glb"), "--out", str(mesh_out), "--views", "1"]) == 0
    assert (mesh_out / "free_space.npz").exists() and (mesh_out / "views.png").exists()
