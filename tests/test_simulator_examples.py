"""The examples run at tiny size: a team drive with GIFs and a trace, and a custom query set that
``covpr-sim validate`` accepts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

pytestmark = [pytest.mark.gl, pytest.mark.e2e]
REPO = Path(__file__).resolve().parents[1]


def run_example(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "examples" / name), *args], capture_output=True, text=True,
                          timeout=300, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_team_drive_writes_one_animation_per_robot_and_a_trace(tmp_path):
    r = run_example("team_drive.py", "--tiny", "--scene", "apartment:0", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "3 robots x" in r.stdout
    for i in range(3):
        ok, anim = cv2.imreadanimation(str(tmp_path / f"robot{i}.gif"))
        assert ok and 2 <= len(anim.frames) <= 6
        h, w = anim.frames[0].shape[:2]
        assert h == 48 and w > 48  # the view beside the map
    assert cv2.imread(str(tmp_path / "trace.png")) is not None


def test_team_drive_bad_scene_exits_2(tmp_path):
    r = run_example("team_drive.py", "--tiny", "--scene", "castle:1", "--out", str(tmp_path))
    assert r.returncode == 2 and r.stderr.startswith("error: scene: 'castle:1'") and "Traceback" not in r.stderr


def test_custom_queries_are_a_valid_dataset(tmp_path, cli):
    from covpr_sim.records import read_manifest, read_split

    out = tmp_path / "custom"
    r = run_example("custom_queries.py", "--tiny", "--out", str(out))
    assert r.returncode == 0, r.stderr
    v = cli("covpr-sim", "validate", str(out))
    assert v.returncode == 0, v.stdout + v.stderr
    db, groups = read_split(out, "test")
    assert read_manifest(out).counts["test"]["queries"] == len(groups) == 3 and len(db) == 12
    for g in groups:
        assert len(g.agents) == 3 and any(g.sees[0][1:])  # the script's rule: the ego sees a collaborator
        assert all(1.0 <= d <= 3.0 for d in g.distance_m)


@pytest.mark.parametrize("example", ["custom_queries.py", "team_drive.py"])
def test_examples_give_one_line_and_exit_2_for_a_scan_that_is_no_interior(tmp_path, example):
    from scan_meshes import ball

    ball().export(tmp_path / "ball.glb")  # a SpecError (ImplausibleFloor), not a SimulatorError
    out = tmp_path / "out"
    r = run_example(example, "--tiny", "--scene", str(tmp_path / "ball.glb"), "--out", str(out))
    err = r.stderr.strip()
    assert r.returncode == 2 and err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    assert "is this an interior scan?" in err and not out.exists()  # nothing created for a failed start
    (out / "x").parent.mkdir()
    (out / "x").write_text("")
    r = run_example("custom_queries.py", "--tiny", "--scene", str(tmp_path / "ball.glb"), "--out", str(out))
    assert r.returncode == 2 and r.stderr.startswith("error: --out:") and "Traceback" not in r.stderr


def test_custom_queries_take_a_scan(tmp_path, cli):
    from scan_meshes import two_level_hall

    from covpr_sim.records import read_manifest

    two_level_hall().export(tmp_path / "hall.obj")
    out = tmp_path / "custom"
    r = run_example("custom_queries.py", "--tiny", "--scene", str(tmp_path / "hall.obj"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert cli("covpr-sim", "validate", str(out)).returncode == 0  # cameras on the floor under them included
    scenes = read_manifest(out).spec["scenes"]
    assert scenes["family"] == "mesh" and scenes["meshes"] == ["hall.obj"]  # no machine path in the manifest


def test_simulator_benchmark_writes_its_json(tmp_path):
    out = tmp_path / "fps.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "simulator_fps.py"), "--scene", "apartment:0",
                        "--size", "32", "--rounds", "1", "--frames", "2", "--json", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["benchmark"] == "simulator_fps" and "cores" in res["machine"]
    assert set(res["ratios"]) == {"observe_all_vs_bare", "observe_all_vs_bare_no_bodies"}
    assert all(v > 0 for v in (*res["ratios"].values(), *res["rates"].values()))
