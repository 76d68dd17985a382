"""Generator speed-ups keep the bytes: the scene cache, scene-affinity scheduling, the lookahead thread
(the next scene built while this one renders) and the PNG encoder thread give the same tree as a cold run
(every unit in a fresh cache, no lookahead, files encoded inline); the scheduler runs every unit once,
follow-ups after their scene unit, resumed units not at all, with or without lookahead."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = str(REPO / "datasets" / "tiny.toml")
SMALL = ["scenes.train=0", "scenes.test=2", "queries.train=0", "queries.test=4", "database.spacing_m=2.0",
         "database.headings=2"]  # two scenes: the second is built on the lookahead thread


def tree_digest(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow  # long: runs in `make test-scale` (CI runs it too), keeping `make test` short
@pytest.mark.gl
@pytest.mark.e2e
def test_scene_cache_and_encoder_thread_equal_a_cold_run(tmp_path, monkeypatch):
    import covpr_sim.generate as gen
    from covpr_sim.spec import load_spec

    spec = load_spec(TINY, SMALL)
    gen.generate(spec, tmp_path / "warm", workers=1, progress=False)

    def inline_encoder(out, rel, encode, image):  # the encoder thread replaced by inline encoding
        class Done:
            def result(self):
                return gen._encode_and_write(out, rel, encode, image)
        return Done()

    real_entry = gen._worker_entry

    def cold_entry(*args):
        gen.release_cache()  # nothing kept from the previous unit: every unit builds its scene anew
        return real_entry(*args)

    real_affine = gen.run_affine

    def serial_affine(*args, ahead=None, **kw):  # no lookahead thread: each scene built when reached
        return real_affine(*args, **kw)

    monkeypatch.setattr(gen, "_worker_entry", cold_entry)
    monkeypatch.setattr(gen, "run_affine", serial_affine)
    monkeypatch.setattr(gen._ImageFiles, "put", lambda self, rel, enc, img: self.jobs.append(
        (rel, inline_encoder(self.out, rel, enc, img))))
    gen.generate(spec, tmp_path / "cold", workers=1, progress=False)
    warm, cold = tree_digest(tmp_path / "warm"), tree_digest(tmp_path / "cold")
    assert warm.keys() == cold.keys()
    assert [k for k in warm if warm[k] != cold[k]] == []


@dataclass(frozen=True)
class FakeUnit:
    unit_id: str
    scene_id: str
    kind: str


def _twice(x: int) -> int:
    return 2 * x


def _scene_units(n: int) -> list[FakeUnit]:
    return [FakeUnit(f"s{i}/scene", f"s{i}", "scene") for i in range(n)]


def _follow_ups(u: FakeUnit, r) -> list[FakeUnit]:
    return [FakeUnit(f"{u.scene_id}/r{k}", u.scene_id, "render") for k in range(3)] if u.kind == "scene" else []


@pytest.mark.parametrize("workers", [1, 2])
def test_scheduler_runs_every_unit_once_after_its_scene_unit(workers):
    from covpr_sim.scheduler import AffinityPool, run_affine

    done: list[str] = []
    cached = {"s1/scene": 0, "s2/r1": 0}  # resumed: s1's scene unit and one of s2's render units
    pool = AffinityPool(workers) if workers > 1 else None
    try:
        run_affine(_scene_units(4), _follow_ups, lambda u: (_twice, (len(done),)),
                   lambda u, r: done.append(u.unit_id), pool, lambda u: cached.get(u.unit_id))
    finally:
        if pool is not None:
            pool.shutdown()
    expected = {u.unit_id for s in _scene_units(4) for u in [s, *_follow_ups(s, None)]} - set(cached)
    assert sorted(done) == sorted(expected)  # every unit exactly once, resumed ones not at all
    for s in ("s0", "s2", "s3"):
        assert done.index(f"{s}/scene") < min(done.index(f"{s}/r{k}") for k in range(3) if f"{s}/r{k}" in done)
    if workers == 1:  # serial: scene by scene (each scene's units in one run), so one build per scene
        scenes = [d.split("/")[0] for d in done]
        blocks = [s for i, s in enumerate(scenes) if i == 0 or scenes[i - 1] != s]
        assert len(blocks) == len(set(blocks)) == 4


def _where(x: int) -> tuple[int, str]:
    import threading

    return x, threading.current_thread().name


def test_lookahead_runs_the_next_scene_unit_on_a_thread_and_keeps_the_order():
    """With ``ahead``, scene units after the first run on the helper thread, render units in the caller;
    ``done`` sees the same units in the same order as a plain serial run."""
    from covpr_sim.scheduler import run_affine

    runs = {}
    for ahead in (None, lambda u: u.kind == "scene"):
        done, where = [], {}

        def record(u, r, done=done, where=where):
            done.append(u.unit_id)
            where[u.unit_id] = r[1]

        run_affine(_scene_units(4), _follow_ups, lambda u: (_where, (0,)), record, None, ahead=ahead)
        runs[ahead is None] = done
        if ahead is not None:
            assert {where[f"s{i}/scene"] for i in range(1, 4)} == {"lookahead_0"}
            assert all(not name.startswith("lookahead") for uid, name in where.items() if "/r" in uid)
    assert runs[True] == runs[False]


def _fail_on_s2(unit_id: str) -> str:
    if unit_id == "s2/scene":
        raise RuntimeError("scene s2 cannot be built")
    return unit_id


def test_lookahead_error_propagates_and_stops_the_run():
    """A unit failing on the lookahead thread raises in the caller when its scene is reached; no later unit
    runs and the helper thread is gone."""
    import threading

    from covpr_sim.scheduler import run_affine

    done: list[str] = []
    with pytest.raises(RuntimeError, match="s2 cannot be built"):
        run_affine(_scene_units(4), _follow_ups, lambda u: (_fail_on_s2, (u.unit_id,)),
                   lambda u, r: done.append(r), None, ahead=lambda u: u.kind == "scene")
    assert "s2/scene" not in done and not any(d.startswith("s3") for d in done)
    assert {f"s1/r{k}" for k in range(3)} <= set(done)  # the scene before it finished first
    assert not [t for t in threading.enumerate() if t.name.startswith("lookahead")]
