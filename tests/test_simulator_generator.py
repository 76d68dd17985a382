"""One way to render a robot's view: the generator renders through ``render_view`` (as the Simulator does),
its bytes are those of the direct ``Renderer.render`` calls it made before, and a Simulator standing at a
dataset's poses sees the dataset's images.

Both datasets are generated here, in this run, from ``datasets/tiny.toml`` (its test split only: one scene
whose six groups include light changes, moved furniture, occluders and an unchanged group).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from covpr_sim.records import read_manifest, read_split

pytestmark = [pytest.mark.gl, pytest.mark.e2e]
TINY = str(Path(__file__).resolve().parents[1] / "datasets" / "tiny.toml")
TEST_SPLIT = ["scenes.train=0", "queries.train=0"]


def direct_render_view(renderer, poses, k, appearance=None, *, bodies=True, depth=True, ids=False):
    """The calls the generator made before ``render_view`` existed (commit 792e4f2), verbatim: database
    frames ``renderer.render(pose, depth=spec.depth)``; query agents with the other bodies, the occluders,
    the light scale and tint and the variant passed one by one."""
    assert not ids
    if appearance is None:  # a database frame
        assert len(poses) == 1 and k == 0
        return renderer.render(poses[0], depth=depth)
    others = [o for j, o in enumerate(poses) if j != k] if bodies else []
    return renderer.render(poses[k], robots=others, occluders=list(appearance.occluders),
                           light_scale=appearance.light_scale, light_tint=appearance.tint,
                           variant="moved" if appearance.moved else "default")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    from covpr_sim.generate import generate
    from covpr_sim.render import view
    from covpr_sim.spec import load_spec

    spec = load_spec(TINY, TEST_SPLIT)
    root = tmp_path_factory.mktemp("gen")
    generate(spec, root / "api", workers=1, progress=False)
    shared = view.render_view
    mp = pytest.MonkeyPatch()
    # database frames pass no appearance: tell them apart from query agents, which always pass one
    mp.setattr(view, "render_view", lambda r, poses, k, appearance=None, **kw: direct_render_view(
        r, poses, k, appearance, **kw))
    try:
        generate(spec, root / "direct", workers=1, progress=False)
    finally:
        mp.undo()
    assert view.render_view is shared
    return spec, root / "api", root / "direct"


def test_generator_bytes_are_unchanged_by_the_shared_render_view(datasets):
    _, api, direct = datasets
    a, b = read_manifest(api), read_manifest(direct)
    assert len(a.files) > 100 and a.files == b.files  # every image, record and scene file, by sha256
    _, groups = read_split(api, "test")
    cond = [g.condition for g in groups]
    assert any(c["moved"] for c in cond) and any(c["occluder"] for c in cond) and any(c["light_changed"] for c in cond)


def test_a_simulator_at_the_dataset_poses_sees_the_dataset_images(datasets):
    """Groups without a light change or occluders (whose tint and positions the records do not keep),
    moved furniture included: a Simulator with the spec's seed and appearance knobs builds the same moved
    variant as the generator."""
    from covpr_sim import Simulator
    from covpr_sim.imageio import depth_to_mm, read_depth, read_rgb
    from covpr_sim.scene_asset import build_scene_asset

    spec, api, _ = datasets
    db, groups = read_split(api, "test")
    plain = [g for g in groups if not (g.condition["occluder"] or g.condition["light_changed"])]
    assert any(g.condition["moved"] for g in plain) and not all(g.condition["moved"] for g in plain)
    asset = build_scene_asset(spec, "test_000", 0)
    intr = spec.camera.intrinsics
    with Simulator(asset, camera=intr, robots=2, seed=spec.seed, robot_radius_m=spec.robots.radius_m,
                   appearance=spec.appearance) as sim:
        for g in plain:
            sim.set_appearance()
            sim.set_poses([a.pose for a in g.agents])
            sim.set_appearance(moved=g.condition["moved"])
            for k, agent in enumerate(g.agents):
                obs = sim.observe(k)
                assert np.array_equal(obs.rgb, read_rgb(api / agent.rgb)), (g.query_id, k)
                assert np.array_equal(depth_to_mm(obs.depth_m), depth_to_mm(read_depth(api / agent.depth)))
                assert obs.sees == tuple(j for j in range(2) if g.sees[k][j])
    with Simulator(asset, camera=intr, robots=1, robot_radius_m=spec.robots.radius_m) as sim:
        for f in db[:3]:
            sim.robots[0].pose = f.pose
            assert np.array_equal(sim.observe(0).rgb, read_rgb(api / f.rgb))
