"""Descriptor compression for what collaborators share: the grammar, PCA against numpy's SVD, exact bytes
per message and decode error bounds of each code, the split-level entry point and the link budget."""

import math

import numpy as np
import pytest

from covpr.errors import UsageError
from covpr.evaluation.compression import (
    compress_collaborators,
    fit_codec,
    fit_codecs,
    fit_pca,
    link_budget,
    message_bytes,
    parse_share,
    team_budget,
)
from covpr.evaluation.descriptors import Descriptors


def unit_rows(m, d, seed=0, rank=None):
    """(M, D) unit rows; with ``rank`` they lie near one fixed rank-``rank`` subspace (whatever the seed), as
    real descriptors do."""
    rng = np.random.default_rng(seed)
    if rank is None:
        x = rng.standard_normal((m, d))
    else:
        basis = np.random.default_rng(1000 + rank).standard_normal((rank, d))
        x = rng.standard_normal((m, rank)) * np.linspace(3, 1, rank) @ basis
        x += 0.05 * rng.standard_normal((m, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("text, dim, code, ego", [
    ("none", None, "fp32", False), ("fp16", None, "fp16", False), ("int8", None, "int8", False),
    ("pca256", 256, "fp32", False), ("pca256-int8", 256, "int8", False), ("PCA1024-fp16", 1024, "fp16", False),
    ("pca64-sign", 64, "sign", False), ("pca256-int8+ego", 256, "int8", True), ("sign+ego", None, "sign", True),
])
def test_grammar(text, dim, code, ego):
    s = parse_share(text)
    assert (s.pca_dim, s.code, s.ego) == (dim, code, ego)


@pytest.mark.parametrize("bad", ["", "pca", "pca0-int8", "pca256-int4", "int9", "pca-256", "pca256int8",
                                 "none+ego", "pca256-int8+all"])
def test_grammar_rejects(bad):
    with pytest.raises(UsageError, match="--share"):
        parse_share(bad)


def test_pca_round_trip_error_equals_numpy_svd_optimum():
    x = unit_rows(60, 40, seed=1).astype(np.float64)  # more rows than columns: the scatter-matrix branch
    k = 12
    pca = fit_pca(x, k)
    rec = pca.reconstruct(pca.project(x))
    err = float(((rec - x) ** 2).sum())
    xc = x - x.mean(0)
    u, s, vh = np.linalg.svd(xc, full_matrices=False)
    optimum = float((s[k:] ** 2).sum())  # Eckart-Young: the best rank-k reconstruction error
    assert err == pytest.approx(optimum, rel=1e-4)
    # same subspace as numpy's, whitened coefficients have unit variance and are uncorrelated
    np.testing.assert_allclose(np.abs(pca.components @ vh[:k].T), np.eye(k), atol=1e-4)
    z = pca.project(x)
    np.testing.assert_allclose(np.cov(z, rowvar=False), np.eye(k), atol=1e-4)
    # fewer rows than columns (as a database of 16,384-d NetVLAD descriptors): the Gram-matrix branch
    wide = unit_rows(20, 50, seed=14).astype(np.float64)
    p2 = fit_pca(wide, 6)
    u2, s2, vh2 = np.linalg.svd(wide - wide.mean(0), full_matrices=False)
    assert float(((p2.reconstruct(p2.project(wide)) - wide) ** 2).sum()) == pytest.approx(float((s2[6:] ** 2).sum()),
                                                                                          rel=1e-4)
    np.testing.assert_allclose(np.abs(p2.components @ vh2[:6].T), np.eye(6), atol=1e-4)
    with pytest.raises(UsageError, match="at most 40"):
        fit_pca(x, 41)
    with pytest.raises(UsageError, match="20 training descriptors of dimension 40 give at most 19"):
        fit_pca(x[:20], 20)


def test_fit_codecs_shares_one_svd_with_the_same_result():
    train = unit_rows(80, 48, seed=12, rank=20)
    x = unit_rows(6, 48, seed=13, rank=20)
    many = fit_codecs(["pca20-int8", "pca8-sign", "fp16", "none"], train)
    for spec, codec in many.items():
        np.testing.assert_allclose(codec.roundtrip(x), fit_codec(spec, train).roundtrip(x), atol=1e-5)
        assert codec.bytes_per_message == fit_codec(spec, train).bytes_per_message


@pytest.mark.parametrize("spec, nbytes", [("none", 4 * 96), ("fp32", 4 * 96), ("fp16", 2 * 96), ("int8", 96),
                                          ("sign", 12), ("pca20", 80), ("pca20-fp16", 40), ("pca20-int8", 20),
                                          ("pca20-sign", 3), ("pca17-sign", 3)])
def test_bytes_per_message_are_the_encoded_bytes(spec, nbytes):
    train = unit_rows(80, 96, seed=2, rank=30)
    codec = fit_codec(spec, train)
    assert codec.bytes_per_message == nbytes
    msg = codec.encode(unit_rows(5, 96, seed=3, rank=30))
    assert msg.dtype == np.uint8 and msg.shape == (5, nbytes)


def test_fp16_error_bound():
    train = unit_rows(50, 64, seed=4)
    codec = fit_codec("fp16", train)
    x = unit_rows(7, 64, seed=5)
    z = codec.decode(codec.encode(x))  # renormalised: compare directions
    half = codec.encode(x).view("<f2").astype(np.float32)
    assert np.all(np.abs(half - x) <= np.abs(x) * 2.0 ** -11 + 2.0 ** -24)  # half's rounding (normal + subnormal)
    assert np.min((z * x).sum(1)) > 1 - 1e-6


def test_int8_error_bound_per_dimension():
    train = unit_rows(200, 32, seed=6, rank=10)
    codec = fit_codec("pca10-int8", train)
    z = codec.pca.project(train)
    q = codec.encode(train).view(np.int8).astype(np.float32)
    dec = q * codec.scale / 127.0
    assert np.all(np.abs(dec - z) <= codec.scale / 254.0 + 1e-6)  # inside the fitted range: half a step
    assert np.abs(q).max() == 127  # the scale is the training maximum
    # outside the fitted range values clip to +-127 (the bound does not hold there, by design)
    far = codec.encode(codec.pca.reconstruct(5 * codec.scale[None]))
    assert np.all(far.view(np.int8) == 127)


def test_sign_code_keeps_every_sign_and_has_the_gaussian_cosine():
    rng = np.random.default_rng(7)
    d = 4096
    train = rng.standard_normal((200, d)).astype(np.float32)
    codec = fit_codec("sign", train)
    x = rng.standard_normal((20, d)).astype(np.float32)
    dec = codec.decode(codec.encode(x))
    assert np.array_equal(dec > 0, x >= 0)
    cos = (dec * x).sum(1) / np.linalg.norm(x, axis=1)
    # for Gaussian coordinates E|x| / sqrt(E x^2) = sqrt(2 / pi): the cosine of x and sign(x)
    np.testing.assert_allclose(cos, math.sqrt(2 / math.pi), atol=0.02)


def test_decoded_descriptors_are_unit_and_close_for_mild_codes():
    train = unit_rows(300, 64, seed=8, rank=16)
    x = unit_rows(10, 64, seed=9, rank=16)
    for spec, min_cos in (("pca32", 0.99), ("pca32-fp16", 0.99), ("pca32-int8", 0.98), ("pca32-sign", 0.6)):
        dec = fit_codec(spec, train).roundtrip(x)
        np.testing.assert_allclose(np.linalg.norm(dec, axis=1), 1.0, atol=1e-5)
        assert np.min((dec * x).sum(1)) > min_cos, spec


def test_compress_collaborators_leaves_ego_database_and_padding():
    db = unit_rows(30, 48, seed=10, rank=12)
    agents = unit_rows(4 * 3, 48, seed=11, rank=12).reshape(4, 3, 48)
    valid = np.array([[True, True, True], [True, True, False], [True, False, False], [True, True, True]])
    agents[~valid] = 0
    desc = Descriptors(db, agents, valid)
    codec = fit_codec("pca8-int8", db)
    out = compress_collaborators(desc, codec)
    assert out.database is desc.database
    np.testing.assert_array_equal(out.agents[:, 0], agents[:, 0])  # the ego keeps its full descriptor
    np.testing.assert_array_equal(out.agents[~valid], 0)
    np.testing.assert_allclose(out.agents[valid & (np.arange(3) > 0)], codec.roundtrip(agents[:, 1:][valid[:, 1:]]))
    assert not np.allclose(out.agents[:, 1], agents[:, 1])
    both = compress_collaborators(desc, fit_codec("pca8-int8+ego", db))
    np.testing.assert_allclose(both.agents[:, 0], codec.roundtrip(agents[:, 0]))
    assert compress_collaborators(desc, fit_codec("none", db)) is desc
    assert compress_collaborators(desc, "none") is desc
    # a spec with the training database: fit here, the same result as the fitted codec
    np.testing.assert_array_equal(compress_collaborators(desc, "pca8-int8", db).agents, out.agents)
    with pytest.raises(ValueError, match="pass train_db"):
        compress_collaborators(desc, "pca8-int8")
    with pytest.raises(UsageError, match="fit on 48-d"):
        compress_collaborators(Descriptors(db[:, :40], agents[:, :, :40], valid), codec)


def test_team_budget():
    # 1 Mbit/s shared, 2 robots broadcasting 256-byte messages: 488.3 msg/s, 244 Hz each: fits 10 Hz
    b = team_budget(256, 2, 1e6, 10.0)
    assert b.messages_per_s == pytest.approx(1e6 / 2048) and b.per_robot_hz == pytest.approx(1e6 / 4096) and b.fits
    # a full 8192-d float32 NetVLAD descriptor (32 KiB) on the same link: 1.9 Hz each, far below 10 Hz
    full = team_budget(4 * 8192, 2, 1e6)
    assert full.per_robot_hz == pytest.approx(1e6 / (8 * 32768 * 2)) and not full.fits
    uni = team_budget(256, 4, 1e6, mode="unicast", overhead_bytes=28)
    assert uni.per_robot_hz == pytest.approx(1e6 / (8 * 284) / 12)
    with pytest.raises(ValueError, match="at least 2 robots"):
        team_budget(256, 1, 1e6)


def test_message_bytes_and_link_table():
    assert message_bytes("pca256-int8", 8192) == 256 and message_bytes("none", 8192) == 32768
    assert message_bytes("pca64-sign", 8192) == 8 and message_bytes("fp16", 100) == 200
    with pytest.raises(ValueError, match="more components"):
        message_bytes("pca4096", 256)
    rows = link_budget({"none": 32768, "pca256-int8": 256}, 1e6, 10.0, team_sizes=(2, 5))
    assert [r["spec"] for r in rows] == ["none", "pca256-int8"]
    assert rows[0]["2 robots: Hz each"] == pytest.approx(1.9, abs=0.05) and rows[0]["2 robots: fits 10 Hz"] == "no"
    assert rows[1]["5 robots: Hz each"] == pytest.approx(97.7, abs=0.05) and rows[1]["5 robots: fits 10 Hz"] == "yes"
    assert list(rows[0]) == list(rows[1])  # one header for the table


# --- covpr eval --share, on an untrained checkpoint (the codec needs no training) ------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from synthetic_data import write_synthetic_dataset

    from covpr.config import config_from_dict
    from covpr.models.placenet import model_from_config
    from covpr.training.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("share")
    data = write_synthetic_dataset(root / "data", scenes={"train": 1, "test": 1}, size=32, room_m=(3.0, 3.0),
                                   queries_per_scene=6)
    cfg = config_from_dict({"model": {"layer": "layer3", "num_clusters": 2}, "data": {"image_size": 32}})
    ckpt = root / "model.pt"
    save_checkpoint(ckpt, cfg, model_from_config(cfg), 0, 0.0, 0, [])
    return data, ckpt


def _eval(tiny, out, *extra):
    import json

    from covpr.cli import main

    data, ckpt = tiny
    rc = main(["eval", "--checkpoint", str(ckpt), "--data", str(data), "--methods", "single,avg,srf,reorder",
               "--out", str(out), *extra])
    return rc, (json.loads((out / "metrics.json").read_text()) if rc == 0 else None)


def test_eval_share_compresses_collaborators_only(tiny, tmp_path):
    _, full = _eval(tiny, tmp_path / "full")
    rc, m = _eval(tiny, tmp_path / "pca", "--share", "pca8-sign")
    assert rc == 0
    assert m["share"] == {"spec": "pca8-sign", "bytes_per_message": 1, "full_bytes": 4 * 512, "values": 8,
                          "code": "sign", "ego": "full", "fit_on": "train database of the same dataset"}
    assert m["methods"]["single"] == full["methods"]["single"]  # the ego keeps its full descriptor
    assert "pca8-sign (1 bytes per message)" in (tmp_path / "pca" / "metrics.md").read_text()
    rc, m = _eval(tiny, tmp_path / "none", "--share", "none")
    assert rc == 0 and m["methods"] == full["methods"] and m["share"]["bytes_per_message"] == 4 * 512


@pytest.mark.parametrize("share, message", [
    ("pca8-int4", "--share: cannot read 'pca8-int4'; expected none, CODE or pcaDIM[-CODE]"),
    ("pca4000", "--share pca4000: 4000 components asked for, but the train database"),
])
def test_eval_share_bad_input_exits_2(tiny, tmp_path, capsys, share, message):
    rc, _ = _eval(tiny, tmp_path / "bad", "--share", share)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and "\n" not in err


def test_eval_share_needs_a_train_split(tiny, tmp_path, capsys):
    from synthetic_data import write_synthetic_dataset

    from covpr.cli import main

    data = write_synthetic_dataset(tmp_path / "test_only", scenes={"test": 1}, size=32, room_m=(3.0, 3.0),
                                   queries_per_scene=4)
    rc = main(["eval", "--checkpoint", str(tiny[1]), "--data", str(data), "--out", str(tmp_path / "o"),
               "--methods", "single,srf", "--share", "pca8-int8"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "has no train split" in err and "\n" not in err
    # fp16 needs no fit, so no train split is needed
    assert main(["eval", "--checkpoint", str(tiny[1]), "--data", str(data), "--out", str(tmp_path / "o2"),
                 "--methods", "single,srf", "--share", "fp16"]) == 0
