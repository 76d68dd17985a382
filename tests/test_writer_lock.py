"""One writer per output folder: a second writer is refused whatever the timing (the lock is taken before
any check of the folder and held for the whole run), a killed holder leaves no stale lock, a waiting
writer (runs of one study sharing a dataset) goes on when the first is done, and pool workers and ranks
die with their parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import REPO

from covpr.cli import main as covpr_main
from covpr_sim.cli import main as sim_main
from covpr_sim.commands._common import lock_holder, writer_lock
from covpr_sim.errors import UsageError

HOLD = textwrap.dedent("""
    import sys, time
    from covpr_sim.commands._common import writer_lock
    with writer_lock(sys.argv[1]):
        print("held", flush=True)
        time.sleep(float(sys.argv[2]))
""")


def _holder(path: Path, seconds: float = 60) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(path), str(seconds)], cwd=REPO, stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_writer_is_refused_with_the_holders_pid_and_a_killed_holder_leaves_no_stale_lock(tmp_path):
    out = tmp_path / "out"
    p = _holder(out)
    try:
        with pytest.raises(UsageError, match=f"pid {p.pid}"), writer_lock(out):
            pass
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert out.is_dir() and not any(out.iterdir())  # the lock is on the folder: no lock file to go stale
    with writer_lock(out):                          # the dead holder's lock went with it
        assert lock_holder(os.stat(out)) == str(os.getpid())
    assert lock_holder(os.stat(out)) == "unknown"


def test_a_waiting_writer_goes_on_when_the_first_is_done(tmp_path):
    out = tmp_path / "data"
    p = _holder(out, seconds=1.0)
    t0 = time.monotonic()
    with writer_lock(out, wait=True):
        waited = time.monotonic() - t0
    p.wait()
    assert waited > 0.3


def test_every_writing_command_refuses_a_second_writer(tmp_path, capsys):
    """Each command meets a held lock before it looks at (or writes to) its folder: exit 2, one line."""
    out = tmp_path / "held"
    spec = Path(REPO) / "datasets" / "tiny.toml"
    p = _holder(out)
    try:
        cases = [
            (sim_main, ["generate", str(spec), "--out", str(out)]),
            (sim_main, ["generate", str(spec), "--out", str(out), "--resume"]),
            (sim_main, ["scene", "--family", "apartment", "--seed", "1", "--out", str(out)]),
            (covpr_main, ["train", "smoke", "--data", str(tmp_path), "--out", str(out)]),
            (covpr_main, ["bench", "--preset", "smoke", "--out", str(out)]),
        ]
        for fn, argv in cases:
            assert fn(argv) == 2, argv
            err = capsys.readouterr().err
            assert f"pid {p.pid}" in err and err.count("\n") == 1, (argv, err)
        assert not any(out.iterdir())               # nothing was written (the holder made the folder)
    finally:
        p.kill()
        p.wait()


CHILD = textwrap.dedent("""
    import subprocess, sys, time
    code = ("import time\\nfrom covpr_sim.commands._common import die_with_parent\\n"
            "die_with_parent()\\nprint('ready', flush=True)\\ntime.sleep(60)")
    g = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert g.stdout.readline().strip() == "ready"
    print(g.pid, flush=True)
    time.sleep(60)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_worker_dies_with_its_killed_parent():
    parent = subprocess.Popen([sys.executable, "-c", CHILD], cwd=REPO, stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{worker}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError):
            return
        if state in ("Z", "X"):  # dead, waiting to be reaped by init
            return
        time.sleep(0.05)
    os.kill(worker, signal.SIGKILL)
    pytest.fail("the worker outlived its killed parent")
