"""``covpr bench --executor ray`` (stages as Ray tasks on a local cluster) gives the numbers of the local run,
on the smoke preset shrunk to seconds (32 px, one fusion, a tiny generated main dataset, synthetic test sets)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic_data import write_synthetic_dataset

from covpr.cli import main

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parents[1]
# keys that hold timings, machines or where the run was, not results
NOT_RESULTS = {"wall_s", "wall_time_s", "seconds", "images_per_s", "machine", "machines", "stages", "skipped"}


def smoke_overrides(tmp: Path) -> list[str]:
    syn = dict(size=32, grid_m=1.5, study_conditions=True)
    write_synthetic_dataset(tmp / "sweep", scenes={"test": 1}, queries_per_scene=10, max_collaborators=1,
                            max_distance_m=3.0, **syn)
    write_synthetic_dataset(tmp / "team", scenes={"test": 1}, queries_per_scene=8, max_collaborators=3,
                            max_distance_m=2.0, **syn)
    sets = {
        "bench.fusions": '["srf"]', "bench.methods": '["single", "reorder", "srf", "srf-cluster"]',
        "bench.gem_fusions": "[]", "bench.share": "[]", "bench.equal_training": "false", "bench.far_training": "false",
        "bench.bootstrap": "200", "bench.qualitative": "2", "bench.failures": "2", "bench.shown": "2",
        "bench.workers": "1",
        "training.data": "{image_size = 32}",
        "training.train": "{epochs = 1, max_queries_per_epoch = 8, kmeans_images = 20, kmeans_features_per_image = 8, "
                          "neg_pool_size = 50, num_negatives = 4, num_threads = 1}",
        "datasets.gibson_like.spec": json.dumps(str(REPO / "datasets" / "tiny.toml")),
        "datasets.gibson_like.set": "{depth = false, camera = {width = 32, height = 32}, queries = {train = 8, "
                                    "test = 6}, database = {spacing_m = 2.0}}",
        "datasets.sweep": f'{{path = {json.dumps(str(tmp / "sweep"))}}}',
        "datasets.team": f'{{path = {json.dumps(str(tmp / "team"))}}}',
        "datasets.heading.spec": '""', "datasets.gibson_far.spec": '""',
    }
    return [x for k, v in sets.items() for x in ("--set", f"{k}={v}")]


def results(path: Path):
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in NOT_RESULTS}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return strip(json.loads((path / "results.json").read_text()))


@pytest.mark.slow
def test_ray_stages_give_the_local_results(tmp_path, capsys):
    sets = smoke_overrides(tmp_path)
    local, ray = tmp_path / "local", tmp_path / "ray"
    assert main(["bench", "--preset", "smoke", "--out", str(local), "--no-progress", *sets]) == 0
    assert main(["bench", "--preset", "smoke", "--out", str(ray), "--no-progress", "--executor", "ray", *sets]) == 0
    err = capsys.readouterr().err
    assert "submitted to Ray" in err and "(Ray task)" in err
    a, b = results(local), results(ray)
    assert a["methods"] and a == b
    stamps = sorted(p.name for p in (ray / "stages").iterdir())
    assert stamps == sorted(p.name for p in (local / "stages").iterdir())
    # a rerun on the Ray path skips every stage, as a local rerun does
    assert main(["bench", "--preset", "smoke", "--out", str(ray), "--no-progress", "--executor", "ray", *sets]) == 0
    assert "submitted to Ray" not in capsys.readouterr().err
