"""Regression tests for the reliability sweep: every case that once broke (a traceback, a silent failure,
bad data used silently, a state that looked complete but was not) is kept here, on tiny data made in the
test. Crashes are injected at the exact step (monkeypatching), never by timing. Root ignores file
permissions, so "unwritable" is a path under /proc (which refuses new entries to everyone) and "disk
full" is an injected ENOSPC."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from conftest import REPO, run_cli
from synthetic_data import write_synthetic_dataset

from covpr.cli import main as covpr_main
from covpr_sim import writer
from covpr_sim.cli import main as sim_main
from covpr_sim.records import MANIFEST_FILE, read_manifest

pytestmark = [pytest.mark.gl, pytest.mark.e2e]

TINY_SPEC = os.path.join(REPO, "datasets", "tiny.toml")
SMALL = ["--set", "camera.width=32", "--set", "camera.height=32", "--set", "queries.train=2", "--set",
         "queries.test=3", "--set", "database.spacing_m=2.5", "--set", "database.headings=2", "--quiet"]
UNWRITABLE = "/proc/covpr-reliability/out"  # /proc refuses new entries, even to root
TINY_TRAIN = ["--set", "train.epochs=2", "--set", "train.kmeans_images=12", "--set", "train.kmeans_features_per_image=8",
              "--set", "train.max_queries_per_epoch=8", "--set", "data.val_fraction=0", "--set", "data.image_size=32",
              "--set", "train.margin=0.5", "--set", "train.num_threads=2", "--no-progress"]


def one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip().split("\r")[-1].strip()  # a cleared progress bar ends in '\r'
    err = err.splitlines()[-1] if err.startswith(("bench ", "[")) else err  # bench logs its stages first
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def files_under(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


# --- data made once per module ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    """Two train scenes and one test scene, 32 px, no val split (synthetic: no GL)."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=2, queries_per_scene=6)


@pytest.fixture(scope="module")
def syn_other(tmp_path_factory):
    """A different dataset of the same shape (another seed)."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn_other"), scenes={"train": 2, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=2, queries_per_scene=6, seed=1)


@pytest.fixture(scope="module")
def killed_in_cleanup(tmp_path_factory):
    """A real generation killed in its final cleanup just after ``.partial/spec_sha256`` was removed
    (injected at ``.partial``'s rmdir), as the sweep did by hand."""
    out = tmp_path_factory.mktemp("gen") / "ds"
    real_rmdir = Path.rmdir

    def killed(self):
        if self.name == writer.PARTIAL_DIR:
            assert not (self / "spec_sha256").exists()  # the exact moment of the sweep's kill
            raise KeyboardInterrupt
        real_rmdir(self)

    mp = pytest.MonkeyPatch()
    mp.setattr(Path, "rmdir", killed)
    try:
        assert sim_main(["generate", TINY_SPEC, "--out", str(out), *SMALL]) == 130
    finally:
        mp.undo()
    return out


@pytest.fixture(scope="module")
def ds(killed_in_cleanup):
    """The same dataset after ``--resume`` finished it (complete; copy it before damaging it)."""
    from covpr.data.reader import open_split
    from covpr_sim.records import RecordError

    state = writer.folder_state(killed_in_cleanup)
    with pytest.raises(RecordError, match="incomplete"):  # covpr train refuses the folder until it is finished
        open_split(killed_in_cleanup, "train")
    assert sim_main(["validate", str(killed_in_cleanup)]) == 1
    assert sim_main(["generate", TINY_SPEC, "--out", str(killed_in_cleanup), "--resume", *SMALL]) == 0
    return killed_in_cleanup, state


@pytest.fixture(scope="module")
def run_a(syn, tmp_path_factory):
    """A tiny 2-epoch training run without validation, in its own process."""
    run = tmp_path_factory.mktemp("runs") / "a"
    r = run_cli("covpr", "train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN)
    assert r.returncode == 0, r.stderr
    return run


# --- 1. kill during the final cleanup ----------------------------------------------------------------


def test_kill_in_cleanup_is_resumable_not_complete(ds, capsys):
    root, state_after_kill = ds
    assert state_after_kill == "finishing"  # resumable, not "complete with leftovers"
    assert not (root / writer.PARTIAL_DIR).exists() and not (root / writer.TMP_MANIFEST).exists()
    assert sim_main(["validate", str(root)]) == 0
    assert set(read_manifest(root).files) | {MANIFEST_FILE} == files_under(root)


@pytest.mark.parametrize("step", range(7))
def test_every_cleanup_step_is_resumable(tmp_path, step):
    """Writer-level: a kill at each step of the final cleanup (3 unit results, their folder, the stamp,
    .partial, the manifest's rename) leaves a folder that is not readable as complete and that --resume
    finishes without leftovers."""
    from covpr_sim.records import read_manifest as read

    out = tmp_path / "ds"
    assert writer.prepare_output(out, "abc", resume=False) is False
    hashes: dict[str, str] = {}
    for k in range(3):
        writer.write_bytes(out, f"train/database/s/{k}.png", b"x%d" % k, hashes)
        writer.save_unit(out, f"s/db_{k:06d}", {"files": {}, "records": []})
    calls = {"n": 0}
    real_unlink, real_rmdir = Path.unlink, Path.rmdir

    def count(real):
        def f(self, *a, **k):
            if calls["n"] == step:
                raise KeyboardInterrupt
            calls["n"] += 1
            return real(self, *a, **k)
        return f

    real_replace = os.replace

    def replace(src, dst):
        if str(dst).endswith(MANIFEST_FILE) and calls["n"] == step:
            raise KeyboardInterrupt  # the last step: the rename of the manifest
        return real_replace(src, dst)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Path, "unlink", count(real_unlink))
        mp.setattr(Path, "rmdir", count(real_rmdir))
        mp.setattr(os, "replace", replace)
        with pytest.raises(KeyboardInterrupt):
            writer.finish(out, name="t", code_version="0", spec={}, spec_sha="abc", seed=0,
                          splits={"train": ("s",)}, database={}, queries={}, files=hashes)
    assert writer.folder_state(out) == "finishing"
    with pytest.raises(Exception, match="incomplete"):
        read(out)
    assert writer.prepare_output(out, "abc", resume=True) is True
    assert writer.folder_state(out) == "complete"
    assert files_under(out) == set(read(out).files) | {MANIFEST_FILE}


def test_resume_of_finishing_folder_with_another_spec_is_refused(killed_in_cleanup, tmp_path):
    out = tmp_path / "x"
    out.mkdir()
    (out / writer.TMP_MANIFEST).write_text(json.dumps({"spec_sha256": "other"}))
    with pytest.raises(Exception, match="another spec"):
        writer.prepare_output(out, "abc", resume=True)


# --- 2. training: resume on another dataset, validation rule, determinism -----------------------------


def _weights_sha(run: Path) -> str:
    ck = torch.load(run / "checkpoints/last.pt", weights_only=True)
    return hashlib.sha256(b"".join(v.numpy().tobytes() for v in ck["model"].values())).hexdigest()


def test_two_same_thread_training_runs_are_bit_identical(syn, run_a, tmp_path):
    """Two separate processes, 2 threads each: identical weights, k-means alpha and step log."""
    b = tmp_path / "b"
    r = run_cli("covpr", "train", "smoke", "--data", str(syn), "--out", str(b), *TINY_TRAIN)
    assert r.returncode == 0, r.stderr
    assert _weights_sha(run_a) == _weights_sha(b)
    def strip(p):  # wall-clock fields (seconds, *_seconds, images_per_s) differ from run to run
        return [{k: v for k, v in json.loads(x).items() if not (k.endswith("seconds") or k == "images_per_s")}
                for x in (p / "log.jsonl").read_text().splitlines()]

    assert strip(run_a) == strip(b)
    assert [e for e in strip(b) if e["event"] == "start"][0]["threads"] == 2


def test_resume_on_another_dataset_is_refused(syn, syn_other, run_a, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(run_a, run)
    before = (run / "checkpoints/last.pt").read_bytes()
    rc = covpr_main(["train", str(run / "config.toml"), "--data", str(syn_other), "--out", str(run), "--resume",
                     "--set", "train.epochs=3", "--no-progress"])
    assert rc == 2
    one_line_error(capsys, "--data", "not the dataset this run was trained on")
    assert (run / "checkpoints/last.pt").read_bytes() == before  # nothing touched
    ck = torch.load(run / "checkpoints/last.pt", weights_only=True)
    assert ck["dataset"]["manifest_sha256"] == hashlib.sha256((syn / "manifest.json").read_bytes()).hexdigest()
    copy = tmp_path / "copy"  # a byte-identical copy elsewhere is the same dataset
    shutil.copytree(syn, copy)
    assert covpr_main(["train", str(run / "config.toml"), "--data", str(copy), "--out", str(run), "--resume",
                       "--set", "train.epochs=3", "--no-progress"]) == 0


def test_run_without_validation_keeps_last_epoch_as_best(run_a):
    best = torch.load(run_a / "checkpoints/best.pt", weights_only=True)
    assert best["epoch"] == 2 and best["best_recall"] == -1.0
    assert not (run_a / "metrics.json").exists()  # no validation: no validation metrics claimed


def test_epoch_without_validation_never_replaces_a_validated_best(syn, tmp_path, monkeypatch):
    from covpr.config import load_config
    from covpr.training import trainer as T

    sets = [TINY_TRAIN[i + 1] for i in range(0, len(TINY_TRAIN) - 1, 2)] + [
        "data.val_fraction=0.5", "data.pos_radius_m=1.0", "data.neg_radius_m=1.5"]  # one small train scene
    tr = T.Trainer(load_config("smoke", sets), syn, tmp_path / "run", progress=False)
    assert tr.val_split is not None
    tr.run_epoch()
    assert tr.best_epoch == 1 and tr.best_recall >= 0
    monkeypatch.setattr(tr, "validate", lambda: float("nan"))  # epoch 2 has no validation
    tr.run_epoch()
    assert tr.best_epoch == 1
    assert torch.load(tmp_path / "run/checkpoints/best.pt", weights_only=True)["epoch"] == 1
    assert json.loads((tmp_path / "run/metrics.json").read_text())["epoch"] == 1


# --- 3. one line instead of a traceback ----------------------------------------------------------------


def test_binary_file_or_folder_as_spec_config_or_preset(tmp_path, capsys):
    binary = tmp_path / "bin.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    assert sim_main(["generate", str(binary), "--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys, "bin.toml", "not a text file")
    assert sim_main(["generate", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys, "is a folder")
    assert covpr_main(["train", str(binary), "--data", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    one_line_error(capsys, "not a text file")
    assert covpr_main(["bench", "--preset", str(binary), "--out", str(tmp_path / "b")]) == 2
    one_line_error(capsys, "not a text file")
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


def test_generate_out_is_a_file_or_unwritable(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert sim_main(["generate", TINY_SPEC, "--out", str(f), *SMALL]) == 2
    one_line_error(capsys, "not a folder")
    assert sim_main(["generate", TINY_SPEC, "--out", UNWRITABLE, *SMALL]) == 2
    one_line_error(capsys, "cannot write into")


def test_scene_negative_seed_and_unwritable_out(tmp_path, capsys):
    assert sim_main(["scene", "--family", "apartment", "--seed", "-1", "--out", str(tmp_path / "s")]) == 2
    one_line_error(capsys, "--seed")
    assert sim_main(["scene", "--family", "apartment", "--resolution", "1e-6", "--out", str(tmp_path / "s")]) == 2
    one_line_error(capsys, "--resolution")
    assert not (tmp_path / "s").exists()
    assert sim_main(["scene", "--family", "apartment", "--views", "0", "--out", UNWRITABLE]) == 2
    one_line_error(capsys, "cannot write into")


def test_size_knobs_are_bounded_by_the_machine(syn, tmp_path, capsys):
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(tmp_path / "r"),
                       "--set", "data.image_size=100000"]) == 2
    one_line_error(capsys, "data.image_size")
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(tmp_path / "r"),
                       "--set", "data.image_size=4000", "--set", "train.batch_size=64"]) == 2
    one_line_error(capsys, "data.image_size", "this machine has")
    assert not (tmp_path / "r").exists()


def test_crafted_checkpoints_are_refused(run_a, syn, tmp_path, capsys):
    good = torch.load(run_a / "checkpoints/best.pt", weights_only=True)
    cases = {"no_model": {k: v for k, v in good.items() if k != "model"}, "epoch_word": {**good, "epoch": "one"},
             "bad_recall": {**good, "best_recall": float("nan")}, "not_a_dict": [1, 2]}
    for name, data in cases.items():
        path = tmp_path / f"{name}.pt"
        torch.save(data, path)
        assert covpr_main(["eval", "--checkpoint", str(path), "--data", str(syn), "--out", str(tmp_path / name)]) == 2
        one_line_error(capsys, f"{name}.pt")
        assert not (tmp_path / name).exists()
    bad_state = {**good, "train_state": {"optimizer": {}, "scheduler": {}, "torch_rng": torch.zeros(3),
                                         "numpy_rng": "{}", "hardest": torch.zeros(2, 2, dtype=torch.int64)}}
    run = tmp_path / "run"
    shutil.copytree(run_a, run)
    torch.save(bad_state, run / "checkpoints/last.pt")
    assert covpr_main(["train", str(run / "config.toml"), "--data", str(syn), "--out", str(run), "--resume",
                       "--set", "train.epochs=3", "--no-progress"]) == 2
    one_line_error(capsys, "train_state")


def test_bench_spec_error_is_one_line(tmp_path, capsys):
    rc = covpr_main(["bench", "--preset", "smoke", "--out", str(tmp_path / "b"), "--no-progress",
                     "--set", "datasets.gibson_like.set.scenes.family=castle"])
    assert rc == 2
    err = one_line_error(capsys, "scenes.family", "castle")
    assert "'" + "scenes" not in err  # no stray quotes around the message


def test_eval_device_names_its_flag_and_unwritable_outs(run_a, syn, capsys):
    ckpt = str(run_a / "checkpoints/best.pt")
    if not torch.cuda.is_available():
        assert covpr_main(["eval", "--checkpoint", ckpt, "--data", str(syn), "--out", "/tmp/never-made",
                           "--device", "cuda"]) == 2
        one_line_error(capsys, "--device")
        assert not os.path.exists("/tmp/never-made")
    assert covpr_main(["eval", "--checkpoint", ckpt, "--data", str(syn), "--out", UNWRITABLE]) == 2
    one_line_error(capsys, "cannot write into")
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", UNWRITABLE, *TINY_TRAIN]) == 2
    one_line_error(capsys, "cannot write into")


def test_failed_train_eval_sweep_leave_no_out(run_a, tmp_path, capsys):
    missing = str(tmp_path / "no-such-dataset")
    ckpt = str(run_a / "checkpoints/best.pt")
    for argv in (["train", "smoke", "--data", missing, "--out", str(tmp_path / "t"), "--no-progress"],
                 ["eval", "--checkpoint", ckpt, "--data", missing, "--out", str(tmp_path / "e")],
                 ["sweep", "--checkpoint", ckpt, "--data", missing, "--out", str(tmp_path / "s")]):
        assert covpr_main(argv) == 2
        one_line_error(capsys, "no-such-dataset")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# --- 4. write failures are errors ----------------------------------------------------------------------


def test_preview_read_only_or_full_disk_is_an_error(ds, tmp_path, capsys, monkeypatch):
    root, _ = ds
    assert sim_main(["preview", str(root), "--out", "/proc/covpr-montage.png"]) == 2
    one_line_error(capsys, "covpr-montage.png")
    import covpr_sim.records as R

    def full(fd):  # the write of the montage's temporary file, as a full disk answers it
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(R.os, "fsync", full)
    out = tmp_path / "m.png"
    assert sim_main(["preview", str(root), "--out", str(out)]) == 2
    one_line_error(capsys, "No space left")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    assert sim_main(["preview", str(root), "--out", str(out)]) == 0 and R.sha256_file(out)


def test_export_full_disk_is_an_error_and_leaves_nothing(ds, tmp_path, capsys, monkeypatch):
    root, _ = ds
    import covpr_sim.export as E

    real = E.write_file
    n = {"k": 0}

    def full_after_5(path, data):
        n["k"] += 1
        if n["k"] > 5:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(E, "write_file", full_after_5)
    assert sim_main(["export", str(root), "--out", str(tmp_path / "vg")]) == 2
    one_line_error(capsys, "No space left")
    assert not (tmp_path / "vg").exists()
    monkeypatch.undo()
    assert sim_main(["export", str(root), "--out", UNWRITABLE]) == 2
    one_line_error(capsys, "cannot write into")


def test_checkpoint_write_on_a_full_disk_leaves_no_temp_file(tmp_path, monkeypatch):
    from covpr.config import load_config
    from covpr.models.placenet import build_placenet
    from covpr.training import checkpoint as C

    def full(obj, f, *a, **k):  # save_checkpoint hands torch.save the open temporary file
        f.write(b"x" * 100)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(C.torch, "save", full)
    with pytest.raises(OSError):
        C.save_checkpoint(tmp_path / "best.pt", load_config("smoke"), build_placenet("layer3", 4, "none"), 1, -1.0,
                          1, [])
    assert list(tmp_path.iterdir()) == []


# --- 5. bad data is refused, naming the file -------------------------------------------------------------


@pytest.mark.parametrize("damage", ["truncate", "edit_pose"])
def test_reader_refuses_records_that_differ_from_the_manifest(syn, ds, run_a, tmp_path, capsys, damage):
    bad = tmp_path / "bad"
    shutil.copytree(syn, bad)
    q = bad / "test/queries.jsonl"
    lines = q.read_text().splitlines(keepends=True)
    if damage == "truncate":
        q.write_text("".join(lines[: len(lines) // 2]))
    else:
        q.write_text(lines[0].replace('"x_m":', '"x_m":1', 1) + "".join(lines[1:]))
    ckpt = str(run_a / "checkpoints/best.pt")
    assert covpr_main(["eval", "--checkpoint", ckpt, "--data", str(bad), "--out", str(tmp_path / "e")]) == 2
    one_line_error(capsys, "test/queries.jsonl", "manifest")
    t = bad / "train/queries.jsonl"
    t.write_text(t.read_text()[:-40])
    assert covpr_main(["train", "smoke", "--data", str(bad), "--out", str(tmp_path / "t"), *TINY_TRAIN]) == 2
    one_line_error(capsys, "train/queries.jsonl")
    root, _ = ds
    sim = tmp_path / "sim"
    shutil.copytree(root, sim)
    sq = sim / "test/queries.jsonl"
    sq.write_text("".join(sq.read_text().splitlines(keepends=True)[:1]))
    assert sim_main(["preview", str(sim), "--out", str(tmp_path / "p.png")]) == 2
    one_line_error(capsys, "queries.jsonl")
    assert sim_main(["export", str(sim), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "queries.jsonl")
    assert not (tmp_path / "p.png").exists() and not (tmp_path / "x").exists()


def test_preview_with_a_deleted_query_image(ds, tmp_path, capsys):
    root, _ = ds
    sim = tmp_path / "sim"
    shutil.copytree(root, sim)
    for p in (sim / "test/queries").rglob("a0.png"):
        p.unlink()
    assert sim_main(["preview", str(sim), "--out", str(tmp_path / "p.png")]) == 2
    one_line_error(capsys, "a0.png")


# --- 7. minor -------------------------------------------------------------------------------------------


def test_scene_family_typo_leaves_nothing_and_names_scenes(tmp_path, capsys):
    out = tmp_path / "o"
    assert sim_main(["generate", TINY_SPEC, "--out", str(out), "--set", "scenes.family=castle", *SMALL]) == 2
    one_line_error(capsys, "scenes.family", "castle")
    assert not out.exists()
    assert sim_main(["generate", TINY_SPEC, "--out", str(out), "--set", "scenes.overrides={bogus=1}", *SMALL]) == 2
    one_line_error(capsys, "scenes.overrides")


def test_failure_before_the_first_unit_removes_the_output(tmp_path, capsys, monkeypatch):
    """Any failure before a unit finished leaves no folder (nor .partial) that a rerun would call 'not empty';
    the error starts on its own line after the (cleared) progress bar."""
    import covpr_sim.generate as G

    def broken(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", "scene.glb")

    monkeypatch.setattr(G, "_worker_entry", broken)
    made = tmp_path / "made"
    assert sim_main(["generate", TINY_SPEC, "--out", str(made), *SMALL[:-1]]) == 2  # with progress bars
    err = capsys.readouterr().err
    assert err.split("\r")[-1].lstrip().startswith("error: scene.glb: No space left")
    assert not made.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert sim_main(["generate", TINY_SPEC, "--out", str(empty), *SMALL]) == 2
    assert empty.is_dir() and list(empty.iterdir()) == []  # the user's folder stays, emptied


def test_failed_export_leaves_no_partial_output(ds, tmp_path, capsys):
    root, _ = ds
    sim = tmp_path / "sim"
    shutil.copytree(root, sim)
    victim = sorted((sim / "test/database").rglob("*.png"))[-1]
    victim.write_bytes(b"not a png")
    assert sim_main(["export", str(sim), "--out", str(tmp_path / "vg")]) == 2
    one_line_error(capsys, "does not decode")
    assert not (tmp_path / "vg").exists()


def test_validate_flags_an_image_replaced_by_a_symlink(ds, tmp_path, capsys):
    root, _ = ds
    sim = tmp_path / "sim"
    shutil.copytree(root, sim)
    img = sorted((sim / "train/database").rglob("*.png"))[0]
    outside = tmp_path / "outside.png"
    shutil.copy(img, outside)
    img.unlink()
    img.symlink_to(outside)
    assert sim_main(["validate", str(sim)]) == 1
    assert "symbolic link" in capsys.readouterr().err


def test_render_accepts_a_negative_pose(ds, tmp_path):
    root, _ = ds
    mesh = next(root.glob("scenes/*/scene.glb"))
    out = tmp_path / "v.png"
    assert sim_main(["render", str(mesh), "--pose", "-1.5,-0.5,1,-90", "--out", str(out), "--width", "16",
                     "--height", "16"]) == 0
    assert out.stat().st_size > 0
