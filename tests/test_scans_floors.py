"""Floors from walkability: a step and a ramp join levels, storeys are chosen by the documented rule (or
``storey``), implausible meshes exit 2 with a hint and no output, ``--up-axis auto`` finds a Y-up room."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scan_meshes import ball, box, parts_folder, stepped_hall, two_storey, walls, walls_only

from covpr_sim.cli import main
from scenes import SpecError, load_external
from scenes.walkable import ImplausibleFloor, analyse_walkable


def _tris(mesh: trimesh.Trimesh) -> np.ndarray:
    return mesh.vertices[mesh.faces]


def test_a_box_room_has_the_analytic_free_area():
    room = trimesh.util.concatenate([box([6.0, 4.0, 0.1], [0, 0, -0.05])] + walls(6.0, 4.0, 2.5))
    w = analyse_walkable(_tris(room), robot_radius_m=0.3)
    area = w.free.free.sum() * w.free.resolution_m**2
    assert area == pytest.approx((5.9 - 0.6) * (3.9 - 0.6), rel=0.03)
    assert w.floor_z_m == pytest.approx(0.0, abs=1e-6) and len(w.levels) == 1


def test_step_and_ramp_keep_three_levels_in_one_free_space(tmp_path):
    stepped_hall().export(tmp_path / "hall.ply")
    ext = load_external(tmp_path / "hall.ply")
    g = ext.free
    assert g.n_components() == 1
    assert g.is_free(np.array([[-3.0, 0.0], [1.5, 0.0], [6.5, 0.0]])).all()  # one point on every level
    zs = sorted(lv.z_m for lv in ext.walkable.levels)
    assert zs == pytest.approx([0.0, 0.15, 0.45], abs=0.02)
    rc = g.world_to_cell(np.array([[-3.0, 0.0], [1.5, 0.0], [6.5, 0.0], [4.0, 1.5]]))
    assert g.floor_z_m[rc[:, 0], rc[:, 1]] == pytest.approx([0.0, 0.15, 0.45, 0.30], abs=0.02)  # ramp midway


def test_a_step_above_max_step_splits_the_hall_and_reports_the_rest(tmp_path):
    stepped_hall().export(tmp_path / "hall.ply")
    ext = load_external(tmp_path / "hall.ply", max_step_m=0.1)
    assert not ext.free.is_free(np.array([[1.5, 0.0]]))[0]
    other = [d for d in ext.walkable.dropped if d.what == "storey"]
    assert len(other) == 1 and other[0].area_m2 > 25  # 0.15 m level + ramp + 0.45 m level, 39 m^2 of floor


def test_two_storeys_keep_the_lowest_and_report_the_other(tmp_path):
    two_storey().export(tmp_path / "house.ply")
    ext = load_external(tmp_path / "house.ply")
    w = ext.walkable
    assert len(w.storeys) == 2 and w.storey == 0 and w.floor_z_m == pytest.approx(0.0, abs=0.01)
    assert [d.z_m for d in w.dropped if d.what == "storey"] == pytest.approx([3.1], abs=0.01)
    assert "dropped storey at +3.10 m" in w.summary()
    up = load_external(tmp_path / "house.ply", storey=1)
    assert up.walkable.floor_z_m == pytest.approx(3.1, abs=0.01)
    assert up.source_to_world[2, 3] == pytest.approx(-3.1, abs=0.01)  # the world floor is the upper storey
    assert not up.free.is_free(np.array([[1.0, 1.0]]))[0]  # its table
    with pytest.raises(SpecError, match="storey: .*0: z = 0.00 m.*1: z = 3.10 m.*got 2"):
        load_external(tmp_path / "house.ply", storey=2)


def _floor_and_one_wall() -> trimesh.Trimesh:
    return trimesh.util.concatenate([box([10.0, 10.0, 0.1], [0, 0, -0.05]), box([10.0, 0.1, 3.0], [0, 5.0, 1.5])])


@pytest.mark.parametrize("what, mesh, needle", [
    ("ball", ball(), "above more than 90% of the geometry"),
    ("walls", walls_only(), "top of walls or a roof"),
    ("open", _floor_and_one_wall(), "no enclosing walls"),
])
def test_implausible_meshes_exit_2_with_a_hint_and_no_output(tmp_path, capsys, what, mesh, needle):
    mesh.export(tmp_path / f"{what}.ply")
    out = tmp_path / "out"
    assert main(["scene", "--mesh", str(tmp_path / f"{what}.ply"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and needle in err and "hint" in err, err
    assert not out.exists()


def test_zero_byte_file_exits_2_and_writes_nothing(tmp_path, capsys):
    (tmp_path / "broken.obj").write_bytes(b"")
    assert main(["scene", "--mesh", str(tmp_path / "broken.obj"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "broken.obj" in err and "0 bytes" in err and "hint" in err
    assert not (tmp_path / "out").exists()


def test_up_axis_auto_finds_a_y_up_room_and_says_what_it_tried(tmp_path):
    parts_folder(tmp_path / "living")  # written Y-up
    auto = load_external(tmp_path / "living")
    assert auto.up_axis == "y" and [a for a, _ in auto.tried] == ["z", "y"]  # OBJ: z is tried first
    forced = load_external(tmp_path / "living", up_axis="y")
    assert np.array_equal(auto.free.free, forced.free.free)
    with pytest.raises(ImplausibleFloor, match='hint: try up_axis="y"'):  # a ball is no interior either way
        ball().export(tmp_path / "ball.glb")
        load_external(tmp_path / "ball.glb", up_axis="z")
