"""The reader: manifest checks, escaping paths, ground truth from poses, aligned subsets; image cache."""

import json

import numpy as np
import pytest
from synthetic_data import write_synthetic_dataset

from covpr.data.ground_truth import training_targets, within_radius
from covpr.data.reader import open_split
from covpr.data.torch_data import load_split_images
from covpr_sim.records import RecordError, sha256_file


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("tiny"), scenes={"train": 2, "test": 1}, size=32,
                                   queries_per_scene=4, room_m=(3.0, 2.0), yaws=2)


def test_open_split_arrays_and_subsets(tiny):
    s = open_split(tiny, "train")
    assert len(s.database) == 2 * 3 * 2 * 2 and len(s.queries) == 8
    assert s.db_position.shape == (len(s.database), 3) and s.query_position.shape == (8, 3)
    np.testing.assert_allclose(s.query_position[3], s.queries[3].ego.pose.position)
    sub = s.take_queries(np.array([5, 1]))
    assert [q.query_id for q in sub.queries] == [s.queries[5].query_id, s.queries[1].query_id]
    np.testing.assert_array_equal(sub.query_position, s.query_position[[5, 1]])
    np.testing.assert_array_equal(sub.num_agents, s.num_agents[[5, 1]])
    one = s.take_scenes(("train_01",))
    assert {f.scene_id for f in one.database} == {"train_01"} and set(one.db_scene.tolist()) == {0}


def test_positives_come_from_poses_not_names(tiny):
    s = open_split(tiny, "train")
    pos = within_radius(s.query_position, s.query_scene, s.db_position, s.db_scene, 1.0)
    for q, p in enumerate(pos):
        d = np.linalg.norm(s.db_position - s.query_position[q], axis=1)
        expect = np.flatnonzero((d <= 1.0) & (s.db_scene == s.query_scene[q]))
        assert p.tolist() == expect.tolist()
    t = training_targets(s, 0.5, 1.0)
    for i, qi in enumerate(t.query_index):
        assert set(t.positives[i]) <= set(t.non_negatives[i])
        assert all(s.db_scene[j] == s.query_scene[qi] for j in t.non_negatives[i])


def test_image_cache(tiny):
    s = open_split(tiny, "test")
    im = load_split_images(s, 24)
    assert im.database.shape == (len(s.database), 3, 24, 24) and str(im.database.dtype) == "torch.uint8"
    assert int(im.agent_valid.sum()) == int(s.num_agents.sum())


def test_reader_rejects_bad_datasets(tiny, tmp_path):
    with pytest.raises(RecordError, match="missing or incomplete"):
        open_split(tmp_path, "train")
    with pytest.raises(RecordError, match="no split 'val'"):
        open_split(tiny, "val")
    m = json.loads((tiny / "manifest.json").read_text())
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text(json.dumps({**m, "format_version": 99}))
    with pytest.raises(RecordError, match="format_version"):
        open_split(bad, "train")
    (bad / "manifest.json").write_text(json.dumps({**m, "files": {"../evil": "0"}}))
    with pytest.raises(RecordError, match="escapes"):
        open_split(bad, "train")
    # a database line whose image path escapes the dataset folder (in a manifest that lists it faithfully)
    (bad / "train").mkdir()
    line = json.loads((tiny / "train" / "database.jsonl").read_text().splitlines()[0])
    line["rgb"] = "../../etc/passwd"
    (bad / "train" / "database.jsonl").write_text(json.dumps(line) + "\n")
    (bad / "train" / "queries.jsonl").write_text("")
    files = {**m["files"], **{f"train/{n}.jsonl": sha256_file(bad / "train" / f"{n}.jsonl")
                              for n in ("database", "queries")}}
    counts = {**m["counts"], "train": {**m["counts"]["train"], "database": 1, "queries": 0}}
    (bad / "manifest.json").write_text(json.dumps({**m, "files": files, "counts": counts}))
    with pytest.raises(RecordError, match="escapes"):
        open_split(bad, "train")
    # the same file without a faithful manifest: refused before any record is used, naming the file
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(RecordError, match="train/database.jsonl: sha256 differs"):
        open_split(bad, "train")
