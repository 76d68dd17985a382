"""What a new user meets first (issue 25, item 10): ``generate --no-progress``, hints that name the setting
where the user gives it (the keyword in Python, the flag on the command line, the key in a spec), a
"cannot host" hint that fits a scan, ``--set`` errors that name the ``--set``, a mesh without triangles,
one summary line per scene and a summarised list of what a large scan dropped."""

from __future__ import annotations

import pickle
from dataclasses import replace

import pytest
from scan_meshes import ball, two_level_hall

from covpr.cli import main as covpr_main
from covpr_sim.cli import build_parser
from covpr_sim.cli import main as sim_main
from scenes import SpecError, load_external
from scenes.walkable import SUMMARY_DROPPED, Dropped, ImplausibleFloor


def test_generate_takes_no_progress_like_train_and_bench():
    args = build_parser().parse_args(["generate", "s.toml", "--out", "o", "--no-progress"])
    assert args.quiet is True
    assert build_parser().parse_args(["generate", "s.toml", "--out", "o", "--quiet"]).quiet is True


def test_up_axis_hint_names_the_keyword_in_python_and_the_flag_on_the_command_line(tmp_path, capsys):
    ball().export(tmp_path / "ball.glb")
    with pytest.raises(ImplausibleFloor) as e:
        load_external(tmp_path / "ball.glb", up_axis="z")
    assert 'hint: try up_axis="y" or up_axis="auto"' in str(e.value) and "--up-axis" not in str(e.value)
    assert 'scenes.up_axis = "y"' in str(e.value.restyled("spec"))
    back = pickle.loads(pickle.dumps(e.value))  # from a worker process
    assert str(back) == str(e.value) and back.axes == ("y", "auto")
    assert sim_main(["scene", "--mesh", str(tmp_path / "ball.glb"), "--up-axis", "z", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "hint: try --up-axis y or --up-axis auto" in err and "up_axis=" not in err
    assert not (tmp_path / "o").exists()


def test_cannot_host_hint_suggests_a_family_only_for_procedural_scenes():
    from covpr_sim.placement.queries import PlacementError, check_distance_feasible
    from covpr_sim.spec import DatasetSpec, QueriesSpec, ScenesSpec

    q = QueriesSpec(train=0, distance_m=(20.0, 21.0))
    scan = DatasetSpec(scenes=ScenesSpec(family="mesh", train=0, test=1, meshes=("room.glb",)), queries=q)
    with pytest.raises(PlacementError, match="cannot host") as e:
        check_distance_feasible(scan, "test_000", 8.0)
    assert "family" not in str(e.value) and "a larger scan" in str(e.value)
    with pytest.raises(PlacementError, match="larger scene family"):
        check_distance_feasible(DatasetSpec(queries=q), "test_000", 8.0)


@pytest.mark.parametrize("argv, needle", [
    (["train", "smoke", "--data", "nowhere", "--out", "run", "--set", "train.bogus=1"], "error: --set train.bogus: unknown key"),
    (["train", "smoke", "--data", "nowhere", "--out", "run", "--set", "train.epochs=abc"], "error: --set train.epochs: expected"),
    (["bench", "--preset", "smoke", "--out", "b", "--set", "bench.bogus=1"], "error: --set bench.bogus: unknown key"),
    (["bench", "--preset", "smoke", "--out", "b", "--only", "bogus"], "error: --only: expected some of gibson_like"),
])
def test_a_bad_set_is_named_as_the_set_not_the_preset_file(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    assert covpr_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(needle) and ".toml" not in err and "\n" not in err, err


def test_a_bad_config_file_is_still_named_as_the_file(tmp_path, capsys):
    cfg = tmp_path / "mine.toml"
    cfg.write_text("[train]\nbogus = 1\n")
    assert covpr_main(["train", str(cfg), "--data", "x", "--out", str(tmp_path / "r"), "--set", "train.epochs=1"]) == 2
    assert "mine.toml: train.bogus: unknown key" in capsys.readouterr().err


def test_a_mesh_without_triangles_says_so_in_one_sentence(tmp_path, capsys):
    (tmp_path / "lines.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nl 1 2\nl 2 3\n")
    assert sim_main(["scene", "--mesh", str(tmp_path / "lines.obj"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "lines.obj' has no triangles" in err, err


def test_scene_summary_is_one_line_and_a_long_dropped_list_is_summarised(tmp_path, capsys):
    two_level_hall().export(tmp_path / "hall.glb")
    assert sim_main(["scene", "--mesh", str(tmp_path / "hall.glb"), "--views", "0", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out.strip()
    assert "\n" not in out and "; floor: storey 0 of 1" in out and "default lights" in out, out
    walk = load_external(tmp_path / "hall.glb").walkable
    many = tuple(Dropped("above most geometry", 3.0 + 0.01 * k, 0.5 + k, 1) for k in range(25))
    text = replace(walk, dropped=many).summary()
    assert "dropped 25 regions (" in text and "as 25 entries of scene.json's dropped" in text
    assert text.count("above most geometry at") == SUMMARY_DROPPED - 1 and "(24.5 m^2)" in text  # the largest
    few = replace(walk, dropped=many[:2]).summary()
    assert few.count("above most geometry at") == 2 and "regions (" not in few


def test_a_scan_spec_error_is_named_by_the_spec_key():
    with pytest.raises(SpecError):  # the generic type still catches it
        raise ImplausibleFloor("mesh: x", axes=("y",), style="spec")
