"""docs/scans_walkthrough.md runs as written (issue 25, item 5): every ``covpr-sim`` / ``covpr`` command of
its bash blocks, taken from the page itself and run in its order, on datasets/scan_example.toml with the
example halls (two levels each) that the test builds itself, each command with tiny-size flags added
(32 px, a handful of query groups, one short epoch; argparse keeps the last value of a repeated flag). Each
step's exit code and outputs are checked: the scene line, a dataset whose cameras stand on both levels and
that validate (and --rerender) accept, a preview showing database images, two trained runs, an evaluation,
and a benchmark of the dataset alone that names it in its report."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
import shutil
from pathlib import Path

import cv2
import pytest

from covpr.cli import main as covpr_main
from covpr_sim.cli import main as sim_main

pytestmark = [pytest.mark.gl, pytest.mark.e2e]
REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "scans_walkthrough.md"

TRAIN_TINY = ["data.image_size=32", "model.num_clusters=8", "train.epochs=1", "train.max_queries_per_epoch=4",
              "train.kmeans_images=12", "train.kmeans_features_per_image=8", "train.neg_pool_size=30",
              "train.num_negatives=2"]  # one step of 4 queries
TINY = {  # what the test adds to each documented command (last value of a flag wins)
    "scene": ["--views", "2"],
    "generate": ["--workers", "1", "--no-progress"] + [a for s in (
        "camera.width=32", "camera.height=32", "queries.train=8", "queries.val=4", "queries.test=6",
        "database.spacing_m=2.0", "database.headings=2") for a in ("--set", s)],
    "validate": [],
    "preview": ["--groups", "3"],
    "train": ["--no-progress"] + [a for s in TRAIN_TINY for a in ("--set", s)],
    "eval": [],
    "bench": ["--no-progress"] + [a for s in (
        "bench.seeds=[0]", 'bench.fusions=["srf"]', 'bench.methods=["single", "avg", "reorder", "srf"]',
        "bench.equal_training=false", "bench.quality_curve=false", "bench.gem_fusions=[]", "bench.share=[]",
        "bench.bootstrap=100", "bench.qualitative=2", "bench.failures=2", "fusion_training.train.epochs=1",
        *[f"training.{t}" for t in TRAIN_TINY]) for a in ("--set", s)],
}


def doc_commands() -> list[list[str]]:
    """The command lines of the page's bash blocks, in order (comments and blank lines left out)."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            if line and not line.startswith("#"):
                out.append(shlex.split(line))
    return out


def example_scans_module():
    spec = importlib.util.spec_from_file_location("example_scans", REPO / "scripts" / "example_scans.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_page_lists_the_whole_path_and_the_committed_scans_are_the_scripts():
    cmds = doc_commands()
    assert all(c[0] in ("covpr-sim", "covpr") for c in cmds), cmds  # every line is a command the test runs
    steps = [c[1] for c in cmds]
    assert steps == ["scene", "generate", "validate", "validate", "preview", "train", "train", "eval", "bench"]
    assert any("--rerender" in c for c in cmds) and "--only" in cmds[-1]
    assert "train.fusion=srf" in cmds[6]
    from covpr_sim.spec import load_spec

    spec = load_spec(REPO / "datasets" / "scan_example.toml")
    assert spec.scenes.family == "mesh" and all(not m.startswith("/") for m in spec.scenes.meshes)
    for p in example_scans_module().HALLS:  # the committed example scans are what the script writes
        name = p[0]
        assert (REPO / "datasets" / "scans" / f"{name}.obj").is_file()


def test_committed_example_scans_match_the_script(tmp_path):
    built = example_scans_module().write_examples(tmp_path)
    for obj in built:
        for f in (obj, obj.with_suffix(".mtl")):
            assert f.read_bytes() == (REPO / "datasets" / "scans" / f.name).read_bytes(), f.name


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    rc = (sim_main if argv[0] == "covpr-sim" else covpr_main)(argv[1:] + TINY[argv[1]])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.slow  # about 15 s: runs in `make test-scale` (CI runs it too), keeping `make test` under 5 minutes
def test_the_walkthrough_runs_at_tiny_size(tmp_path, monkeypatch, capsys):
    from covpr_sim.preview import nearest_database
    from covpr_sim.records import read_manifest, read_split, resolve_in

    (tmp_path / "datasets").mkdir()
    shutil.copy(REPO / "datasets" / "scan_example.toml", tmp_path / "datasets")
    example_scans_module().write_examples(tmp_path / "datasets" / "scans")  # the test's own meshes
    monkeypatch.chdir(tmp_path)
    cmds = iter(doc_commands())

    # 1. the scene check: one line, both levels of the hall found
    rc, out, err = _run(next(cmds), capsys)
    assert rc == 0, err
    assert out.count("\n") == 1 and "floor: storey 0 of 1" in out and "+1.00 m:" in out, out
    assert all((tmp_path / "out" / "scan_check" / f).is_file() for f in ("topdown.png", "views.png", "scene.json"))

    # 2. generate
    rc, out, err = _run(next(cmds), capsys)
    assert rc == 0, err
    data = tmp_path / "data" / "my_scans"
    m = read_manifest(data)
    assert m.name == "my_scans" and m.spec["scenes"]["meshes"][0] == "scans/hall_a.obj"
    assert {s: c["queries"] for s, c in m.counts.items()} == {"train": 8, "val": 4, "test": 6}
    db, _ = read_split(data, "train")
    halls = {f"train_00{k}": h for k, h in enumerate(example_scans_module().HALLS[:2])}  # hall_a, hall_b
    on = {"floor": 0, "platform": 0}
    for f in db:  # every camera 1 m above the floor under it: on the platform beyond the stairs, none under it
        _, _, _, top, _ = halls[f.scene_id]
        stairs_end = (round(top / 0.2) - 1) * 0.3
        if f.pose.x_m > stairs_end + 0.05:
            assert f.pose.z_m == pytest.approx(top + 1.0, abs=1e-3), (f.frame_id, f.pose)
            on["platform"] += 1
        elif f.pose.x_m < -0.05:
            assert f.pose.z_m == pytest.approx(1.0, abs=1e-3), (f.frame_id, f.pose)
            on["floor"] += 1
        depth_m = cv2.imread(str(resolve_in(data, f.depth)), cv2.IMREAD_UNCHANGED) / 1000.0
        assert (depth_m > 0.1).all(), (f.frame_id, f.pose)  # a closed hall: every pixel hits, nothing at the lens
    assert on["floor"] and on["platform"], on

    # 3. validate, then validate --rerender
    for needle in ("is complete and intact", "re-rendered"):
        rc, out, err = _run(next(cmds), capsys)
        assert rc == 0 and needle in out, out + err

    # 4. the preview shows the database image nearest to the first group's ego view
    rc, out, err = _run(next(cmds), capsys)
    assert rc == 0, err
    montage = cv2.imread(str(tmp_path / "out" / "my_scans_preview.png"), cv2.IMREAD_COLOR)
    db_test, groups = read_split(data, "test")
    first = nearest_database(db_test, groups[0].ego, float(m.spec["queries"]["positive_radius_m"]))[0]
    tile = cv2.resize(cv2.imread(str(resolve_in(data, first.rgb)), cv2.IMREAD_COLOR), (160, 160),
                      interpolation=cv2.INTER_NEAREST)[24:156, 4:156]  # inside the frame, below the label
    assert tile.std() > 5 and cv2.minMaxLoc(cv2.matchTemplate(montage, tile, cv2.TM_SQDIFF))[0] == 0

    # 5. train the single-agent model, then SRF from it
    rc, out, err = _run(next(cmds), capsys)
    assert rc == 0 and (tmp_path / "runs" / "my_single" / "checkpoints" / "best.pt").is_file(), err
    rc, out, err = _run(next(cmds), capsys)
    assert rc == 0, err
    log = (tmp_path / "runs" / "my_srf" / "log.jsonl").read_text()
    assert '"init_from"' in log and 'fusion = "srf"' in (tmp_path / "runs" / "my_srf" / "config.toml").read_text()

    # 6. evaluate every method the page names
    rc, out, err = _run(next(cmds), capsys)
    assert rc == 0, err
    metrics = json.loads((tmp_path / "runs" / "my_srf_eval" / "metrics.json").read_text())
    assert set(metrics["methods"]) == {"single", "avg", "reorder", "srf"} and metrics["num_queries"] == 6

    # 7. the benchmark on this dataset alone, named by its own name
    rc, out, err = _run(next(cmds), capsys)
    assert rc == 0, err
    assert out.startswith("recall@1 (my_scans test"), out
    study = tmp_path / "out" / "my_study"
    res = json.loads((study / "results.json").read_text())
    assert list(res["datasets"]) == ["gibson_like"] and res["datasets"]["gibson_like"]["name"] == "my_scans"
    assert "my_scans" in (study / "report.md").read_text()
    assert next(cmds, None) is None
