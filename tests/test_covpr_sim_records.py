import json
import math

import pytest

from covpr_sim import records as R


def _frame(fid="f0", scene="s0", agent=0, rgb="train/database/s0/f0.png"):
    return R.Frame(fid, scene, agent, R.Pose(1.0, 2.0, 1.0, 0.5, 0.0), rgb, None)


def test_pose_frame_group_roundtrip_through_json():
    g = R.QueryGroup(
        "q0", "s0", (_frame("a0"), _frame("a1", agent=1)), (1.5,), (math.inf,),
        ((False, True), (False, False)), (0.25,), {"distance_bin_m": 2, "occluder": False},
    )
    back = R.QueryGroup.from_dict(json.loads(R.dumps(g.to_dict())))
    assert back == g
    assert back.geodesic_m == (math.inf,)
    assert json.loads(R.dumps(g.to_dict()))["geodesic_m"] == [None]


@pytest.mark.parametrize("path", ["/etc/passwd", "../x.png", "a/../../x.png", "C:/x.png", "a\\..\\x"])
def test_paths_escaping_the_dataset_are_rejected(path):
    with pytest.raises(R.RecordError):
        _frame(rgb=path)


def test_manifest_rejects_escaping_file_paths_and_unknown_version(tmp_path):
    good = dict(name="t", code_version="0", spec={}, spec_sha256="0", seed=1, splits={"train": ["a"]},
                counts={}, files={"train/x.png": "0"}, format_version=R.FORMAT_VERSION)
    (tmp_path / R.MANIFEST_FILE).write_text(json.dumps(good))
    assert R.read_manifest(tmp_path).splits == {"train": ("a",)}
    for bad in ({"files": {"../x": "0"}}, {"format_version": 99}, {"splits": {"train": ["a"], "test": ["a"]}}):
        (tmp_path / R.MANIFEST_FILE).write_text(json.dumps({**good, **bad}))
        with pytest.raises(R.RecordError):
            R.read_manifest(tmp_path)


def test_missing_manifest_means_incomplete(tmp_path):
    with pytest.raises(R.RecordError, match="incomplete"):
        R.read_manifest(tmp_path)


@pytest.mark.parametrize("hfov", [0.0, 180.0, -5.0, float("nan")])
def test_intrinsics_reject_bad_fov(hfov):
    with pytest.raises(R.RecordError, match="hfov_deg"):
        R.CameraIntrinsics(64, 64, hfov)


def test_intrinsics_focal_length():
    intr = R.CameraIntrinsics(200, 100, 90.0)
    assert intr.fx == pytest.approx(100.0)
    assert intr.vfov_deg == pytest.approx(2 * math.degrees(math.atan(0.5)))


def test_group_validates_shapes():
    with pytest.raises(R.RecordError, match="distance_m"):
        R.QueryGroup("q", "s0", (_frame(), _frame(agent=1)), (), (1.0,), ((0, 0), (0, 0)), (0.0,))
    with pytest.raises(R.RecordError, match="sees"):
        R.QueryGroup("q", "s0", (_frame(), _frame(agent=1)), (1.0,), (1.0,), ((0,),), (0.0,))


def test_derive_seed_is_stable_and_distinct():
    assert R.derive_seed(7, "train", 3) == R.derive_seed(7, "train", 3)
    assert len({R.derive_seed(7, "train", i) for i in range(100)}) == 100
    assert R.derive_seed(7, "x") != R.derive_seed(8, "x")
