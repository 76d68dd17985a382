"""The committed dataset specs are big enough for the statistics they feed (no generation, well under 5 s).

A building-level bootstrap needs many test buildings: ``gibson_like`` and ``heading`` draw their test split
from at least 12 apartments, ``sweep`` and ``team`` from at least 9 buildings; every condition of a study
(distance bin, heading bin, team size) gets at least 200 groups; the training spec has a ``val`` split of at
least 300 groups from at least 2 held-out buildings; no building (procedural layout seed) is shared between
splits or between specs; and every bench preset's dataset overrides still give a valid spec.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from covpr_sim.config_loader import load_toml
from covpr_sim.generate import queries_per_scene
from covpr_sim.records import derive_seed
from covpr_sim.spec import DatasetSpec, load_spec

REPO = Path(__file__).resolve().parent.parent
DATASETS = REPO / "datasets"

# spec -> (least test buildings, least test groups: no fewer than before the specs grew; team 200 per size)
MIN_TEST = {"gibson_like": (12, 279), "heading": (12, 1000), "sweep": (9, 3000), "team": (9, 800)}
MIN_PER_CONDITION = 200


def spec(name: str) -> DatasetSpec:
    return load_spec(DATASETS / f"{name}.toml")


def groups_per_condition(s: DatasetSpec, split: str, condition) -> Counter:
    """Groups of ``split`` per condition value, as the generator assigns them: a scene's groups are indexed
    from 0 and each condition cycles over that index (``queries_per_scene`` spreads them over scenes)."""
    counts: Counter = Counter()
    for n in queries_per_scene(getattr(s.queries, split), getattr(s.scenes, split)):
        counts.update(condition(s, q) for q in range(n))
    return counts


@pytest.mark.parametrize("name", sorted(MIN_TEST))
def test_test_split_spans_enough_buildings(name):
    s = spec(name)
    min_buildings, min_groups = MIN_TEST[name]
    assert s.scenes.test >= min_buildings, f"{name}: {s.scenes.test} test buildings"
    assert s.queries.test >= min_groups, f"{name}: {s.queries.test} test groups"
    assert min(queries_per_scene(s.queries.test, s.scenes.test)) > 0, f"{name}: a test building, no groups"


@pytest.mark.parametrize("name, condition", [
    ("team", lambda s, q: s.robots.team_size[q % len(s.robots.team_size)]),
    ("sweep", lambda s, q: s.queries.distance_range(q)[1]),
    ("heading", lambda s, q: s.queries.heading_bin(q)),
])
def test_every_condition_has_enough_groups(name, condition):
    s = spec(name)
    counts = groups_per_condition(s, "test", condition)
    expected = {"team": set(s.robots.team_size), "sweep": set(s.queries.distance_bins_m),
                "heading": set(s.queries.heading_bins_deg)}[name]
    assert set(counts) == expected and len(expected) > 1
    assert min(counts.values()) >= MIN_PER_CONDITION, f"{name}: {dict(sorted(counts.items()))}"
    if name == "team":
        assert sum(counts.values()) >= MIN_PER_CONDITION * 4


def test_training_specs_have_a_held_out_val_split():
    names = [p.stem for p in sorted(DATASETS.glob("*.toml")) if p.stem != "tiny"]  # tiny: the tests' own data
    trained = [n for n in names if spec(n).scenes.train]
    assert "gibson_like" in trained
    for name in trained:
        s = spec(name)
        assert s.scenes.val >= 2 and s.queries.val >= 300, f"{name}: val {s.scenes.val} / {s.queries.val}"
        assert min(queries_per_scene(s.queries.val, s.scenes.val)) > 0, f"{name}: a val building, no groups"


def test_no_building_is_shared_between_splits_or_specs():
    """Splits are disjoint by scene id and each procedural layout is seeded by (spec seed, scene id), as
    ``covpr_sim.scene_asset.build_scene_asset`` does: no two scenes of the committed specs (tiny included) get
    the same family and layout seed."""
    seen: dict[tuple[str, int], str] = {}
    for p in sorted(DATASETS.glob("*.toml")):
        s = load_spec(p)
        ids = s.scene_ids()
        assert sum(len(v) for v in ids.values()) == len(set().union(*ids.values())), p.name
        if s.scenes.family == "mesh":
            continue
        for scene_ids in ids.values():
            for sid in scene_ids:
                key = (s.scenes.family, derive_seed(s.seed, sid, "layout"))
                assert key not in seen, f"{p.stem} {sid} is the building of {seen[key]}"
                seen[key] = f"{p.stem} {sid}"


def flatten(d: dict, prefix: str = "") -> list[str]:
    """A preset's nested ``[datasets.<role>.set]`` table -> the ``a.b=value`` overrides the bench applies."""
    out = []
    for k, v in d.items():
        out += flatten(v, f"{prefix}{k}.") if isinstance(v, dict) and v else [f"{prefix}{k}={json.dumps(v)}"]
    return out


@pytest.mark.parametrize("preset", ["smoke", "cpu", "paper"])
def test_bench_preset_dataset_overrides_give_valid_specs(preset):
    """What the bench's data stage loads (a committed spec + the preset's ``[datasets.<role>.set]``) is a
    valid spec, e.g. a preset that drops the val scenes must drop the val queries too; every training set
    it derives keeps a val split (otherwise the trainer would hold training scenes out instead)."""
    tables = load_toml(REPO / "covpr" / "configs" / f"bench_{preset}.toml", "bench preset")["datasets"]
    assert "gibson_like" in tables
    for role, entry in tables.items():
        if not entry.get("spec") or entry.get("path"):
            continue
        s = load_spec(DATASETS / f"{entry['spec']}.toml", flatten(entry.get("set", {})))
        if s.scenes.train:
            assert s.scenes.val >= 1 and s.queries.val > 0, f"{preset} {role}: training data, no val split"
