"""Regression tests for reliability round 4 (issue 34), items 5-8 and two of item 9: NaN never produced or
used silently, the whole ImageNet sha256, one line instead of a traceback (a full disk inside torch.save,
bad weights files, a damaged log, a stray run record, scans beyond what memory allows), resume gaps (a
generate killed at its first write, a training killed at a top-level rename), int64 weights refused and
``Simulator(scan)``'s documented error type. Hostile files are built inside the tests; failures are injected
at the exact call (monkeypatching), never by timing."""

from __future__ import annotations

import errno
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_data import write_synthetic_dataset

from covpr.cli import main as covpr_main
from covpr.errors import UsageError

TINY_TRAIN = ["--set", "train.epochs=1", "--set", "train.kmeans_images=12", "--set", "train.kmeans_features_per_image=8",
              "--set", "train.max_queries_per_epoch=8", "--set", "data.val_fraction=0", "--set", "data.image_size=32",
              "--set", "train.margin=0.5", "--set", "train.num_threads=1", "--no-progress"]


def one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip().split("\r")[-1].strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def strict_json(text: str):
    """json.loads that refuses NaN and Infinity (what a strict JSON reader does)."""
    def refuse(name):
        raise ValueError(f"not JSON: {name}")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("syn"), scenes={"train": 2, "test": 1}, size=32,
                                   room_m=(4.0, 3.0), yaws=2, queries_per_scene=6)


@pytest.fixture(scope="module")
def trained(syn, tmp_path_factory):
    run = tmp_path_factory.mktemp("trained") / "run"
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN]) == 0
    return run


@pytest.fixture
def run_copy(trained, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(trained, out)
    return out


def _resume(syn, run, *extra):
    return covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN, "--set",
                       "train.epochs=2", "--resume", *extra])


def _torchvision_like(layer: str = "layer3") -> dict[str, torch.Tensor]:
    from covpr.models.backbone import ResNet18

    torch.manual_seed(0)
    return {k: v.clone() for k, v in ResNet18(layer).state_dict().items()}


# --- 5. NaN is never produced or used silently ------------------------------------------------------------


def test_a_loss_that_turns_nan_stops_training_with_the_epoch_and_step_and_keeps_the_log_json(
        syn, run_copy, capsys, monkeypatch):
    from covpr.training import trainer

    real = trainer.triplet_loss
    calls = []

    def diverging(*a, **k):  # the second step of the resumed epoch 2 diverges
        calls.append(1)
        loss = real(*a, **k)
        return loss * float("nan") if len(calls) == 2 else loss

    monkeypatch.setattr(trainer, "triplet_loss", diverging)
    assert _resume(syn, run_copy) == 2
    one_line_error(capsys, "training diverged at epoch 2, step 2", "the loss is nan", "last.pt holds epoch 1")
    ck = run_copy / "checkpoints"
    assert not (ck / "epoch_002.pt").exists() and not list(ck.glob("*.tmp"))
    from covpr.models.checkpoint import load_checkpoint
    assert load_checkpoint(ck / "last.pt").epoch == 1  # the last finite state is kept, resumable
    log = [strict_json(x) for x in (run_copy / "log.jsonl").read_text().splitlines()]  # still JSON: no bare NaN
    assert log[-1] == {"epoch": 2, "event": "diverged", "step": 2, "reason": "the loss is nan"}
    assert len([r for r in log if r["event"] == "step" and r["epoch"] == 2]) == 1


def test_weights_that_overflow_after_the_last_step_are_never_checkpointed(syn, run_copy, capsys, monkeypatch):
    from covpr.training import trainer

    real_step, real_loss = trainer.Trainer.step_on, trainer.triplet_loss

    def overflow(self, use, stats):  # an update that leaves an infinite weight
        rec = real_step(self, use, stats)
        with torch.no_grad():
            next(self.model.parameters()).fill_(float("inf"))
        return rec

    monkeypatch.setattr(trainer.Trainer, "step_on", overflow)  # every step's loss stays finite:
    monkeypatch.setattr(trainer, "triplet_loss", lambda *a, **k: torch.nan_to_num(real_loss(*a, **k), nan=0.5))
    assert _resume(syn, run_copy) == 2
    one_line_error(capsys, "training diverged at epoch 2", "hold NaN or infinite values")
    assert not (run_copy / "checkpoints/epoch_002.pt").exists()
    for line in (run_copy / "log.jsonl").read_text().splitlines():
        strict_json(line)


def test_a_weights_file_of_huge_values_stops_at_its_first_step_instead_of_training_nan(syn, tmp_path, capsys):
    state = {k: (torch.full_like(v, 1e30) if v.is_floating_point() else v) for k, v in _torchvision_like().items()}
    path = tmp_path / "huge.pth"
    torch.save(state, path)
    out = tmp_path / "run"
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(out), *TINY_TRAIN, "--set",
                       f"model.weights={path}"]) == 2  # was: exit 0, "trained", NaN checkpoints
    one_line_error(capsys, "training diverged at epoch 1, step 1", "no epoch was completed")
    assert not out.exists()  # nothing of a run that never completed an epoch is left


def test_k_means_refuses_non_finite_local_features(syn):
    from covpr.config import load_config
    from covpr.data.reader import open_split
    from covpr.data.torch_data import load_split_images
    from covpr.models.placenet import model_from_config
    from covpr.training.trainer import init_centroids

    cfg = load_config("smoke")
    model = model_from_config(cfg)
    real = model.local_features
    model.local_features = lambda x: real(x) * float("inf")  # what an overflowing backbone gives
    images = load_split_images(open_split(syn, "train"), 32).database
    with pytest.raises(UsageError, match="NaN or infinite local features"):
        init_centroids(model, images, cfg, np.random.default_rng(0))


def _huge_checkpoint(trained: Path, out: Path) -> Path:
    """The trained checkpoint with finite but huge convolution weights: every descriptor overflows."""
    d = torch.load(trained / "checkpoints/last.pt", weights_only=True)
    for k, v in d["model"].items():
        if k.endswith("conv1.weight"):
            v.mul_(1e30)
    path = out / "huge.pt"
    torch.save(d, path)
    return path


def test_eval_of_weights_that_give_non_finite_descriptors_is_one_line(syn, trained, tmp_path, capsys):
    path = _huge_checkpoint(trained, tmp_path)
    out = tmp_path / "eval"
    assert covpr_main(["eval", "--checkpoint", str(path), "--data", str(syn), "--methods", "single,srf",
                       "--out", str(out)]) == 2
    one_line_error(capsys, "huge.pt", "non-finite descriptors", "NaN or infinite")
    assert not out.exists()


def _descriptors(split, dim=16, seed=0):
    from covpr.evaluation.descriptors import Descriptors

    rng = np.random.default_rng(seed)
    unit = lambda x: (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)  # noqa: E731
    n_max = max(len(g.agents) for g in split.queries)
    valid = np.zeros((len(split.queries), n_max), bool)
    for i, g in enumerate(split.queries):
        valid[i, :len(g.agents)] = True
    agents = unit(rng.normal(size=(len(split.queries), n_max, dim))) * valid[..., None]
    return Descriptors(unit(rng.normal(size=(len(split.database), dim))), agents.astype(np.float32), valid)


def test_a_collaborators_nan_descriptor_is_dropped_by_every_fused_method(syn):
    from covpr.data.reader import open_split
    from covpr.evaluation.descriptors import Descriptors
    from covpr.evaluation.evaluate import evaluate_descriptors

    split = open_split(syn, "test")
    desc = _descriptors(split)
    assert desc.valid[:, 1].all()
    poisoned = desc.agents.copy()
    poisoned[0, 1] = np.nan  # one collaborator sends NaN, another +inf
    poisoned[2, 1, 3] = np.inf
    dropped_valid = desc.valid.copy()
    dropped_valid[[0, 2], 1] = False
    clean = desc.agents.copy()
    clean[[0, 2], 1] = 0.0
    methods = ["single", "avg", "reorder", "srf", "srf-cluster"]
    got = evaluate_descriptors(Descriptors(desc.database, poisoned, desc.valid), split, methods, num_clusters=4)
    want = evaluate_descriptors(Descriptors(desc.database, clean, dropped_valid), split, methods, num_clusters=4)
    assert got.recall == want.recall
    assert [r.top1_index for r in got.per_query] == [r.top1_index for r in want.per_query]


@pytest.mark.parametrize("method", ["avg", "srf", "srf-cluster", "srf-learned", "srf-range", "srf-tau"])
def test_fusion_treats_a_non_finite_collaborator_as_invalid(method):
    from covpr.models.fusion import INITIAL_GATE, fuse

    torch.manual_seed(0)
    ego = torch.nn.functional.normalize(torch.randn(3, 8), dim=1)
    coll = torch.nn.functional.normalize(torch.randn(3, 2, 8), dim=2)
    bad = coll.clone()
    bad[0, 0] = float("nan")
    bad[1, 1, 2] = float("-inf")
    valid = torch.ones(3, 2, dtype=torch.bool)
    valid[0, 0] = valid[1, 1] = False
    kw = {"num_clusters": 4, "gate": INITIAL_GATE, "keep": torch.ones(3, 2, dtype=torch.bool)}
    out = fuse(ego, bad, method, **kw)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, fuse(ego, coll, method, valid=valid, **kw))
    if method in ("srf-range", "srf-tau"):  # a gate that never opens is the single-agent descriptor
        shut = fuse(ego, bad, method, num_clusters=4, keep=torch.zeros(3, 2, dtype=torch.bool))
        torch.testing.assert_close(shut, ego)


def test_a_non_finite_ego_or_database_descriptor_is_refused_not_ranked(syn):
    from covpr.data.reader import open_split
    from covpr.evaluation.descriptors import Descriptors
    from covpr.evaluation.evaluate import evaluate_descriptors

    split = open_split(syn, "test")
    desc = _descriptors(split)
    db = desc.database.copy()
    db[1] = np.nan
    with pytest.raises(UsageError, match="1 of .* database descriptors hold NaN"):
        evaluate_descriptors(Descriptors(db, desc.agents, desc.valid), split, ["single"])
    agents = desc.agents.copy()
    agents[0, 0, 0] = np.inf
    with pytest.raises(UsageError, match="1 of .* ego descriptors"):
        evaluate_descriptors(Descriptors(desc.database, agents, desc.valid), split, ["srf"])


# --- 6. the ImageNet file is checked on its whole sha256 ------------------------------------------------


def test_the_imagenet_file_is_checked_on_its_whole_sha256(tmp_path, monkeypatch):
    from covpr.models import backbone

    assert backbone.IMAGENET_SHA256 == "f37072fd47e89c5e827621c5baffa7500819f7896bbacec160b1a16c560e07ec"
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    planted = Path(backbone.imagenet_weights_path())
    planted.parent.mkdir(parents=True)
    torch.save(_torchvision_like(), planted)
    # a file whose digest shares the published 8-digit prefix (what torch.hub's check compares) is refused
    forged = backbone.IMAGENET_SHA256[:8] + "0" * 56
    monkeypatch.setattr(backbone, "_sha256", lambda p: forged)
    with pytest.raises(UsageError, match=f"sha256 {forged}, expected the published {backbone.IMAGENET_SHA256}"):
        backbone.load_backbone_weights(backbone.ResNet18("layer3"), "imagenet")
    monkeypatch.setattr(backbone, "_sha256", lambda p: backbone.IMAGENET_SHA256)
    backbone.load_backbone_weights(backbone.ResNet18("layer3"), "imagenet")  # the real digest loads
    # a download is checked against the whole digest too
    planted.unlink()
    asked = {}

    def download(url, dst, hash_prefix=None, progress=True):
        asked["hash"] = hash_prefix
        raise RuntimeError("offline")

    monkeypatch.setattr(backbone.torch.hub, "download_url_to_file", download)
    with pytest.raises(UsageError, match="could not download"):
        backbone.load_backbone_weights(backbone.ResNet18("layer3"), "imagenet")
    assert asked["hash"] == backbone.IMAGENET_SHA256


# --- 7. one line instead of a traceback -------------------------------------------------------------------


class _FillingDisk(io.RawIOBase):
    """A file on a disk that fills after ``room`` bytes: each later write raises ENOSPC without a file name."""

    def __init__(self, room: int) -> None:
        self.room, self.pos = room, 0

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        n = len(memoryview(b).cast("B"))
        if self.pos + n > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.pos += n
        return n


@pytest.mark.parametrize("room", [0, 100, 700, 5000])
def test_a_disk_filling_inside_a_checkpoint_write_names_the_checkpoint(tmp_path, monkeypatch, room):
    """Handed such a file, torch.save raised ``RuntimeError: [enforce fail at inline_container.cc]`` for most
    fill points (an OSError for a few): the checkpoint is serialised in memory, so a full disk is always an
    OSError naming the checkpoint."""
    from covpr.training import checkpoint
    from covpr_sim.errors import os_error_line

    made = []

    def fake_open(path, mode="r", *a, **k):
        made.append(Path(path))
        Path(path).write_bytes(b"")  # the temporary file exists, as on a real disk
        return _FillingDisk(room)

    monkeypatch.setattr(checkpoint, "open", fake_open, raising=False)
    target = tmp_path / "last.pt"
    with pytest.raises(OSError) as e:
        checkpoint.save_checkpoint(target, None, torch.nn.Linear(64, 64), 1, 0.5, 1, [])
    assert os_error_line(e.value) == f"{target}: No space left on device"
    assert made and not any(p.exists() for p in made) and not target.exists()


def test_a_full_disk_inside_torch_save_during_training_is_one_line(syn, run_copy, capsys, monkeypatch):
    from covpr.training import checkpoint

    monkeypatch.setattr(checkpoint, "open", lambda *a, **k: _FillingDisk(1000), raising=False)
    assert _resume(syn, run_copy) == 2
    one_line_error(capsys, f"error: {run_copy / 'checkpoints' / 'epoch_002.pt'}: No space left on device")
    assert (run_copy / "checkpoints/last.pt").is_file()


@pytest.mark.parametrize("case,needle", [
    ("nan", "conv1.weight holds 1 NaN or infinite value"),
    ("inf_layer", "layer1.0.conv1.weight holds"),
    ("backbone_tensor", "holds 'backbone' = Tensor"),
    ("int64", "conv1.weight is stored as torch.int64"),
    ("bare_tensor", "holds a Tensor"),
])
def test_a_bad_weights_file_is_one_line(syn, tmp_path, capsys, case, needle):
    from covpr.models.backbone import ResNet18, load_backbone_weights

    state = _torchvision_like()
    if case == "nan":
        state["conv1.weight"][0, 0, 0, 0] = float("nan")
    elif case == "inf_layer":
        state["layer1.0.conv1.weight"].fill_(float("inf"))
    elif case == "backbone_tensor":
        state = {"backbone": torch.zeros(3)}
    elif case == "int64":  # would be cast silently to float and trained
        state["conv1.weight"] = (state["conv1.weight"] * 100).to(torch.int64)
    else:
        state = torch.zeros(3)
    path = tmp_path / "w.pth"
    torch.save(state, path)
    with pytest.raises(UsageError, match="model.weights"):
        load_backbone_weights(ResNet18("layer3"), str(path))
    out = tmp_path / "run"
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(out), *TINY_TRAIN, "--set",
                       f"model.weights={path}"]) == 2
    one_line_error(capsys, "model.weights", needle)
    assert not out.exists()


def test_a_wrapped_state_dict_still_loads(tmp_path):
    from covpr.models.backbone import ResNet18, load_backbone_weights

    state = _torchvision_like()
    for doc in ({"state_dict": state}, {"backbone": state, "meta": {"note": "x"}}):
        torch.save(doc, tmp_path / "w.pth")
        net = ResNet18("layer3")
        load_backbone_weights(net, str(tmp_path / "w.pth"))
        assert torch.equal(net.state_dict()["conv1.weight"], state["conv1.weight"])


@pytest.mark.parametrize("value", ['"x"', "0", "true", "2.5"])
def test_resume_refuses_a_damaged_world_size_in_the_log(syn, run_copy, capsys, value):
    lines = (run_copy / "log.jsonl").read_text().splitlines(keepends=True)
    lines.insert(1, f'{{"epoch": 0, "event": "distributed", "world_size": {value}}}\n')
    (run_copy / "log.jsonl").write_text("".join(lines))
    assert _resume(syn, run_copy) == 2
    one_line_error(capsys, "log.jsonl: record 2 (distributed): world_size must be an integer >= 1")


def test_bench_rebuild_names_a_run_record_it_did_not_write(tmp_path, capsys):
    folder = tmp_path / "merged"
    (folder / "runs").mkdir(parents=True)
    (folder / "per_query").mkdir()
    (folder / "runs/study_0.json").write_text("{}")
    (folder / "runs/study_x.json").write_text("{}")
    assert covpr_main(["bench", "rebuild", str(folder)]) == 2
    one_line_error(capsys, "runs/study_x.json", "study_<i>.json")


# --- 8. resume gaps ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("resume", [False, True])
def test_a_generate_killed_at_its_first_write_is_rerun_or_resumed(tmp_path, resume):
    from covpr_sim.generate import _clear_killed_before_stamp
    from covpr_sim.writer import SPEC_STAMP, folder_state, prepare_output

    out = tmp_path / "ds"
    (out / ".partial").mkdir(parents=True)
    (out / (SPEC_STAMP + ".tmp")).write_text("ab")  # killed before the stamp's rename: a torn temporary
    assert folder_state(out) == "foreign"  # what refused both the rerun and --resume
    _clear_killed_before_stamp(out)
    assert folder_state(out) == "empty" and out.is_dir()
    assert prepare_output(out, "f" * 64, resume) is False
    assert (out / SPEC_STAMP).read_text().strip() == "f" * 64
    # anything more than that stays refused: not a folder this writer left at its first write
    other = tmp_path / "other"
    (other / ".partial").mkdir(parents=True)
    (other / (SPEC_STAMP + ".tmp")).write_text("ab")
    (other / "notes.txt").write_text("mine")
    _clear_killed_before_stamp(other)
    assert (other / "notes.txt").is_file() and (other / (SPEC_STAMP + ".tmp")).is_file()


@pytest.mark.parametrize("left", [["config.toml.tmp"], ["config.toml", "log.jsonl", "metrics.json.tmp"],
                                  ["config.toml", "log.jsonl", "summary.json.tmp", "metrics.md.tmp"]])
def test_a_training_killed_at_a_top_level_rename_is_taken_over(syn, tmp_path, left):
    from covpr.training.trainer import killed_before_first_epoch

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for name in left:
        (run / name).write_text("x")
    assert killed_before_first_epoch(run)
    (run / "checkpoints/last.pt.tmp").write_bytes(b"x")
    assert killed_before_first_epoch(run)
    (run / "notes.tmp").write_text("mine")  # a temporary file covpr train does not write
    assert not killed_before_first_epoch(run)
    (run / "notes.tmp").unlink()
    (run / "evil.tmp").symlink_to(tmp_path)
    assert not killed_before_first_epoch(run)


def test_the_rerun_takes_over_a_training_killed_at_metrics_json_rename(syn, trained, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)  # epoch 1 written up to metrics.json's rename: no last.pt, no summary yet
    (run / "checkpoints/last.pt").unlink()
    (run / "summary.json").unlink()
    (run / "config.toml").rename(run / "config.toml.tmp")
    assert covpr_main(["train", "smoke", "--data", str(syn), "--out", str(run), *TINY_TRAIN]) == 0
    assert (run / "checkpoints/last.pt").is_file() and not list(run.glob("*.tmp"))


# --- 9. Simulator(scan)'s documented error type ------------------------------------------------------------


def test_simulator_raises_simulator_error_for_a_scan_it_cannot_load(tmp_path):
    from scan_meshes import ball

    import scenes
    from covpr_sim import Simulator
    from covpr_sim.records import CameraIntrinsics
    from covpr_sim.sim.errors import SimulatorError

    ball().export(tmp_path / "ball.glb")
    with pytest.raises(SimulatorError, match="ball.glb") as e:
        Simulator(str(tmp_path / "ball.glb"), camera=CameraIntrinsics(16, 16, 90.0))
    assert isinstance(e.value, scenes.SpecError)  # and still the loaders' type
    (tmp_path / "broken.obj").write_text("v 0 0 nan\n")
    with pytest.raises(SimulatorError):
        Simulator(str(tmp_path / "broken.obj"), camera=CameraIntrinsics(16, 16, 90.0))


# --- 7. scans within the caps fit in memory; beyond them, refused before allocating ------------------------


def _room_tris(width: float, depth: float, squares: float | None = None) -> np.ndarray:
    """(F, 3, 3) a room: four walls and a floor (two triangles, or ``squares`` m squares of two each)."""
    import trimesh
    from scan_meshes import box, walls

    parts = walls(width, depth, 3.0)
    if squares is None:
        parts.append(box([width, depth, 0.1], [0, 0, -0.05]))
    else:
        xs = np.arange(-width / 2, width / 2 + 1e-9, squares)
        ys = np.arange(-depth / 2, depth / 2 + 1e-9, squares)
        x, y = np.meshgrid(xs, ys)
        v = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
        i = np.arange(x.size).reshape(x.shape)
        a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
        parts.append(trimesh.Trimesh(v, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]),
                                     process=False))
    return trimesh.util.concatenate(parts).triangles.astype(np.float64)


def test_a_scan_too_large_for_memory_is_refused_before_allocating():
    """250 m x 250 m at 5 cm lay inside the old cap (40 M cells) and needed over 14 GiB; the cap is now what
    about 4 GiB holds, checked before any grid-sized array exists."""
    import tracemalloc

    import scenes
    from scenes.walkable import BYTES_PER_CELL, MAX_GRID_CELLS, analyse_walkable

    assert MAX_GRID_CELLS * BYTES_PER_CELL <= 4.2e9
    tris = _room_tris(250.0, 250.0)
    tracemalloc.start()
    try:
        with pytest.raises(scenes.SpecError, match=r"5006 x 5006 cells .* exceeds 6,000,000 cells .*at least 0\.11 m"):
            analyse_walkable(tris, resolution_m=0.05)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 2**20, peak  # refused before allocating: no grid-sized array was made


def test_sampling_and_rasterising_in_blocks_gives_the_same_floor(monkeypatch):
    from scenes import walkable

    tris = _room_tris(9.0, 7.0, squares=0.5)  # medium triangles: lattice samples, with duplicates per cell
    big = _room_tris(9.0, 7.0)  # two large floor triangles: rasterised
    want = [walkable.analyse_walkable(t) for t in (tris, big)]
    monkeypatch.setattr(walkable, "SAMPLE_BLOCK", 997)  # tiny blocks: many compactions and raster bands
    got = [walkable.analyse_walkable(t) for t in (tris, big)]
    for a, b in zip(want, got, strict=True):
        assert np.array_equal(a.free.free, b.free.free) and np.array_equal(a.walkable_cells, b.walkable_cells)
        assert np.array_equal(a.free.floor_z_m, b.free.floor_z_m, equal_nan=True)
        assert np.array_equal(a.ceiling_z_m, b.ceiling_z_m, equal_nan=True)
        assert (a.levels, a.storeys, a.dropped, a.open_fraction) == (b.levels, b.storeys, b.dropped, b.open_fraction)
    g = walkable._Grid(np.zeros(2), 0.05, (200, 200))
    flat = tris[np.abs(walkable._normals(tris)[0]) > walkable.NORMAL_UP]
    c1, z1 = walkable.surface_samples(flat, g)
    assert len(np.unique(c1 * 1000 + np.round(z1 * 100))) == len(c1)  # distinct: the duplicates were merged


def test_more_surface_samples_than_the_cap_is_one_line(monkeypatch):
    import scenes
    from scenes import walkable

    monkeypatch.setattr(walkable, "SAMPLE_BLOCK", 1000)
    monkeypatch.setattr(walkable, "MAX_SURFACE_SAMPLES", 5000)
    with pytest.raises(scenes.SpecError, match=r"room: its near-horizontal faces need more than 5,000 distinct"):
        walkable.analyse_walkable(_room_tris(9.0, 7.0, squares=0.5), name="room")


def test_a_scan_with_more_triangles_than_the_cap_is_refused_when_read(tmp_path, capsys, monkeypatch):
    import trimesh

    import scenes
    from covpr_sim.cli import main as sim_main
    from scenes import external

    path = tmp_path / "room.ply"
    trimesh.Trimesh(*_room_ply_arrays(_room_tris(9.0, 7.0, squares=0.5))).export(path)
    monkeypatch.setattr(external, "MAX_SCAN_TRIANGLES", 500)
    with pytest.raises(scenes.SpecError, match="more than 500 triangles"):
        external.load_external(path)
    assert sim_main(["scene", "--mesh", str(path), "--out", str(tmp_path / "s"), "--views", "0"]) == 2
    one_line_error(capsys, "room.ply", "more than 500 triangles", "decimate")
    assert not (tmp_path / "s").exists()


def _room_ply_arrays(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return tris.reshape(-1, 3), np.arange(len(tris) * 3).reshape(-1, 3)


def test_lighting_is_computed_in_blocks_with_the_same_values_and_bounded_memory(monkeypatch):
    import tracemalloc

    from covpr_sim.render import lighting

    rng = np.random.default_rng(0)
    p = rng.uniform(-20, 20, (10_000, 3))
    n = rng.normal(size=(10_000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    lights = [lighting.PointLight((float(x), float(y), 2.5)) for x in np.linspace(-19, 19, 25)
              for y in np.linspace(-19, 19, 20)]  # 500 lights without a zone, as a large scan gets
    lights.append(lighting.PointLight((0.0, 0.0, 2.5), zone=(-5.0, -5.0, 5.0, 5.0)))
    lit = lighting.Lighting(lights, double_sided=True)
    tracemalloc.start()
    try:
        whole = lit.irradiance(p, n)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 80 * 2**20, peak  # (V, U) at once held 10,000 x 500 x 41 bytes = 205 MB
    monkeypatch.setattr(lighting, "IRRADIANCE_BLOCK", 700_000)
    assert np.array_equal(lit.irradiance(p, n), whole)  # a vertex's value does not depend on its block
