"""Regression tests for reliability round 3: silent wrong data (readers run validate's cheap checks;
``validate --rerender N``), one-line errors instead of tracebacks, checks made early, and the minor items.
Kill points and failures are injected at the exact call (monkeypatching), never by timing. Tests that need GL
or a real generation are marked ``gl`` / ``e2e``; the rest run on synthetic data in well under a second."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO
from synthetic_data import write_synthetic_dataset

from covpr.cli import main as covpr_main
from covpr_sim.cli import main as sim_main
from covpr_sim.records import MANIFEST_FILE, RecordError, read_split

TINY_SPEC = os.path.join(REPO, "datasets", "tiny.toml")
SMALL = ["--set", "camera.width=32", "--set", "camera.height=32", "--set", "queries.train=2", "--set",
         "queries.test=3", "--set", "database.spacing_m=2.5", "--set", "database.headings=2", "--quiet"]
TINY_TRAIN = ["--set", "train.epochs=1", "--set", "train.kmeans_images=12", "--set", "train.kmeans_features_per_image=8",
              "--set", "train.max_queries_per_epoch=8", "--set", "data.val_fraction=0", "--set", "data.image_size=32",
              "--set", "train.margin=0.5", "--set", "train.num_threads=1", "--no-progress"]


def one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip().split("\r")[-1].strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def edit_record(root: Path, rel: str, line: int, edit) -> None:
    """Apply ``edit`` to the JSON record on ``line`` of ``rel`` and update the manifest's sha256 to match: the
    edit a checksum cannot catch."""
    p = root / rel
    lines = p.read_text().splitlines(keepends=True)
    d = json.loads(lines[line])
    edit(d)
    lines[line] = json.dumps(d, sort_keys=True, separators=(",", ":")) + "\n"
    p.write_text("".join(lines))
    m = json.loads((root / MANIFEST_FILE).read_text())
    m["files"][rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    (root / MANIFEST_FILE).write_text(json.dumps(m, sort_keys=True, separators=(",", ":")))


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=2, queries_per_scene=6)


@pytest.fixture
def bad(syn, tmp_path):
    out = tmp_path / "bad"
    shutil.copytree(syn, out)
    return out


# --- 4. readers run validate's cheap checks ---------------------------------------------------------------


def test_reader_refuses_a_database_folder_symlinked_outside(bad, tmp_path, capsys):
    from covpr.data.reader import open_split

    copy = tmp_path / "copy"
    shutil.copytree(bad / "train/database", copy)
    shutil.rmtree(bad / "train/database")
    (bad / "train/database").symlink_to(copy, target_is_directory=True)
    with pytest.raises(RecordError, match="symbolic link"):
        open_split(bad, "train")
    assert covpr_main(["train", "smoke", "--data", str(bad), "--out", str(tmp_path / "t"), *TINY_TRAIN]) == 2
    one_line_error(capsys, "train/database", "symbolic link")
    assert not (tmp_path / "t").exists()
    open_split(bad, "test")  # the other split is untouched


def test_reader_refuses_a_record_file_symlinked(bad, tmp_path):
    from covpr.data.reader import open_split

    q = bad / "test/queries.jsonl"
    shutil.move(q, tmp_path / "q.jsonl")
    q.symlink_to(tmp_path / "q.jsonl")
    with pytest.raises(RecordError, match="symbolic link"):
        open_split(bad, "test")


def test_reader_refuses_a_database_pose_edit_with_the_sha_updated(bad):
    from covpr.data.reader import open_split

    edit_record(bad, "train/database.jsonl", 0, lambda d: d["pose"].update(x_m=40.0))
    with pytest.raises(RecordError, match="pose outside free space") as e:
        open_split(bad, "train")
    assert "run covpr-sim validate" in str(e.value)


def test_reader_refuses_a_collaborator_moved_with_the_sha_updated(bad, tmp_path, capsys):
    from covpr.data.reader import open_split

    def move(d):
        d["agents"][1]["pose"]["x_m"] = round(d["agents"][1]["pose"]["x_m"] + 0.3, 6) % 3.5

    edit_record(bad, "test/queries.jsonl", 0, move)
    with pytest.raises(RecordError, match="distance_m"):
        open_split(bad, "test")


def test_reader_refuses_an_edited_free_space_grid(bad):
    from covpr.data.reader import open_split

    npz = next(bad.glob("scenes/train_00/free_space.npz"))
    npz.write_bytes(npz.read_bytes() + b"\0")
    with pytest.raises(RecordError, match="free_space.npz: sha256"):
        open_split(bad, "train")


def test_reader_names_a_missing_image(bad):
    from covpr.data.reader import open_split

    victim = sorted((bad / "train/database").rglob("*.png"))[0]
    victim.unlink()
    with pytest.raises(RecordError, match=f"{victim.name}: missing"):
        open_split(bad, "train")


def test_intact_datasets_still_read(syn):
    db, qs = read_split(syn, "train")
    assert db and qs


def test_validate_and_readers_share_one_set_of_checks(syn):
    """validate reports what split_problems finds, readers raise its first problem: one copy of the checks."""
    from covpr_sim import records, validate

    assert validate.split_problems is records.split_problems
    assert validate.CAMERA_Z_TOLERANCE_M == records.CAMERA_Z_TOLERANCE_M


# --- 4. validate --rerender N (GL, a real tiny dataset) ----------------------------------------------------


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "ds"
    assert sim_main(["generate", TINY_SPEC, "--out", str(out), *SMALL]) == 0
    return out


@pytest.mark.gl
@pytest.mark.e2e
def test_rerender_catches_a_yaw_edit_that_passes_every_other_check(ds, tmp_path, capsys):
    assert sim_main(["validate", str(ds), "--rerender", "1000"]) == 0
    assert "re-rendered image(s) match" in capsys.readouterr().out
    sim = tmp_path / "sim"
    shutil.copytree(ds, sim)

    def turn(d):
        pose = d["agents"][0]["pose"] if "agents" in d else d["pose"]
        pose["yaw_rad"] = pose["yaw_rad"] + 0.3

    edit_record(sim, "test/database.jsonl", 0, turn)
    edit_record(sim, "test/queries.jsonl", 0, turn)
    assert sim_main(["validate", str(sim)]) == 0  # checksums and geometry are consistent
    capsys.readouterr()
    read_split(sim, "test")  # so readers cannot see it either
    assert sim_main(["validate", str(sim), "--rerender", "1000"]) == 1
    err = capsys.readouterr().err
    assert "test_000_d00000.png: differs from its re-rendering" in err
    assert "q00000/a0.png: pose.yaw_rad" in err and "2 problem(s)" in err


@pytest.mark.gl
@pytest.mark.e2e
def test_rerender_catches_an_image_swapped_for_another_valid_one(ds, tmp_path, capsys):
    sim = tmp_path / "sim"
    shutil.copytree(ds, sim)
    a, b = sorted(p for p in (sim / "train/database").rglob("*.png") if not p.name.endswith(".depth.png"))[:2]
    shutil.copy(b, a)
    m = json.loads((sim / MANIFEST_FILE).read_text())
    m["files"][a.relative_to(sim).as_posix()] = m["files"][b.relative_to(sim).as_posix()]
    (sim / MANIFEST_FILE).write_text(json.dumps(m, sort_keys=True, separators=(",", ":")))
    assert sim_main(["validate", str(sim)]) == 0
    assert sim_main(["validate", str(sim), "--rerender", "1000"]) == 1
    assert a.name in capsys.readouterr().err


@pytest.mark.gl
@pytest.mark.e2e
def test_preview_and_export_refuse_a_pose_edit_validate_catches(ds, tmp_path, capsys):
    sim = tmp_path / "sim"
    shutil.copytree(ds, sim)
    edit_record(sim, "test/database.jsonl", 0, lambda d: d["pose"].update(z_m=d["pose"]["z_m"] + 0.5))
    assert sim_main(["validate", str(sim), "--no-images"]) == 1
    capsys.readouterr()
    assert sim_main(["preview", str(sim), "--out", str(tmp_path / "p.png")]) == 2
    one_line_error(capsys, "camera.height_m")
    assert sim_main(["export", str(sim), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "camera.height_m")
    assert not (tmp_path / "p.png").exists() and not (tmp_path / "x").exists()


def test_rerender_count_is_bounded(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        sim_main(["validate", str(tmp_path), "--rerender", "-1"])
    assert e.value.code == 2
    assert capsys.readouterr().err.startswith("error:")


# --- 5. one line instead of a traceback: scans ----------------------------------------------------------


def _room_ply(path: Path, edit=None, scale: float = 1.0) -> Path:
    import trimesh
    from scan_meshes import vertex_coloured_room

    m = vertex_coloured_room()
    v = m.vertices.copy() * scale
    if edit is not None:
        edit(v)
    trimesh.Trimesh(v, m.faces, vertex_colors=m.visual.vertex_colors, process=False).export(path)
    return path


@pytest.mark.parametrize("edit,needle", [
    (lambda v: v.__setitem__((3, 0), float("nan")), "NaN or infinite"),
    (lambda v: v.__setitem__((5, 2), float("inf")), "NaN or infinite"),
])
def test_a_scan_with_non_finite_vertices_is_one_line(tmp_path, capsys, edit, needle):
    import scenes
    from covpr_sim import Simulator
    from covpr_sim.records import CameraIntrinsics
    from scenes.walkable import analyse_walkable

    scan = _room_ply(tmp_path / "room.ply", edit)
    assert sim_main(["scene", "--mesh", str(scan), "--out", str(tmp_path / "s"), "--views", "0"]) == 2
    one_line_error(capsys, "room.ply", needle, "finite number of metres")
    assert not (tmp_path / "s").exists()
    with pytest.raises(scenes.SpecError, match=needle):
        scenes.load_external(scan)
    with pytest.raises(scenes.SpecError, match=needle):  # before any GL context is made
        Simulator(str(scan), camera=CameraIntrinsics(16, 16, 90.0))
    with pytest.raises(scenes.SpecError, match=needle):
        analyse_walkable(np.array([[[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]], float))


@pytest.mark.parametrize("scale", [1e6, 1e30])
def test_a_scan_scaled_far_beyond_a_building_is_refused_with_the_limit(tmp_path, capsys, scale):
    import scenes
    from scenes.walkable import MAX_EXTENT_M, MAX_GRID_CELLS, analyse_walkable

    scan = _room_ply(tmp_path / "room.ply", scale=scale)
    assert sim_main(["scene", "--mesh", str(scan), "--out", str(tmp_path / "s"), "--views", "0"]) == 2
    one_line_error(capsys, "room.ply", f"at most {MAX_EXTENT_M:g} m along each axis", "millimetres")
    with pytest.raises(scenes.SpecError, match="at most 500 m"):
        analyse_walkable(np.array([[[0, 0, 0], [scale, 0, 0], [0, 1, 0]]], float))
    # inside the extent cap, a resolution that would make a huge grid is refused by the cell cap
    with pytest.raises(scenes.SpecError, match=f"{MAX_GRID_CELLS:,} cells"):
        analyse_walkable(np.array([[[0, 0, 0], [400, 0, 0], [0, 400, 0]]], float), resolution_m=0.01)


def test_a_spec_listing_a_scaled_scan_fails_at_generation_as_one_line(tmp_path, capsys):
    _room_ply(tmp_path / "big.ply", scale=1e6)
    _room_ply(tmp_path / "room.ply")
    spec = tmp_path / "spec.toml"
    spec.write_text(Path(TINY_SPEC).read_text().replace('family = "apartment"',
                                                        'family = "mesh"\nmeshes = ["big.ply", "room.ply"]'))
    assert sim_main(["generate", str(spec), "--out", str(tmp_path / "g"), *SMALL]) == 2
    one_line_error(capsys, "big.ply", "at most 500 m")
    assert not (tmp_path / "g").exists()


# --- 5. one line instead of a traceback: nesting and sizes -----------------------------------------------


DEEP = "a = " + "[" * 5000 + "]" * 5000 + "\n"
DEEP_TABLES = "a = " + "{b = " * 3000 + "1" + "}" * 3000 + "\n"


@pytest.mark.parametrize("text", [DEEP, DEEP_TABLES, "a = " + "[" * 40 + "]" * 40 + "\n"])
def test_deeply_nested_spec_config_and_preset_are_one_line(tmp_path, capsys, text):
    from covpr_sim.config_loader import MAX_NESTING

    f = tmp_path / "deep.toml"
    f.write_text(text)
    assert sim_main(["generate", str(f), "--out", str(tmp_path / "g")]) == 2
    one_line_error(capsys, "deep.toml", f"deeper than {MAX_NESTING} levels")
    assert covpr_main(["train", str(f), "--data", str(tmp_path), "--out", str(tmp_path / "t")]) == 2
    one_line_error(capsys, "deep.toml", "deeper than")
    assert covpr_main(["bench", "--preset", str(f), "--out", str(tmp_path / "b")]) == 2
    err = one_line_error(capsys, "deep.toml", "deeper than")
    assert err.count(str(f)) == 1  # named once, not "PATH: PATH: ..."
    assert not any((tmp_path / d).exists() for d in ("g", "t", "b"))


def test_a_deep_or_huge_set_value_is_one_line_naming_set(tmp_path, capsys):
    deep = "[" * 3000 + "]" * 3000
    assert sim_main(["generate", TINY_SPEC, "--out", str(tmp_path / "g"), "--set", f"camera.width={deep}"]) == 2
    one_line_error(capsys, "--set camera.width", "deeper than")
    assert covpr_main(["train", "smoke", "--data", str(tmp_path), "--out", str(tmp_path / "t"),
                       "--set", "train.epochs=" + "[" * 50 + "]" * 50]) == 2
    one_line_error(capsys, "--set train.epochs", "deeper than")
    assert sim_main(["generate", TINY_SPEC, "--out", str(tmp_path / "g"), "--set", "name=" + "x" * 20_000]) == 2
    one_line_error(capsys, "--set name", "at most 10000 characters")
    assert not (tmp_path / "g").exists()


def test_a_deeply_nested_manifest_or_record_line_is_one_problem(bad, capsys):
    m = json.loads((bad / MANIFEST_FILE).read_text())
    m["spec"]["deep"] = json.loads("[" * 900 + "]" * 900)
    (bad / MANIFEST_FILE).write_text(json.dumps(m))
    with pytest.raises(RecordError, match="nest deeper"):
        read_split(bad, "train")
    (bad / MANIFEST_FILE).write_text('{"spec": ' + "[" * 100_000 + "]" * 100_000 + "}")
    assert sim_main(["validate", str(bad)]) == 1
    assert "unreadable manifest" in capsys.readouterr().err
    from covpr_sim.records import QueryGroup, iter_jsonl

    (bad / "deep.jsonl").write_text("[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(RecordError, match="deep.jsonl:1: nested too deeply"):
        list(iter_jsonl(bad / "deep.jsonl", QueryGroup))


def test_a_pca_dimension_of_thousands_of_digits_is_one_line(tmp_path, capsys):
    code = "pca" + "9" * 5000
    assert covpr_main(["eval", "--checkpoint", str(tmp_path / "x.pt"), "--data", str(tmp_path), "--out",
                       str(tmp_path / "e"), "--share", code]) == 2
    one_line_error(capsys, "--share", "PCA dimension must be an integer in 1..9999999")
    assert covpr_main(["bench", "--preset", "smoke", "--out", str(tmp_path / "b"), "--set", f"bench.share={code}"]) == 2
    one_line_error(capsys, "bench.share", "PCA dimension")
    assert not (tmp_path / "e").exists() and not (tmp_path / "b").exists()


# --- 5. one line: bench merge / rebuild of crafted study.json ----------------------------------------------


def _study_pair(tmp_path):
    from synthetic_study import write_study

    a, b = write_study(tmp_path / "a", seeds=(0,)), write_study(tmp_path / "b", seeds=(1,))
    for r in (a, b):  # a quick bootstrap: these tests are about what is refused
        m = json.loads((r / "study.json").read_text())
        m["preset_resolved"]["bench"]["bootstrap"] = 100
        (r / "study.json").write_text(json.dumps(m))
    return a, b


STUDY_DAMAGE = [
    (lambda m: m.update(preset_resolved={}), "preset_resolved.bench"),
    (lambda m: m["preset_resolved"].update(bench=3), "preset_resolved.bench"),
    (lambda m: m["preset_resolved"]["bench"].update(bootstrap="x"), "bench.bootstrap: expected an integer"),
    (lambda m: m["preset_resolved"]["bench"].update(share=[5]), "bench.share[0]"),
    (lambda m: m["preset_resolved"].update(endpoints=[{"name": 1}]), "endpoints[0].name"),
    (lambda m: m.update(ks=["a"]), "ks must be"),
    (lambda m: m.update(ks=[]), "ks must be"),
    (lambda m: m.update(methods=[3]), "methods must be"),
    (lambda m: m.update(stages={"train": "x"}), "stage 'train'"),
    (lambda m: m.update(regime=5), "regime must be a table"),
    (lambda m: m.update(training_schedule={"a": [1]}), "training_schedule.single_epochs"),
    (lambda m: m.update(descriptor_dim="x"), "descriptor_dim"),
    (lambda m: next(iter(m["datasets"].values())).update(test="yes"), "test true or false"),
]


@pytest.fixture(scope="module")
def merged(tmp_path_factory):
    from covpr.study.merge import merge_runs

    root = tmp_path_factory.mktemp("merged")
    a, b = _study_pair(root)
    merge_runs([a, b], root / "m")
    return a, b, root / "m"


@pytest.mark.parametrize("damage,needle", STUDY_DAMAGE)
def test_merge_and_rebuild_of_a_crafted_study_json_are_one_line(merged, tmp_path, capsys, damage, needle):
    a, b, m = merged
    b, m = shutil.copytree(b, tmp_path / "b"), shutil.copytree(m, tmp_path / "m")
    for target in (b / "study.json", m / "runs" / "study_0.json"):
        meta = json.loads(target.read_text())
        damage(meta)
        target.write_text(json.dumps(meta))
    # the damaged run first: the merge reads most fields from it
    assert covpr_main(["bench", "merge", str(b), str(a), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "study.json", needle)
    assert not (tmp_path / "x").exists()
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    one_line_error(capsys, "study_0.json", needle)


def test_a_merge_refused_while_writing_leaves_nothing(merged, tmp_path, capsys, monkeypatch):
    from covpr.study import merge

    a, b, _ = merged

    def fail(out, metas):  # the report stage refuses what it was given, after the files were copied
        assert (out / "per_query").is_dir()
        raise UsageError("refused late")

    from covpr.errors import UsageError

    monkeypatch.setattr(merge, "finish_report", fail)
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "refused late")
    assert not (tmp_path / "x").exists()
    (tmp_path / "y").mkdir()
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "y")]) == 2
    assert list((tmp_path / "y").iterdir()) == []  # so the rerun needs no --force


# --- 5./6. training: torn log, bad mining state, world size, non-finite weights, kills ----------------------


@pytest.fixture(scope="module")
def trained(syn, tmp_path_factory):
    run = tmp_path_factory.mktemp("trained") / "run"
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN]) == 0
    return run


@pytest.fixture
def run_copy(trained, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(trained, out)
    return out


def _resume(syn, run, epochs=2):
    return covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN, "--set",
                       f"train.epochs={epochs}", "--resume"])


def _log(run):
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("torn", ['{"epoch": 2, "event": "st', '{"epoch": 1, "ev\n', "\x00\x00\x00"])
def test_resume_drops_a_torn_last_log_line(syn, run_copy, torn):
    with open(run_copy / "log.jsonl", "a") as f:
        f.write(torn)
    assert _resume(syn, run_copy) == 0
    log = _log(run_copy)  # every line parses
    assert [r["event"] for r in log].count("epoch") == 2 and log[-1]["event"] == "stop"
    assert [r for r in log if r["event"] == "resume"] == [{"epoch": 1, "event": "resume", "world_size": 1}]


def test_resume_refuses_a_damaged_log_line_in_the_middle(syn, run_copy, capsys):
    lines = (run_copy / "log.jsonl").read_text().splitlines(keepends=True)
    lines.insert(1, "not json\n")
    (run_copy / "log.jsonl").write_text("".join(lines))
    assert _resume(syn, run_copy) == 2
    one_line_error(capsys, "log.jsonl: line 2 is not a JSON object")


def test_resume_refuses_mining_indices_out_of_range(syn, run_copy, capsys):
    import torch

    p = run_copy / "checkpoints/last.pt"
    d = torch.load(p, weights_only=True)
    d["train_state"]["hardest"][:] = 10**6  # the right shape, indices no database has
    torch.save(d, p)
    assert _resume(syn, run_copy) == 2
    one_line_error(capsys, "last.pt", "train_state.hardest", "outside -1..")


def test_resume_with_another_world_size_is_recorded_in_the_log(syn, run_copy):
    lines = (run_copy / "log.jsonl").read_text().splitlines(keepends=True)
    # what the first lines of a 2-rank run look like (start, then its distributed event)
    lines.insert(1, json.dumps({"epoch": 0, "event": "distributed", "world_size": 2, "backend": "gloo"}) + "\n")
    (run_copy / "log.jsonl").write_text("".join(lines))
    assert _resume(syn, run_copy) == 0
    resume = [r for r in _log(run_copy) if r["event"] == "resume"]
    assert resume == [{"epoch": 1, "event": "resume", "world_size": 1, "previous_world_size": 2}]


def test_a_checkpoint_with_non_finite_weights_is_refused_for_eval(syn, trained, tmp_path, capsys):
    import torch

    d = torch.load(trained / "checkpoints/best.pt", weights_only=True)
    name = next(k for k, v in d["model"].items() if v.is_floating_point())
    d["model"][name] = torch.full_like(d["model"][name], float("nan"))
    torch.save(d, tmp_path / "nan.pt")
    assert covpr_main(["eval", "--checkpoint", str(tmp_path / "nan.pt"), "--data", str(syn), "--out",
                       str(tmp_path / "e"), "--methods", "single"]) == 2
    one_line_error(capsys, "nan.pt", name, "NaN or infinite")
    assert not (tmp_path / "e").exists()


KILL_AT = """
import os, sys
real = os.replace
def replace(src, dst, *a, **k):  # the kill at the exact call: last.pt's rename after epoch 1's other writes
    if os.path.basename(os.fspath(dst)) == sys.argv[1]:
        os._exit(137)  # like SIGKILL: no cleanup, no finally
    return real(src, dst, *a, **k)
os.replace = replace
from covpr.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.e2e
def test_a_kill_during_epoch_ones_checkpoint_writes_leaves_a_folder_the_rerun_takes(syn, tmp_path, capsys):
    import subprocess
    import sys

    run = tmp_path / "run"
    args = ["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN]
    p = subprocess.run([sys.executable, "-c", KILL_AT, "last.pt", *args], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 137, p.stderr[-2000:]
    ck = run / "checkpoints"
    assert (ck / "last.pt.tmp").is_file() and (ck / "epoch_001.pt").is_file() and not (ck / "last.pt").exists()
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN, "--resume"]) == 2
    one_line_error(capsys, "--resume", "rerun without --resume")
    assert covpr_main(args) == 0  # no --force: nothing of the killed run was resumable, so it starts over
    assert (ck / "last.pt").is_file() and not (ck / "last.pt.tmp").exists()
    assert [r["event"] for r in _log(run)].count("start") == 1


def test_a_folder_with_more_than_a_killed_first_epoch_still_needs_force(syn, trained, tmp_path, capsys):
    from covpr.training.trainer import killed_before_first_epoch

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    (run / "checkpoints/last.pt").rename(run / "checkpoints/last.pt.tmp")
    (run / "summary.json").unlink()
    assert killed_before_first_epoch(run)
    (run / "notes.txt").write_text("mine")  # not something covpr train writes
    assert not killed_before_first_epoch(run)
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN]) == 2
    one_line_error(capsys, "not empty")
    assert (run / "notes.txt").is_file()


# --- 5. worker deaths -------------------------------------------------------------------------------------


class _Unit:
    def __init__(self, uid: str, sid: str):
        self.unit_id, self.scene_id = uid, sid


def test_a_killed_pool_worker_is_one_line(tmp_path):
    from covpr_sim.scheduler import AffinityPool, WorkerDied, run_affine

    pool = AffinityPool(1)
    try:
        with pytest.raises(WorkerDied, match=r"worker process 1 of 1 died while running unit train_00/scene.*--resume"):
            run_affine([_Unit("train_00/scene", "train_00")], lambda u, r: [], lambda u: (os._exit, (9,)),
                       lambda u, r: None, pool)
    finally:
        pool.shutdown()


def test_a_lost_ray_task_is_one_line():
    """What Ray raises when its raylet or the head dies (``ray.exceptions.*``) becomes one line naming the unit;
    the unit's own exceptions pass through unchanged."""
    from concurrent.futures import Future

    from covpr_sim.scheduler import WorkerDied, run_affine

    LocalRayletDiedError = type("LocalRayletDiedError", (RuntimeError,), {"__module__": "ray.exceptions"})

    class Pool:
        def __init__(self, exc):
            self.executors = [self]
            self.exc = exc

        def submit(self, fn, *args):
            f = Future()
            f.set_exception(self.exc)
            return f

    unit = [_Unit("test_00/render_0", "test_00")]
    with pytest.raises(WorkerDied, match=r"--executor ray: the cluster lost unit test_00/render_0 \(LocalRayletDied"):
        run_affine(unit, lambda u, r: [], lambda u: (print, ()), lambda u, r: None,
                   Pool(LocalRayletDiedError("The task's local raylet died.\nC++ lines")))
    with pytest.raises(ZeroDivisionError):
        run_affine(unit, lambda u, r: [], lambda u: (print, ()), lambda u, r: None, Pool(ZeroDivisionError()))


def test_no_ray_cluster_at_address_auto_leaves_no_stamp(tmp_path, capsys, monkeypatch):
    pytest.importorskip("ray")
    from covpr_sim import executors
    from covpr_sim.errors import UsageError

    def no_cluster(address=None, num_cpus=None):  # what start_ray says when ray.init finds no cluster
        raise UsageError(f"--address: cannot connect to a Ray cluster at {address} (Could not find any running Ray "
                         "instance.)")

    monkeypatch.setattr(executors, "start_ray", no_cluster)
    out = tmp_path / "d"
    assert sim_main(["generate", TINY_SPEC, "--out", str(out), "--executor", "ray", "--address", "auto", *SMALL]) == 2
    one_line_error(capsys, "--address", "Ray cluster")
    assert not out.exists()  # no .partial/spec_sha256: the rerun is not refused as "not empty"
    out.mkdir()
    assert sim_main(["generate", TINY_SPEC, "--out", str(out), "--executor", "ray", "--address", "auto", *SMALL]) == 2
    assert list(out.iterdir()) == []


# --- 5. the simulator ---------------------------------------------------------------------------------------


def test_a_drive_of_1e6_or_1e308_m_is_checked_only_to_the_grid(monkeypatch):
    from covpr_sim.sim import motion
    from scenes.free_space import OccupancyGrid

    free = np.zeros((40, 60), bool)
    free[5:35, 5:55] = True
    grid = OccupancyGrid(free, np.array([-1.5, -1.0]), 0.05)
    seen = []
    real = motion.segment_points
    monkeypatch.setattr(motion, "segment_points", lambda a, b, s: seen.append(real(a, b, s)) or seen[-1])
    start = np.array([0.0, 0.0])
    near, d_near, what = motion.move(grid, start, 0.0, 3.0)
    for d in (1e6, 1e308):
        end, travelled, w = motion.move(grid, start, 0.0, d)
        assert np.array_equal(end, near) and travelled == d_near and w == what == "scene"
        assert len(seen[-1]) < 1000  # not 1.6e8 points (2.4 GiB), no OverflowError
    end, travelled, w = motion.move(grid, start, 0.0, 0.5)  # short drives are unchanged
    assert w is None and travelled == 0.5


@pytest.mark.gl
def test_simulator_drives_far_and_refuses_appearance_after_close(tmp_path):
    from covpr_sim import Simulator, SimulatorError
    from covpr_sim.records import CameraIntrinsics

    sim = Simulator("apartment:0", camera=CameraIntrinsics(16, 16, 90.0), robots=1)
    r = sim.step(0, "forward", 1e308)
    assert r.collided and r.obstacle == "scene" and math.isfinite(r.distance_m)
    sim.close()
    with pytest.raises(SimulatorError, match="closed"):
        sim.set_appearance(moved=True)


# --- 6. checked when the preset is read ---------------------------------------------------------------------


def test_a_bad_share_code_fails_when_the_preset_is_read(tmp_path, capsys):
    from covpr.errors import ConfigError
    from covpr.study.preset import load_bench_preset

    with pytest.raises(ConfigError, match="bench.share"):
        load_bench_preset("smoke", ['bench.share=["pca256-int9"]'])
    assert covpr_main(["bench", "--preset", "smoke", "--out", str(tmp_path / "b"),
                       "--set", 'bench.share=["pca256-int8", "pca32-int9"]']) == 2
    one_line_error(capsys, "bench.share", "pca32-int9")
    assert not (tmp_path / "b").exists()


def test_a_failed_preset_leaves_nothing_behind(tmp_path, capsys, monkeypatch):
    from covpr.errors import UsageError
    from covpr.study import stages

    out = tmp_path / "b"
    # a later dataset's spec that does not exist: refused before the first dataset is generated
    assert covpr_main(["bench", "--preset", "smoke", "--out", str(out), "--set", "datasets.sweep.spec=nope"]) == 2
    one_line_error(capsys, "nope")
    assert not out.exists()
    assert covpr_main(["bench", "--preset", "smoke", "--out", str(out), "--set",
                       "datasets.sweep.set.camera.width=-3"]) == 2
    one_line_error(capsys, "datasets.sweep", "camera.width")
    assert not out.exists()
    # bad input found by the first stage, after bench.json was written: removed again
    monkeypatch.setattr(stages.Bench, "_generate", lambda self, role: (_ for _ in ()).throw(UsageError("late")))
    assert covpr_main(["bench", "--preset", "smoke", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == "error: late"  # after the stage progress lines
    assert not out.exists()
    out.mkdir()
    assert covpr_main(["bench", "--preset", "smoke", "--out", str(out)]) == 2
    assert out.is_dir() and list(out.iterdir()) == []


# --- 7. minor ---------------------------------------------------------------------------------------------


FULL = Path("/dev/full")


@pytest.mark.skipif(not FULL.exists(), reason="needs /dev/full (a device that is always full)")
def test_a_full_disk_names_the_path(tmp_path, capsys):
    """/dev/full answers every write with ENOSPC, an OSError without a file name: each writer names its file."""
    import tempfile

    import torch

    from covpr.training.checkpoint import save_checkpoint
    from covpr_sim.errors import os_error_line
    from covpr_sim.records import write_atomic, write_jsonl
    from covpr_sim.writer import write_bytes

    target = tmp_path / "x.json"
    real_mkstemp = tempfile.mkstemp

    def onto_full(*a, **k):  # the temporary file write_atomic creates, on a full disk
        fd, name = real_mkstemp(*a, **k)
        full = os.open(FULL, os.O_WRONLY)
        os.dup2(full, fd)
        os.close(full)
        return fd, name

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tempfile, "mkstemp", onto_full)
        with pytest.raises(OSError) as e:
            write_atomic(target, b"{}" * 10000)
    assert os_error_line(e.value) == f"{target}: No space left on device"
    assert list(tmp_path.iterdir()) == []  # its temporary file is gone
    (tmp_path / "img.png").symlink_to(FULL)
    with pytest.raises(OSError) as e:
        write_bytes(tmp_path, "img.png", b"x" * 100_000, {})
    assert os_error_line(e.value) == f"{tmp_path / 'img.png'}: No space left on device"
    with pytest.raises(OSError) as e:
        write_jsonl(FULL, [])  # nothing to write still succeeds
        raise OSError(28, "No space left on device", str(FULL))
    (tmp_path / "last.pt.tmp").symlink_to(FULL)
    with pytest.raises(OSError) as e:  # torch.save given a path would raise a RuntimeError naming nothing
        save_checkpoint(tmp_path / "last.pt", None, torch.nn.Linear(64, 64), 1, 0.5, 1, [])
    assert os_error_line(e.value) == f"{tmp_path / 'last.pt'}: No space left on device"
    assert not (tmp_path / "last.pt.tmp").exists()


def test_a_full_disk_during_training_is_one_line_naming_the_checkpoint(syn, run_copy, capsys, monkeypatch):
    import errno

    from covpr.training import checkpoint

    def full(obj, f):  # torch.save's write, as a full disk answers it: an OSError without a file name
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint.torch, "save", full)
    assert _resume(syn, run_copy) == 2
    one_line_error(capsys, "error: " + str(run_copy / "checkpoints" / "epoch_002.pt") + ": No space left")
    assert (run_copy / "checkpoints/last.pt").is_file()  # epoch 1's state is kept: resumable once there is room
    assert not list((run_copy / "checkpoints").glob("*.tmp"))


def test_a_binary_preset_is_named_once(tmp_path, capsys):
    f = tmp_path / "preset.toml"
    f.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")
    assert covpr_main(["bench", "--preset", str(f), "--out", str(tmp_path / "b")]) == 2
    err = one_line_error(capsys, "not a text file")
    assert err.count(str(f)) == 1


def test_a_symbolic_link_loop_is_not_no_such_file(tmp_path, capsys):
    import scenes
    from covpr.errors import CheckpointError
    from covpr.models.checkpoint import load_checkpoint

    loop = tmp_path / "loop.toml"
    loop.symlink_to(tmp_path / "loop2.toml")
    (tmp_path / "loop2.toml").symlink_to(loop)
    assert sim_main(["generate", str(loop), "--out", str(tmp_path / "g")]) == 2
    one_line_error(capsys, "loop.toml: too many levels of symbolic links")
    assert covpr_main(["train", str(loop), "--data", str(tmp_path), "--out", str(tmp_path / "t")]) == 2
    one_line_error(capsys, "too many levels of symbolic links")
    with pytest.raises(CheckpointError, match="too many levels of symbolic links"):
        load_checkpoint(loop)
    with pytest.raises(scenes.SpecError, match="too many levels of symbolic links"):
        scenes.load_external(loop)
    (tmp_path / "data").symlink_to(tmp_path / "data")
    with pytest.raises(RecordError, match="too many levels of symbolic links"):
        read_split(tmp_path / "data", "train")


@pytest.mark.gl
@pytest.mark.e2e
def test_preview_of_an_undecodable_image_prints_no_opencv_line(ds, tmp_path, capfd):
    bad = tmp_path / "ds"
    shutil.copytree(ds, bad)
    victim = sorted((bad / "test/queries").rglob("a0.png"))[0]
    victim.write_bytes(b"\x89PNG\r\n\x1a\ngarbage")
    m = json.loads((bad / MANIFEST_FILE).read_text())
    rel = victim.relative_to(bad).as_posix()
    m["files"][rel] = hashlib.sha256(victim.read_bytes()).hexdigest()
    (bad / MANIFEST_FILE).write_text(json.dumps(m, sort_keys=True, separators=(",", ":")))
    assert sim_main(["preview", str(bad), "--out", str(tmp_path / "p.png")]) == 2
    err = capfd.readouterr().err  # the file descriptor: OpenCV writes its WARN lines there, past sys.stderr
    assert "WARN" not in err and "ERROR" not in err, err
    assert err.strip().startswith("error:") and "does not decode" in err and err.count("\n") == 1


@pytest.mark.skipif(not FULL.exists(), reason="needs /dev/full (a device that is always full)")
def test_a_full_disk_under_scene_names_the_file(tmp_path, capsys):
    out = tmp_path / "s"
    out.mkdir()
    (out / "scene.glb").symlink_to(FULL)  # writing scene.glb writes to a full device
    assert sim_main(["scene", "--family", "apartment", "--out", str(out), "--force", "--views", "0"]) == 2
    one_line_error(capsys, f"{out / 'scene.glb'}: No space left on device")
    assert [p.name for p in out.iterdir()] == ["scene.glb"]  # what it added is gone again


@pytest.mark.gl
def test_preview_of_a_dataset_whose_spec_has_no_queries_section(syn, tmp_path, capsys):
    """A manifest written by another tool (here the tests' synthetic writer) lacks the generator's spec
    sections: preview takes the default positive radius (it raised KeyError) and goes on to the next check,
    here the scene layout those datasets do not have: one line, exit 2, nothing written."""
    assert sim_main(["preview", str(syn), "--split", "test", "--out", str(tmp_path / "p.png")]) == 2
    one_line_error(capsys, "scene.json")
    assert not (tmp_path / "p.png").exists()
