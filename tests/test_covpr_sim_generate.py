"""The dataset generator end to end on the tiny spec: format, placement, determinism, resume, validate."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from covpr_sim.records import MANIFEST_FILE, read_manifest, read_split

pytestmark = [pytest.mark.gl, pytest.mark.e2e]
REPO = Path(__file__).resolve().parents[1]
TINY = str(REPO / "datasets" / "tiny.toml")
# the smallest useful run: one test scene, a few groups, a coarse database
SMALL = ["--set", "scenes.train=0", "--set", "queries.train=0", "--set", "queries.test=4",
         "--set", "database.spacing_m=2.0", "--set", "database.headings=2"]


def tree_digest(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    out = tmp_path_factory.mktemp("tiny") / "ds"
    generate(load_spec(TINY), out, workers=1, progress=False)
    return out


def test_tiny_dataset_has_the_documented_layout_and_validates(tiny, cli):
    m = read_manifest(tiny)
    assert set(m.splits) == {"train", "test"}
    assert not set(m.splits["train"]) & set(m.splits["test"])  # scene-disjoint
    for split in m.splits:
        db, qs = read_split(tiny, split)
        assert len(db) == m.counts[split]["database"] > 0 and len(qs) == m.counts[split]["queries"] == 6
        assert {f.scene_id for f in db} <= set(m.splits[split]) and {g.scene_id for g in qs} <= set(m.splits[split])
        for g in qs:
            assert [a.agent for a in g.agents] == [0, 1]
            assert (tiny / g.agents[1].rgb).is_file() and g.agents[1].rgb.endswith("/a1.png")
    for sid in m.splits["test"]:
        for name in ("scene.json", "scene.glb", "free_space.npz"):
            assert (tiny / "scenes" / sid / name).is_file()
    text = (tiny / MANIFEST_FILE).read_text()
    assert str(tiny) not in text and "/tmp" not in text  # no machine paths
    r = cli("covpr-sim", "validate", str(tiny))
    assert r.returncode == 0, r.stderr


def test_placement_honours_distance_clearance_and_free_space(tiny):
    import scenes

    m = read_manifest(tiny)
    lo, hi = m.spec["queries"]["distance_m"]
    r = m.spec["robots"]["radius_m"]
    for split in m.splits:
        _, qs = read_split(tiny, split)
        for g in qs:
            grid = scenes.OccupancyGrid.load_npz(tiny / "scenes" / g.scene_id / "free_space.npz")
            xy = np.array([[a.pose.x_m, a.pose.y_m] for a in g.agents])
            assert grid.is_free(xy).all()
            d = math.hypot(*(xy[1] - xy[0]))
            assert lo - 1e-6 <= d <= hi + 1e-6 and d >= 2 * r
            assert g.distance_m[0] == pytest.approx(d, abs=1e-4)
            assert g.geodesic_m[0] >= d - 0.08  # a path is never much shorter than the straight line
            assert 0.0 <= g.overlap[0] <= 1.0


@pytest.mark.parametrize("visibility", ["visible", "occluded"])
def test_visibility_requirement_is_met_in_the_written_groups(tmp_path, visibility):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    spec = load_spec(TINY, SMALL[1::2] + [f'queries.visibility="{visibility}"', "queries.distance_m=[0.6, 4.0]",
                                          "appearance.occluder_prob=0.0"])
    generate(spec, tmp_path / "ds", progress=False)
    _, qs = read_split(tmp_path / "ds", "test")
    assert len(qs) == 4
    assert all(g.sees[0][1] == (visibility == "visible") for g in qs)


def test_workers_1_and_2_give_identical_trees(tmp_path):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    spec = load_spec(TINY, SMALL[1::2])
    generate(spec, tmp_path / "w1", workers=1, progress=False)
    generate(spec, tmp_path / "w2", workers=2, progress=False)
    assert tree_digest(tmp_path / "w1") == tree_digest(tmp_path / "w2")


@pytest.mark.slow  # long: runs in `make test-scale` (CI runs it too), keeping `make test` short
def test_killed_run_resumed_equals_clean_run(tmp_path, cli):
    args = [TINY, *SMALL, "--set", "queries.test=12", "--quiet"]
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    assert cli("covpr-sim", "generate", *args, "--out", str(clean)).returncode == 0
    proc = subprocess.Popen([sys.executable, "-m", "covpr_sim.cli", "generate", *args, "--out", str(killed)],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    partial = killed / ".partial"
    while time.time() < deadline and proc.poll() is None:
        if partial.exists() and len(list(partial.rglob("q_*.json"))) >= 1:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / MANIFEST_FILE).exists(), "the run finished before it could be killed"
    r = cli("covpr-sim", "generate", *args, "--out", str(killed))
    assert r.returncode == 2 and "--resume" in r.stderr  # a non-empty folder needs --resume
    r = cli("covpr-sim", "generate", *args, "--out", str(killed), "--resume")
    assert r.returncode == 0, r.stderr
    assert tree_digest(clean) == tree_digest(killed)


def test_validate_catches_corrupted_and_missing_images(tiny, tmp_path, cli):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny, ds)
    _, qs = read_split(ds, "test")
    victim = ds / qs[0].agents[1].rgb
    victim.write_bytes(victim.read_bytes()[:-20])
    (ds / qs[1].agents[0].rgb).unlink()
    r = cli("covpr-sim", "validate", str(ds))
    assert r.returncode == 1
    assert "sha256" in r.stderr and "missing" in r.stderr


def test_validate_reports_incomplete_dataset(tmp_path, cli):
    (tmp_path / "x.png").write_bytes(b"")
    r = cli("covpr-sim", "validate", str(tmp_path))
    assert r.returncode == 1 and "incomplete" in r.stderr


@pytest.mark.parametrize(
    "override,needle",
    [
        ("queries.bogus=1", "queries.bogus"),
        ("queries.distance_m=[-1.0, 2.0]", "queries.distance_m"),
        ("robots.team_size=0", "robots.team_size"),
        ("camera.hfov_deg=0", "hfov_deg"),
        ("camera.hfov_deg=180", "hfov_deg"),
        ('scenes.family="mesh"', "scenes.meshes"),
        ("queries.distance_m=[40.0, 45.0]", "queries.distance_m"),
    ],
)
def test_bad_spec_exits_2_naming_the_key(tmp_path, cli, override, needle):
    args = ["generate", TINY, "--out", str(tmp_path / "ds"), "--set", override, "--quiet"]
    if override.startswith("scenes.family"):
        args += ["--set", 'scenes.meshes=["missing.glb", "missing2.glb"]']
    r = cli("covpr-sim", *args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "ds" / MANIFEST_FILE).exists()


def test_export_vg_and_preview(tiny, tmp_path, cli):
    r = cli("covpr-sim", "export", str(tiny), "--format", "vg", "--out", str(tmp_path / "vg"))
    assert r.returncode == 0, r.stderr
    names = list((tmp_path / "vg" / "images" / "test" / "queries").glob("*.jpg"))
    assert len(names) == 6
    east, north = (float(v) for v in names[0].name.split("@")[1:3])
    assert math.isfinite(east) and math.isfinite(north)
    r = cli("covpr-sim", "preview", str(tiny), "--out", str(tmp_path / "m.png"))
    assert r.returncode == 0, r.stderr
    import cv2

    img = cv2.imread(str(tmp_path / "m.png"))
    assert img is not None and img.shape[0] > 100 and img.std() > 5


def test_manifest_is_canonical_json(tiny):
    data = json.loads((tiny / MANIFEST_FILE).read_text())
    assert data["format_version"] == 1 and "spec_sha256" in data
    assert all(not os.path.isabs(p) and ".." not in p for p in data["files"])


def test_geodesic_distance_shared_heading_and_trajectory_database(tmp_path):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    sets = SMALL[1::2] + ['queries.measure="geodesic"', 'queries.heading="shared"', "queries.distance_m=[1.0, 3.0]",
                          'database.mode="trajectory"', "database.trajectories=2", "database.trajectory_length_m=8.0"]
    generate(load_spec(TINY, sets), tmp_path / "ds", progress=False)
    db, qs = read_split(tmp_path / "ds", "test")
    assert 2 <= len(db) <= 2 * (8 // 2 + 2)  # poses every 2 m along two 8 m paths
    steps = [math.hypot(b.pose.x_m - a.pose.x_m, b.pose.y_m - a.pose.y_m) for a, b in zip(db, db[1:], strict=False)]
    assert min(steps) > 0.5  # spaced along the path, not stacked
    for g in qs:
        assert 1.0 - 1e-6 <= g.geodesic_m[0] <= 3.0 + 1e-6
        assert g.distance_m[0] <= g.geodesic_m[0] + 0.08



def test_dataset_from_an_external_scan(tmp_path):
    """A Y-up GLB written here (a room with a pillar, floor at y = 0.5) becomes a scene like a generated one."""
    import trimesh

    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    room = trimesh.creation.box([8.0, 6.0, 3.0])
    room.invert()
    room.apply_translation([0, 0, 1.5])
    pillar = trimesh.creation.box([1.0, 1.0, 3.0])
    pillar.apply_translation([1.5, 0.0, 1.5])
    mesh = trimesh.util.concatenate([room, pillar])
    mesh.visual.face_colors = [180, 160, 140, 255]
    mesh.apply_translation([0, 0, 0.5])  # the scan's floor is not at 0
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # Z-up -> Y-up
    mesh.export(tmp_path / "scan.glb")
    spec_file = tmp_path / "scan.toml"
    spec_file.write_text('[scenes]\nfamily = "mesh"\ntrain = 0\ntest = 1\nmeshes = ["scan.glb"]\nup_axis = "y"\n'
                         "[camera]\nwidth = 32\nheight = 32\n[queries]\ntrain = 0\ntest = 3\n"
                         "[database]\nspacing_m = 1.5\nheadings = 2\n")
    generate(load_spec(spec_file), tmp_path / "ds", mesh_base_dir=str(tmp_path), progress=False)
    db, qs = read_split(tmp_path / "ds", "test")
    assert len(qs) == 3 and len(db) > 4
    xy = np.array([[f.pose.x_m, f.pose.y_m] for f in db])
    assert not ((np.abs(xy[:, 0] - 1.5) < 0.5 + 0.25) & (np.abs(xy[:, 1]) < 0.5 + 0.25)).any()  # not in the pillar
    assert (np.abs(xy) < [4.0 - 0.25 + 0.06, 3.0 - 0.25 + 0.06]).all()  # inside the walls
    from covpr_sim.validate import validate

    assert validate(tmp_path / "ds") == []


def test_min_view_depth_holds_in_every_written_ego_depth_image(tmp_path):
    """Front views: with queries.min_view_depth_m every ego view's median depth, read back from the written
    16-bit depth PNG, is at least the bound, and condition.ego_view_depth_m records that median."""
    from covpr_sim.generate import generate
    from covpr_sim.imageio import read_depth
    from covpr_sim.spec import load_spec

    spec = load_spec(TINY, SMALL[1::2] + ["queries.min_view_depth_m=1.4", "queries.test=6"])
    generate(spec, tmp_path / "ds", progress=False)
    _, qs = read_split(tmp_path / "ds", "test")
    assert len(qs) == 6
    for g in qs:
        d = read_depth(tmp_path / "ds" / g.agents[0].depth)
        median = float(np.median(d[d > 0]))
        assert median >= 1.4 - 1e-3, (g.query_id, median)
        assert g.condition["ego_view_depth_m"] == pytest.approx(median, abs=2e-3)
        assert isinstance(g.condition.get("same_room", True), bool)


def test_heading_bins_label_and_turn_the_collaborator(tmp_path):
    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    spec = load_spec(TINY, SMALL[1::2] + ["queries.heading_bins_deg=[0, 90, 180]", "queries.test=6",
                                          "queries.heading_bin_halfwidth_deg=5"])
    generate(spec, tmp_path / "ds", progress=False)
    _, qs = read_split(tmp_path / "ds", "test")
    assert [g.condition["heading_bin_deg"] for g in qs] == [0, 90, 180, 0, 90, 180]
    for g in qs:
        turn = abs(math.degrees(math.remainder(g.agents[1].pose.yaw_rad - g.agents[0].pose.yaw_rad, 2 * math.pi)))
        assert abs(turn - g.condition["heading_bin_deg"]) <= 5 + 1e-3, (g.query_id, turn)
