"""Regression tests for reliability round 3: silent wrong data (readers run validate's cheap checks;
``validate --rerender N``), one-line errors instead of tracebacks, checks made early, and the minor items.
Kill points and failures are injected at the exact call (monkeypatching), never by timing. Tests that need GL
or a real generation are marked ``gl`` / ``e2e``; the rest run on synthetic data in well under a second."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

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
