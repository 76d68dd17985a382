"""Regression tests for reliability round 4 (issue 34), items 1-4 and the lock and rebuild parts of item 9:
no fabricated numbers through ``bench merge`` / ``bench rebuild`` (hashes recorded by the runs, checked on
read; grids only under their own names, as plain files), no file outside the output folder written or
truncated whatever links are planted (random exclusive temporary names, no-follow opens, the lock held on the
folder itself), one writer whatever the folder's spelling. Hostile files are built inside the tests; kill
points and full disks are injected at the call (a monkeypatched ``os.replace`` / ``os.fsync``), never by
timing. The studies are synthetic (``tests/synthetic_study.py``) with a quick bootstrap."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import REPO

from covpr.cli import main as covpr_main
from covpr.errors import UsageError
from covpr.study.per_query import RECORD_KEY, Study, read_jsonl_gz, write_jsonl_gz
from covpr_sim.cli import main as sim_main
from covpr_sim.commands._common import file_lock, writer_lock
from covpr_sim.errors import UsageError as SimUsageError
from covpr_sim.records import write_atomic


def one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _single_r1(folder: Path) -> float:
    return json.loads((folder / "results.json").read_text())["methods"]["single"]["recall@1"]["mean"]


def _edit_hits(path: Path, edit) -> None:
    """Rewrite a hits file with ``edit(rows)`` (valid gzip JSON lines: only the hashes can tell)."""
    write_jsonl_gz(path, edit(read_jsonl_gz(path)))


def _rerecord(run: Path) -> None:
    """What a forger who also edits the record does: study.json's hashes made to match the files again."""
    from covpr.study.per_query import per_query_sha256

    m = json.loads((run / "study.json").read_text())
    m[RECORD_KEY] = per_query_sha256(run / "per_query")
    (run / "study.json").write_text(json.dumps(m))


def _pair(root: Path) -> tuple[Path, Path]:
    """Two runs (seeds 0 and 1) with their retrieval grids and a quick bootstrap."""
    from synthetic_study import write_study

    a, b = write_study(root / "a", seeds=(0,)), write_study(root / "b", seeds=(1,))
    for r in (a, b):
        m = json.loads((r / "study.json").read_text())
        m["preset_resolved"]["bench"]["bootstrap"] = 100
        (r / "study.json").write_text(json.dumps(m))
        (r / "plots").mkdir()
        for k in ("qualitative", "failures"):
            (r / "plots" / f"{k}.png").write_bytes(f"grid {k} of {r.name}".encode())
        (r / "grids.json").write_text(json.dumps({"plots": {"qualitative": "plots/qualitative.png",
                                                            "failures": "plots/failures.png"}, "failures": []}))
    return a, b


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two runs and their merged folder as the merge writes it, short of the report (per_query/, runs/,
    grids): the fast tests are about what is refused before any number is computed."""
    from covpr.study import merge

    root = tmp_path_factory.mktemp("round4")
    a, b = _pair(root)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(merge, "_report_of", lambda *args: None)
        merge.merge_runs([a, b], root / "m")
    return a, b, root / "m"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Two runs and their real merge, report included (the slow tests)."""
    from covpr.study.merge import merge_runs

    root = tmp_path_factory.mktemp("round4full")
    a, b = _pair(root)
    merge_runs([a, b], root / "m")
    return a, b, root / "m"


def _copies(trio, tmp_path):
    return tuple(shutil.copytree(x, tmp_path / x.name, symlinks=True) for x in trio)


@pytest.fixture
def runs(inputs, tmp_path):
    return _copies(inputs, tmp_path)


@pytest.fixture
def full(study, tmp_path):
    return _copies(study, tmp_path)


# --- 1. grids.json cannot bring files into a merge -------------------------------------------------------


def test_a_clean_merge_records_what_it_wrote_and_copies_the_real_grids(inputs):
    a, _, m = inputs
    index = json.loads((m / "runs" / "index.json").read_text())["studies"]
    assert index == {n: _sha(m / "runs" / n) for n in ("study_0.json", "study_1.json")}
    assert (m / "plots" / "qualitative.png").read_bytes() == (a / "plots" / "qualitative.png").read_bytes()
    assert json.loads((m / "runs" / "study_1.json").read_text())[RECORD_KEY]["hits_s1.jsonl.gz"] == \
        _sha(m / "per_query" / "hits_s1.jsonl.gz")


def _plant_fabricated_hits(a: Path, b: Path) -> None:
    """The issue's attack: run a (seed 0) names per_query/hits_s1.jsonl.gz as its plot and carries a
    fabricated file of that name (every single-agent hit of seed 1 set to 1)."""
    fake = [{**r, "hit@1": 1, "hit@5": 1, "hit@10": 1} if r["trained"] == "none" and r["method"] == "single"
            else r for r in read_jsonl_gz(b / "per_query" / "hits_s1.jsonl.gz")]
    write_jsonl_gz(a / "per_query" / "hits_s1.jsonl.gz", fake)
    (a / "grids.json").write_text(json.dumps({"plots": {"qualitative": "per_query/hits_s1.jsonl.gz"}}))


def test_grids_json_naming_a_per_query_file_cannot_replace_another_seeds_hits(runs, tmp_path, capsys):
    a, b, _ = runs
    _plant_fabricated_hits(a, b)
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "hits_s1.jsonl.gz", "not recorded by any run")
    assert not (tmp_path / "x").exists()


@pytest.mark.slow  # two real reports: about 20 s on a loaded 2-core machine
def test_runs_recorded_before_the_hashes_merge_with_a_warning_and_grids_still_cannot_replace_hits(full, study,
                                                                                                   tmp_path, capsys):
    """A run recorded before the hashes were cannot have its files checked: the grid name is what protects
    the merge then, as it names no file the grids stage writes (seed 1's hits stay b's own)."""
    a, b, _ = full
    _plant_fabricated_hits(a, b)
    for r in (a, b):
        meta = json.loads((r / "study.json").read_text())
        del meta[RECORD_KEY]
        (r / "study.json").write_text(json.dumps(meta))
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "y")]) == 0
    err = capsys.readouterr().err
    assert err.count("records no per-query hashes") == 2 and "grids of" in err and "error" not in err
    assert _single_r1(tmp_path / "y") == _single_r1(study[2]) < 1
    assert _sha(tmp_path / "y" / "per_query" / "hits_s1.jsonl.gz") == _sha(b / "per_query" / "hits_s1.jsonl.gz")


@pytest.mark.slow  # a real merge and rebuild: about 30 s on a loaded 2-core machine
def test_grids_json_naming_a_study_file_or_a_link_copies_nothing_but_real_grids(full, study, tmp_path, capsys):
    a, b, m = full
    clean = _single_r1(study[2])
    (a / "runs").mkdir()
    forged = json.loads((a / "study.json").read_text())
    forged["threshold_m"] = 99.0
    (a / "runs" / "study_0.json").write_text(json.dumps(forged))
    (a / "grids.json").write_text(json.dumps({"plots": {"qualitative": "runs/study_0.json",
                                                        "failures": "plots/failures.png"}}))
    outside = tmp_path / "secret.txt"
    outside.write_text("outside the run")
    (b / "plots" / "qualitative.png").unlink()
    (b / "plots" / "qualitative.png").symlink_to(outside)  # b's plot is a link out of the run
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 0
    x = tmp_path / "x"
    err = capsys.readouterr().err
    assert "grids of" in err and "not used" in err  # said, for a and for b
    assert json.loads((x / "runs" / "study_0.json").read_text())["threshold_m"] == 1.5
    assert not (x / "plots" / "qualitative.png").exists() and not (x / "grids.json").exists()
    assert _single_r1(x) == clean
    assert covpr_main(["bench", "rebuild", str(x)]) == 0  # what the merge recorded is what a rebuild reads
    assert _single_r1(x) == clean


# --- 4. edited per-query files and impossible rows; rebuild checks what merge checks -----------------------


def test_hits_flipped_after_the_run_are_refused_by_merge_and_rebuild(runs, tmp_path, capsys):
    a, b, m = runs

    def flip(rows):  # every single-agent miss made a hit at every K: valid rows, wrong numbers
        return [{**r, "hit@1": 1, "hit@5": 1, "hit@10": 1} if r["method"] == "single" else r for r in rows]

    _edit_hits(b / "per_query" / "hits_s1.jsonl.gz", flip)
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, str(b / "per_query" / "hits_s1.jsonl.gz"), "not the file its run recorded")
    assert not (tmp_path / "x").exists()
    _edit_hits(m / "per_query" / "hits_s1.jsonl.gz", flip)
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    one_line_error(capsys, "hits_s1.jsonl.gz", "not the file its run recorded")
    assert not (m / "results.json").exists()  # nothing computed, nothing written


def test_a_row_with_a_hit_at_1_and_none_at_5_is_refused_even_with_its_hash_recorded(runs, tmp_path, capsys):
    a, b, _ = runs
    done = []

    def impossible(rows):
        r = next(r for r in rows if r["hit@1"] == 0)
        done.append(r["group"])
        return [{**x, "hit@1": 1, "hit@5": 0} if x is r else x for x in rows]

    _edit_hits(b / "per_query" / "hits_s1.jsonl.gz", impossible)
    _rerecord(b)
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "hit@1 = 1 but hit@5 = 0")
    # the order of ks in the record does not matter: hits may only grow with K
    with pytest.raises(UsageError, match="hit@1 = 1 but hit@5 = 0"):
        Study.load(b / "per_query", (10, 1, 5))
    _edit_hits(b / "per_query" / "hits_s1.jsonl.gz", lambda rows: [
        {**x, "hit@1": 0, "hit@5": 1, "hit@10": 0} if x["group"] == done[0] and x["hit@5"] == 0 else x for x in rows])
    with pytest.raises(UsageError, match="hit@5 = 1 but hit@10 = 0"):
        Study.load(b / "per_query", (1, 5, 10))


def test_rebuild_checks_the_groups_hash_the_study_hashes_and_the_recipes(runs, capsys):
    _, _, m = runs
    groups = m / "per_query" / "groups_gibson_like.jsonl.gz"
    saved = groups.read_bytes()
    # six buildings made out of one: a valid groups file that is not the recorded one
    write_jsonl_gz(groups, [{**g, "scene": f"b{i % 6}"} for i, g in enumerate(read_jsonl_gz(groups))])
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    one_line_error(capsys, "groups_gibson_like.jsonl.gz", "groups_sha256")
    groups.write_bytes(saved)
    # another training recipe in one study file: caught by the merge's record of the study files ...
    s1 = m / "runs" / "study_1.json"
    meta = json.loads(s1.read_text())
    for v in meta["training"].values():
        if v["label"] == "srf":
            v["recipe_sha256"] = "f" * 64
    s1.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    one_line_error(capsys, "study_1.json", "not the file the merge wrote")
    # ... and, with the record rewritten to match, refused as merge refuses it
    index = m / "runs" / "index.json"
    idx = json.loads(index.read_text())
    idx["studies"]["study_1.json"] = _sha(s1)
    index.write_text(json.dumps(idx))
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    one_line_error(capsys, "training config of srf differs")
    # a study file the merge did not write
    shutil.copy(m / "runs" / "study_0.json", m / "runs" / "study_7.json")
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    one_line_error(capsys, "index.json", "lists other study files")


def test_an_unrecorded_per_query_file_is_refused(runs, tmp_path, capsys):
    a, b, m = runs
    shutil.copy(m / "per_query" / "hits_s1.jsonl.gz", m / "per_query" / "hits_s5.jsonl.gz")
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    one_line_error(capsys, "hits_s5.jsonl.gz", "not recorded by any run")
    shutil.copy(b / "per_query" / "hits_s1.jsonl.gz", a / "per_query" / "hits_s1.jsonl.gz")
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, str(a / "per_query" / "hits_s1.jsonl.gz"), "not recorded by any run")


# --- 2. nothing outside the folder is written or truncated, whatever links are planted ---------------------


def test_write_atomic_never_writes_through_a_planted_temporary_name(tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep me")
    folder = tmp_path / "out"
    folder.mkdir()
    for name in ("results.json.tmp", "README.md.tmp", ".results.json.tmp"):
        (folder / name).symlink_to(outside)
    write_atomic(folder / "results.json", "{}\n")
    write_atomic(folder / "README.md", "# new\n")
    assert outside.read_text() == "keep me"
    assert (folder / "results.json").read_text() == "{}\n" and (folder / "README.md").read_text() == "# new\n"
    assert sorted(p.name for p in folder.iterdir() if not p.is_symlink()) == ["README.md", "results.json"]
    mode = stat.S_IMODE((folder / "results.json").stat().st_mode)
    assert mode == 0o666 & ~_umask()  # what a plain open gives, not mkstemp's 0o600
    # a link at the final name is replaced by the file, its target untouched
    (folder / "m.png").symlink_to(outside)
    write_atomic(folder / "m.png", b"png")
    assert not (folder / "m.png").is_symlink() and outside.read_text() == "keep me"


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_write_atomic_killed_at_its_rename_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "results.json"
    target.write_text("old")

    def killed(src, dst):
        raise KeyboardInterrupt  # a ^C exactly at the rename

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_atomic(target, "new")
    monkeypatch.undo()
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_the_writer_lock_creates_no_file_a_planted_link_could_redirect(tmp_path):
    import tempfile

    outside = tmp_path / "outside.txt"
    outside.write_text("keep me")
    out = tmp_path / "o"
    old_lock = tmp_path / ".o.covpr-lock"  # where the lock file of round 3 was opened
    old_lock.symlink_to(outside)
    tmp_lock = Path(tempfile.gettempdir()) / f"covpr-{hashlib.sha1(str(out).encode()).hexdigest()[:16]}.lock"
    with writer_lock(out):
        assert out.is_dir() and list(out.iterdir()) == []
        assert sorted(p.name for p in tmp_path.iterdir()) == [".o.covpr-lock", "o", "outside.txt"]
    assert outside.read_text() == "keep me" and old_lock.is_symlink() and not tmp_lock.exists()
    assert not out.exists()  # the lock made the folder and nothing was written into it: it is gone again


def test_the_file_lock_refuses_a_planted_link_or_hard_link(tmp_path, capsys):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep me")
    (tmp_path / ".m.png.covpr-lock").symlink_to(outside)
    with pytest.raises(SimUsageError, match="Too many levels of symbolic links"), file_lock(tmp_path / "m.png"):
        pass
    (tmp_path / ".m.png.covpr-lock").unlink()
    os.link(outside, tmp_path / ".m.png.covpr-lock")
    with pytest.raises(SimUsageError, match="not a plain file of its own"), file_lock(tmp_path / "m.png"):
        pass
    assert outside.read_text() == "keep me"
    assert sim_main(["preview", str(tmp_path / "no-such-dataset"), "--out", str(tmp_path / "m.png")]) == 2
    one_line_error(capsys, "not a plain file of its own")
    assert outside.read_text() == "keep me"


@pytest.mark.slow  # a real rebuild: about 10 s on a loaded 2-core machine
def test_rebuild_with_planted_temporary_links_touches_nothing_outside(full, tmp_path, capsys):
    _, _, m = full
    outside = tmp_path / "outside.txt"
    outside.write_text("keep me")
    readme = tmp_path / "README.md"
    from covpr.study.report import README_BEGIN, README_END

    readme.write_text(f"intro\n{README_BEGIN.format(folder=m.as_posix())}\nold\n{README_END}\n")
    for p in (m / "results.json.tmp", m / "report.md.tmp", tmp_path / "README.md.tmp", m / "plots" / "recall.png.tmp",
              m / "plots" / "recall.png.tmp.png"):
        p.symlink_to(outside)
    assert covpr_main(["bench", "rebuild", str(m), "--readme", str(readme)]) == 0
    assert outside.read_text() == "keep me" and "old" not in readme.read_text()


# --- 3. one writer whatever the spelling ------------------------------------------------------------------

HOLD = textwrap.dedent("""
    import sys, time
    from covpr_sim.commands._common import writer_lock
    with writer_lock(sys.argv[1]):
        print("held", flush=True)
        time.sleep(60)
""")


def _holder(path: Path, env: dict | None = None) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True,
                         env=env)
    assert p.stdout.readline().strip() == "held"
    return p


def test_one_writer_whatever_the_spelling_of_the_folder(runs, tmp_path, capsys, monkeypatch):
    a, b, m = runs
    real = tmp_path / "real"
    (real / "sub").mkdir(parents=True)
    (tmp_path / "link").symlink_to(real)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "sub").symlink_to(real / "sub")  # x/sub/.. is real, as the kernel resolves it
    env = {**os.environ, "TMPDIR": str(tmp_path / "tmp-a")}
    (tmp_path / "tmp-a").mkdir()
    p = _holder(real, env)
    try:
        (tmp_path / "tmp-b").mkdir()
        monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp-b"))
        for spelling in (tmp_path / "link", tmp_path / "x" / "sub" / "..", real / "sub" / "..", f"{real}/"):
            assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(spelling)]) == 2
            one_line_error(capsys, f"pid {p.pid}", "is being written by another process")
        assert sorted(x.name for x in real.iterdir()) == ["sub"]  # nothing was written
    finally:
        p.kill()
        p.wait()


def test_rebuild_and_preview_take_the_writer_lock(runs, tmp_path, capsys):
    _, _, m = runs
    p = _holder(m)
    try:
        assert covpr_main(["bench", "rebuild", str(m)]) == 2
        one_line_error(capsys, "bench rebuild", f"pid {p.pid}")
        assert not (m / "results.json").exists()
    finally:
        p.kill()
        p.wait()
    png = tmp_path / "montage.png"
    code = ("import sys, time\nfrom covpr_sim.commands._common import file_lock\n"
            "with file_lock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(60)")
    q = subprocess.Popen([sys.executable, "-c", code, str(png)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert q.stdout.readline().strip() == "held"
        assert sim_main(["preview", str(tmp_path / "no-such-dataset"), "--out", str(png)]) == 2
        one_line_error(capsys, f"pid {q.pid}")
    finally:
        q.kill()
        q.wait()


# --- 9. rebuild's README, and full disks naming what they could not write ---------------------------------


def _readme(m: Path, path: Path, times: int = 1) -> str:
    from covpr.study.report import README_BEGIN, README_END

    block = f"{README_BEGIN.format(folder=m.as_posix())}\nold\n{README_END}\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("intro\n" + "between\n".join([block] * times))
    return path.read_text()


def test_a_readme_holding_the_block_twice_is_refused_before_anything_is_computed(runs, tmp_path, capsys):
    _, _, m = runs
    text = _readme(m, tmp_path / "README.md", times=2)
    assert covpr_main(["bench", "rebuild", str(m), "--readme", str(tmp_path / "README.md")]) == 2
    one_line_error(capsys, "holds the results block", "2 times")
    assert (tmp_path / "README.md").read_text() == text and not (m / "results.json").exists()


@pytest.mark.slow  # a real rebuild: about 10 s on a loaded 2-core machine
def test_a_readme_through_a_link_keeps_the_link(full, tmp_path):
    _, _, m = full
    real = tmp_path / "docs" / "README.md"
    _readme(m, real)
    link = tmp_path / "README.md"
    link.symlink_to(real)
    assert covpr_main(["bench", "rebuild", str(m), "--readme", str(link)]) == 0
    assert link.is_symlink() and "old" not in real.read_text() and real.read_text().startswith("intro\n")
    assert "recall@1" in real.read_text().lower() or len(real.read_text()) > 200


def _full_disk(monkeypatch) -> None:
    def full(fd):  # every write_atomic fsyncs its temporary file: the disk is full there
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)


def test_a_full_disk_names_the_file_the_merge_writes_not_its_input(runs, tmp_path, capsys, monkeypatch):
    a, b, _ = runs
    _full_disk(monkeypatch)
    assert covpr_main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 2
    err = one_line_error(capsys, "No space left on device")
    assert err.startswith(f"error: {tmp_path / 'x'}/")  # a file of the merge, not one of its inputs
    assert not (tmp_path / "x").exists()


@pytest.mark.slow  # the rebuild computes its numbers before its first write: about 8 s on a loaded machine
def test_a_full_disk_names_the_file_the_rebuild_writes(full, capsys, monkeypatch):
    _, _, m = full
    _full_disk(monkeypatch)
    assert covpr_main(["bench", "rebuild", str(m)]) == 2
    err = one_line_error(capsys, "No space left on device")
    assert err.startswith(f"error: {m}/")  # a plot, results.json or report.md of the folder
    monkeypatch.undo()
    assert not list(m.rglob("*.tmp"))


def test_where_a_folder_cannot_be_locked_the_lock_is_a_no_follow_file_beside_it(tmp_path, monkeypatch):
    """NFS answers flock on a folder with EBADF (its flock is a POSIX lock, which needs a file open for
    writing): the lock falls back to a file beside the folder, with the same spelling-proof identity."""
    import fcntl as real_fcntl

    from covpr_sim.commands import _common

    flock = real_fcntl.flock

    def nfs_flock(fd, op):
        if stat.S_ISDIR(os.fstat(fd).st_mode):
            raise OSError(errno.EBADF, "Bad file descriptor")
        return flock(fd, op)

    monkeypatch.setattr(_common.fcntl, "flock", nfs_flock)
    out = tmp_path / "out"
    (tmp_path / "link").symlink_to(out, target_is_directory=True)
    with writer_lock(out):
        assert (tmp_path / ".out.covpr-lock").read_text().strip() == str(os.getpid()) and out.is_dir()
        with pytest.raises(SimUsageError, match=f"pid {os.getpid()}"), writer_lock(tmp_path / "link"):
            pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link"]
