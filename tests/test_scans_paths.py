"""Scan paths in a dataset (issue 25, item 7): ``scenes.meshes`` given as absolute paths are recorded
relative to the spec's folder, so the manifest holds no machine path above the folders the spec and the
scans share (scene.json's ``sources`` already were); a spec with relative paths keeps its sha256 (and so
every byte of its datasets)."""

from __future__ import annotations

from pathlib import Path

from scan_meshes import two_level_hall

from covpr_sim.spec import load_spec, relative_meshes

SPEC = """name = "paths"
[scenes]
family = "mesh"
train = 1
test = 2
meshes = [{meshes}]
[camera]
width = 32
height = 32
[queries]
train = 2
test = 2
"""


def _write(folder: Path, meshes: list[str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "spec.toml"
    p.write_text(SPEC.format(meshes=", ".join(f'"{m}"' if isinstance(m, str) else "[" + ", ".join(f'"{x}"' for x in m)
                                              + "]" for m in meshes)))
    return p


def test_absolute_mesh_paths_are_recorded_relative_to_the_spec(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for k, w in enumerate((10.0, 11.0, 12.0)):
        two_level_hall(width=w).export(scans / f"hall_{k}.obj")
    rel = load_spec(_write(tmp_path, ["scans/hall_0.obj", "scans/hall_1.obj", ["scans/hall_2.obj"]]))
    absolute = load_spec(_write(tmp_path / "abs", [str(scans / "hall_0.obj"), str(scans / "hall_1.obj"),
                                                    [str(scans / "hall_2.obj")]]))
    assert absolute.scenes.meshes == ("../scans/hall_0.obj", "../scans/hall_1.obj", ("../scans/hall_2.obj",))
    assert str(tmp_path) not in repr(absolute.to_data())  # no machine path in what the manifest records
    beside = load_spec(_write(tmp_path, [str(scans / "hall_0.obj"), str(scans / "hall_1.obj"),
                                         [str(scans / "hall_2.obj")]]))  # absolute, in the relative spec's folder
    assert beside.sha256() == rel.sha256()  # the same dataset as the relative spec, byte for byte
    # relative paths stay exactly as written: the spec's sha256, and with it every dataset byte, is unchanged
    assert rel.scenes.meshes == ("scans/hall_0.obj", "scans/hall_1.obj", ("scans/hall_2.obj",))
    assert relative_meshes(("a.glb", ("b/c.obj",)), "/anywhere") == ("a.glb", ("b/c.obj",))

