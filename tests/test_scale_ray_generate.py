"""``covpr-sim generate --executor ray`` on a local Ray cluster: the same bytes as ``--workers 1``, and a
driver killed part-way (with its local cluster) resumes into the same tree."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from covpr_sim.records import MANIFEST_FILE

pytestmark = [pytest.mark.gl, pytest.mark.e2e]
REPO = Path(__file__).resolve().parents[1]
TINY = str(REPO / "datasets" / "tiny.toml")
# the tiny spec on one test scene: a scene unit, a database unit and three query units (a kill after the
# first leaves work undone however the other two are scheduled)
SETS = ["scenes.train=0", "queries.train=0", "queries.test=24", "database.spacing_m=2.0", "database.headings=2"]


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ray_cluster():
    """One local 2-CPU cluster for the in-process runs (generate joins it instead of starting its own)."""
    from covpr_sim.executors import import_ray, start_ray

    assert start_ray(num_cpus=2)
    yield
    import_ray().shutdown()


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> Path:
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    out = tmp_path_factory.mktemp("w1") / "ds"
    generate(load_spec(TINY, SETS), out, workers=1, progress=False)
    return out


def test_ray_equals_workers_1_byte_for_byte(serial, ray_cluster, tmp_path):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    m = generate(load_spec(TINY, SETS), tmp_path / "ray", executor="ray", progress=False)
    assert m.counts["test"]["queries"] == 24
    assert tree(tmp_path / "ray") == tree(serial)


@pytest.mark.slow
def test_killed_ray_run_resumed_equals_clean_run(serial, ray_cluster, tmp_path):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    out = tmp_path / "killed"
    args = [TINY, *[x for s in SETS for x in ("--set", s)], "--executor", "ray", "--workers", "2", "--quiet"]
    # its own session: killing the group takes the driver and the local cluster it started, like a lost node
    proc = subprocess.Popen([sys.executable, "-m", "covpr_sim.cli", "generate", *args, "--out", str(out)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if len(list((out / ".partial").rglob("q_*.json"))) >= 1:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / MANIFEST_FILE).exists(), "the run finished before it could be killed"
    assert len(list((out / ".partial").rglob("q_*.json"))) >= 1, "killed before any unit finished"
    generate(load_spec(TINY, SETS), out, executor="ray", resume=True, progress=False)
    assert tree(out) == tree(serial)


def test_bad_executor_flags_exit_2_and_write_nothing(tmp_path, cli):
    out = tmp_path / "x"
    r = cli("covpr-sim", "generate", TINY, "--out", str(out), "--address", "auto")
    assert r.returncode == 2 and "--address" in r.stderr and "\n" not in r.stderr.strip()
    r = cli("covpr-sim", "generate", TINY, "--out", str(out), "--executor", "ray", "--address", "127.0.0.1:1")
    assert r.returncode == 2 and "no Ray head" in r.stderr and "\n" not in r.stderr.strip()
    assert not out.exists()
