"""The front door for scans (issue 33): a building is identified by its content, not its bytes (the leak
check refuses one building in two splits however it is spelled), ``covpr-sim render --pose`` takes poses in
the frame of datasets and the Simulator, the scene line's hints and counts say what exists, and
docs/speed.md writes no count that could go stale.

Meshes are built here (tests/scan_meshes.py); nothing is downloaded."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scan_meshes import box, two_level_hall, walls, write_obj

from covpr_sim.cli import main
from covpr_sim.config_loader import ConfigError
from covpr_sim.spec import load_spec
from scenes.frames import WORLD_TO_GLTF
from scenes.scan_identity import SAME_BUILDING_JACCARD, jaccard, same_building, scan_identity, upright_sketch

T = trimesh.transformations


def building_parts(width=9.0, depth=5.0, z0=0.0) -> dict[str, trimesh.Trimesh]:
    """A two-room hall with a table, Z up, as named parts (floor, walls, table), standing on z0."""
    floor = box([width, depth, 0.1], [0, 0, z0 - 0.05])
    wall = trimesh.util.concatenate(walls(width, depth, 2.8, z0=z0) + [box([0.1, depth * 0.6, 2.8],
                                                                         [0.7, -depth * 0.2, z0 + 1.4])])
    table = trimesh.util.concatenate([box([1.0, 0.6, 0.05], [-2.0, 1.0, z0 + 0.725])] + [
        box([0.05, 0.05, 0.7], [-2.0 + sx * 0.45, 1.0 + sy * 0.25, z0 + 0.35]) for sx in (-1, 1) for sy in (-1, 1)])
    return {"floor": floor, "walls": wall, "table": table}


def write_glb_y_up(path: Path, parts: dict[str, trimesh.Trimesh]) -> Path:
    """One GLB holding the parts as nodes, in glTF's Y-up convention (as exporters write it)."""
    scene = trimesh.Scene()
    for name, mesh in parts.items():
        scene.add_geometry(mesh, node_name=name, geom_name=name, transform=WORLD_TO_GLTF)
    path.write_bytes(scene.export(file_type="glb"))
    return path


def write_obj_folder(folder: Path, parts: dict[str, trimesh.Trimesh], shift=(0.0, 0.0, 0.0)) -> Path:
    """The same parts as a folder of Z-up OBJ files with MTLs (six-decimal text), optionally translated."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, mesh in parts.items():
        m = mesh.copy()
        m.apply_translation(shift)
        write_obj(folder / f"{name}.obj", m, name)
    return folder


def spec_file(root: Path, train: list, test: list, up_axis: str = "auto") -> Path:
    path = root / "spec.toml"
    meshes = json.dumps(train + test)
    path.write_text(f'[scenes]\nfamily = "mesh"\ntrain = {len(train)}\ntest = {len(test)}\nmeshes = {meshes}\n'
                    f'up_axis = "{up_axis}"\n[camera]\nwidth = 32\nheight = 32\n'
                    + ("" if train else "[queries]\ntrain = 0\n"))
    return path


# --- item 4: a building is identified by its content -------------------------------------------------------


def test_a_glb_and_its_folder_of_obj_parts_are_one_building_in_two_splits(tmp_path):
    parts = building_parts()
    write_glb_y_up(tmp_path / "hall.glb", parts)
    write_obj_folder(tmp_path / "hall_parts", parts)
    with pytest.raises(ConfigError) as e:
        load_spec(spec_file(tmp_path, ["hall.glb"], ["hall_parts"]))
    msg = str(e.value)
    assert "'hall.glb' (train)" in msg and "'hall_parts' (test)" in msg and "same building" in msg, msg
    assert "\n" not in msg


def test_the_same_files_in_one_split_and_different_buildings_across_splits_are_accepted(tmp_path):
    parts = building_parts()
    write_glb_y_up(tmp_path / "hall.glb", parts)
    write_obj_folder(tmp_path / "hall_parts", parts)
    write_obj_folder(tmp_path / "other", building_parts(width=7.0, depth=6.0))
    spec = load_spec(spec_file(tmp_path, ["hall.glb", "hall_parts"], ["other"]))  # one building twice in train
    assert spec.scenes.meshes == ("hall.glb", "hall_parts", "other")


def test_a_copy_with_a_comment_line_is_refused(tmp_path):
    parts = building_parts()
    write_obj_folder(tmp_path / "a", parts)
    copy = tmp_path / "b"
    copy.mkdir()
    for f in (tmp_path / "a").iterdir():
        text = f.read_text()
        (copy / f.name).write_text(("# re-saved by another tool\n" + text) if f.suffix == ".obj" else text)
    assert (copy / "walls.obj").read_bytes() != (tmp_path / "a" / "walls.obj").read_bytes()
    with pytest.raises(ConfigError, match=r"'a' \(train\) and 'b' \(test\) are the same building"):
        load_spec(spec_file(tmp_path, ["a"], ["b"]))


def test_a_translated_and_moved_copy_is_refused_with_exit_2_and_one_line(tmp_path, capsys):
    parts = building_parts()
    write_obj_folder(tmp_path / "scans" / "hall", parts)
    write_obj_folder(tmp_path / "elsewhere" / "deep" / "hall", parts, shift=(31.7, -12.3, 4.05))
    spec = spec_file(tmp_path, ["scans/hall"], ["elsewhere/deep/hall"], up_axis="z")
    assert main(["generate", str(spec), "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    assert "'scans/hall' (train)" in err and "'elsewhere/deep/hall' (test)" in err, err
    assert not (tmp_path / "ds").exists()  # refused before anything was written


def test_float32_against_decimal_text_shares_nearly_every_cell_and_other_buildings_none():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, size=(30_000, 3)).round(3)  # a decimal grid: the hard case for rounding
    pts[:2] = [[-20.0, -20.0, -20.0], [20.0, 20.0, 20.0]]  # the bounding box, kept by the overlapping set below
    a = upright_sketch(pts, "z")
    b = upright_sketch(pts.astype(np.float32).astype(np.float64) + [100.0, -50.0, 3.0], "z")
    assert jaccard(a, b) > 0.97
    other = upright_sketch(rng.uniform(-20, 20, size=(30_000, 3)), "z")
    assert jaccard(a, other) < 0.02
    # the estimate tracks the exact Jaccard of two overlapping sets
    half = upright_sketch(np.concatenate([pts[:20_000], rng.uniform(-20, 20, size=(10_000, 3))]), "z")
    assert jaccard(a, half) == pytest.approx(0.5, abs=0.06)


def test_identity_follows_the_up_axis_the_generator_may_use(tmp_path):
    parts = building_parts()
    write_glb_y_up(tmp_path / "hall.glb", parts)
    write_obj_folder(tmp_path / "hall_parts", parts)
    glb_auto, obj_auto = scan_identity(tmp_path / "hall.glb"), scan_identity(tmp_path / "hall_parts")
    assert same_building(glb_auto, obj_auto) >= 0.97
    # read with one axis for both files, the Y-up GLB and the Z-up OBJ are not the same upright building
    assert same_building(scan_identity(tmp_path / "hall.glb", "z"), scan_identity(tmp_path / "hall_parts", "z")) \
        < SAME_BUILDING_JACCARD


# --- item 5: one frame everywhere --------------------------------------------------------------------------

SHIFT_M = 15.15  # the source's floor height, as in the cathedral that showed the bug


@pytest.fixture(scope="module")
def raised_hall_ds(tmp_path_factory):
    """A two-level hall (main floor and a 1 m platform up a flight of stairs) whose file has its floor at
    z = 15.15 m, and a tiny dataset of it (the generator shifts that floor to z = 0)."""
    from covpr_sim.generate import generate

    d = tmp_path_factory.mktemp("raised")
    mesh = two_level_hall(top=1.0)
    mesh.apply_translation([0.0, 0.0, SHIFT_M])
    mesh.export(d / "hall.obj")
    spec = d / "s.toml"
    spec.write_text('[scenes]\nfamily = "mesh"\ntrain = 0\ntest = 1\nmeshes = ["hall.obj"]\n'
                    "[camera]\nwidth = 32\nheight = 24\nhfov_deg = 80.0\n[queries]\ntrain = 0\ntest = 2\n"
                    "distance_m = [0.6, 2.0]\n[database]\nspacing_m = 1.5\nheadings = 2\n")
    generate(load_spec(spec), d / "ds", mesh_base_dir=str(d), progress=False)
    return d


@pytest.mark.gl
@pytest.mark.e2e
def test_render_at_a_dataset_pose_gives_that_dataset_image(raised_hall_ds, tmp_path, capsys):
    import math

    from covpr_sim.imageio import read_rgb
    from covpr_sim.records import read_split

    d = raised_hall_ds
    ds = d / "ds"
    info = json.loads((ds / "scenes" / "test_000" / "scene.json").read_text())
    assert info["source_to_world"][2][3] == pytest.approx(-SHIFT_M, abs=1e-3)  # the shift the render must apply
    db, _ = read_split(ds, "test")
    high = [f for f in db if f.pose.z_m > 1.5]  # cameras on the platform (floor +1 m) and on the main floor
    low = [f for f in db if f.pose.z_m < 1.5]
    assert high and low
    for k, f in enumerate([low[0], high[0]]):
        p = f.pose
        pose = f"{p.x_m},{p.y_m},{p.z_m},{math.degrees(p.yaw_rad)},{math.degrees(p.pitch_rad)}"
        stored = read_rgb(ds / f.rgb).astype(np.int16)
        for extra in ([], ["--scene-json", str(ds / "scenes" / "test_000" / "scene.json")]):
            out = tmp_path / f"v{k}_{len(extra)}.png"
            assert main(["render", str(d / "hall.obj"), "--pose", pose, "--out", str(out), "--width", "32",
                         "--height", "24", "--hfov-deg", "80", *extra]) == 0
            line = capsys.readouterr().out
            assert ("floor shift -15.15 m" if not extra else "frame of --scene-json") in line, line
            diff = np.abs(read_rgb(out).astype(np.int16) - stored)
            assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 8, (f.frame_id, extra, diff.mean())


# --- item 7: hints name settings that exist; the scene line says what scene.json holds -----------------------


def test_the_moved_variant_hint_names_settings_a_spec_and_the_simulator_have(tmp_path):
    import dataclasses
    import inspect

    from scan_meshes import vertex_coloured_room

    from covpr_sim.scene_asset import build_scene_asset, moved_variant
    from covpr_sim.sim.simulator import Simulator
    from covpr_sim.spec import AppearanceSpec
    from scenes import SpecError

    vertex_coloured_room().export(tmp_path / "room.ply")  # walls and floor fused: nothing separable
    spec = load_spec(spec_file(tmp_path, [], ["room.ply"]))
    asset = build_scene_asset(spec, "test_000", 0, str(tmp_path))
    moving = dataclasses.replace(spec, appearance=dataclasses.replace(spec.appearance, move_prob=1.0))
    with pytest.raises(SpecError) as e:
        moved_variant(asset, moving)  # what the generator and Simulator.set_appearance(moved=True) call
    msg = str(e.value)
    fields = {f.name for f in dataclasses.fields(AppearanceSpec)}
    named = re.findall(r"appearance\.(\w+)", msg)
    assert named and set(named) <= fields, msg
    assert re.search(r"(?<![.\w])move_(prob|shift_m)\b", msg) is None, msg  # no bare key that exists nowhere
    assert "set_appearance(moved=False)" in msg
    assert "moved" in inspect.signature(Simulator.set_appearance).parameters


def test_the_scene_line_counts_what_scene_json_lists(tmp_path, capsys):
    storeys, h = 6, 3.0  # a tower: five other storeys, table tops (small regions), a roof
    parts = []
    for k in range(storeys + 1):
        parts.append(box([8.0, 6.0, 0.1], [0, 0, k * h - 0.05]))
    parts += walls(8.0, 6.0, storeys * h)
    parts += [box([1.2, 0.8, 0.75], [1.0 + 0.4 * k, 1.0, k * h + 0.375]) for k in range(storeys)]
    trimesh.util.concatenate(parts).export(tmp_path / "tower.ply")
    assert main(["scene", "--mesh", str(tmp_path / "tower.ply"), "--up-axis", "z", "--views", "0",
                 "--out", str(tmp_path / "out")]) == 0
    line = capsys.readouterr().out
    dropped = json.loads((tmp_path / "out" / "scene.json").read_text())["dropped"]
    m = re.search(r"dropped (\d+) regions \(([\d.]+) m\^2\) as (\d+) entries of scene\.json's dropped", line)
    assert m, line
    assert int(m[1]) == sum(d["count"] for d in dropped)
    assert float(m[2]) == pytest.approx(sum(d["area_m2"] for d in dropped), abs=0.06)
    assert int(m[3]) == len(dropped) > 4


def test_docs_speed_states_no_count_of_tests_or_stages_that_could_go_stale():
    """docs/speed.md gives times with their machine; counts of tests and stages change with every checkout,
    so the page says how to count them (pytest --collect-only, a bench run's stage stamps) instead."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "speed.md").read_text(encoding="utf-8")
    stale = re.findall(r"\b\d[\d,]*\s+(?:tests|stages?|evaluations|trainings)\b|\b\d+ of them training\b", text)
    assert not stale, stale
    assert "pytest --collect-only" in text
