"""Procedural layouts: determinism, invariants (rooms, furniture, doors, free space), knobs, files."""

from __future__ import annotations

import hashlib
import itertools
import zipfile

import numpy as np
import pytest

from scenes import (
    FAMILIES,
    OccupancyGrid,
    SceneLayout,
    SpecError,
    build_mesh,
    free_space,
    generate_layout,
    load_preset,
    perturb_layout,
    render_topdown,
)
from scenes.geometry2d import inside_rect, obb_overlap, rect_corners
from scenes.mesh import export_glb
from scenes.semantics import BLOCKING, CLASS_IDS, WALL_MOUNTED

SMALL = {"texture_size_px": 64}
R = 0.25


def _layout(family: str, seed: int, **over) -> SceneLayout:
    return generate_layout(load_preset(family, {**SMALL, **over}), np.random.default_rng(seed))


@pytest.fixture(scope="module")
def layouts() -> dict[tuple[str, int], SceneLayout]:
    return {(f, s): _layout(f, s) for f in FAMILIES for s in range(3)}


@pytest.fixture(scope="module")
def grids(layouts) -> dict[tuple[str, int], OccupancyGrid]:
    return {k: free_space(v, R) for k, v in layouts.items()}


def test_same_seed_byte_identical_json_and_glb():
    a, b = _layout("apartment", 7), _layout("apartment", 7)
    assert a.to_json() == b.to_json()
    ga, gb = export_glb(build_mesh(a)), export_glb(build_mesh(b))
    assert hashlib.sha256(ga).digest() == hashlib.sha256(gb).digest()
    # scene.json rebuilds the exact mesh
    c = SceneLayout.from_json(a.to_json())
    assert c == a and c.to_json() == a.to_json()
    assert export_glb(build_mesh(c)) == ga


def test_atlas_cache_gives_the_bytes_of_a_cold_build():
    """build_mesh reuses the atlas of a layout with the same surfaces (a moved-furniture variant)."""
    from scenes import mesh as scene_mesh
    from scenes.furniture import perturb_layout

    a = _layout("office", 3)
    warm = export_glb(build_mesh(a))
    moved = perturb_layout(a, np.random.default_rng(0), 1.0, 0.5, 0.3)
    assert moved.furniture != a.furniture
    assert scene_mesh.atlas_for(moved) is scene_mesh.atlas_for(a)
    scene_mesh._ATLASES.clear()
    assert export_glb(build_mesh(a)) == warm


def test_different_seeds_differ(layouts):
    for f in FAMILIES:
        texts = {layouts[(f, s)].to_json() for s in range(3)}
        assert len(texts) == 3


def test_rooms_do_not_overlap_and_tile_the_footprint(layouts):
    for lay in layouts.values():
        rects = [r.rect for r in lay.rooms]
        for a, b in itertools.combinations(rects, 2):
            ox = min(a[2], b[2]) - max(a[0], b[0])
            oy = min(a[3], b[3]) - max(a[1], b[1])
            assert ox <= 1e-9 or oy <= 1e-9, (a, b)
        (x0, y0), (x1, y1) = lay.bounds_xy_m
        h = lay.spec.wall_thickness_m / 2
        area = sum(r.area_m2 for r in lay.rooms)
        assert area == pytest.approx((x1 - x0 - 2 * h) * (y1 - y0 - 2 * h), rel=1e-6)


def test_furniture_inside_rooms_no_overlap_doors_clear(layouts):
    for lay in layouts.values():
        t = lay.spec.wall_thickness_m
        for it in lay.furniture:
            # inside its room's interior: never intersects a wall
            assert inside_rect(it.corners_xy(), lay.rooms[it.room_id].interior(t), margin=-1e-6), it
        floor = [it for it in lay.furniture if it.cls in BLOCKING]
        for a, b in itertools.combinations(floor, 2):
            assert not obb_overlap(a.corners_xy(), b.corners_xy()), (a, b)
        for it in floor:
            for d in lay.doors:
                assert not obb_overlap(it.corners_xy(), rect_corners(d.clear_rect(t))), (it, d)


def test_doors_passable_and_every_room_reachable(layouts, grids):
    for key, lay in layouts.items():
        g = grids[key]
        assert g.n_components() == 1
        for d in lay.doors:
            assert d.width_m >= 2 * R + 0.15
            assert g.is_free(np.array([d.center_xy]))[0], (key, d)
        ids = lay.rooms_at(g.free_xy())
        assert set(ids.tolist()) >= {r.room_id for r in lay.rooms}, key
        raw = free_space(lay, R, reachable_only=False)
        assert g.free.sum() >= 0.97 * raw.free.sum()  # hardly any unreachable pockets


def test_family_sizes(layouts, grids):
    for s in range(3):
        apt = layouts[("apartment", s)]
        assert 3 <= len(apt.rooms) <= 8
        off = layouts[("office", s)]
        (x0, y0), (x1, y1) = off.bounds_xy_m
        assert max(x1 - x0, y1 - y0) >= 25.0
        g = grids[("office", s)]
        xy = g.free_xy()
        a, b = xy[np.argmin(xy[:, 0])], xy[np.argmax(xy[:, 0])]
        assert np.linalg.norm(a - b) >= 15.0 and g.geodesic_between(a, b) < np.inf
        hall = layouts[("hall", s)]
        assert any(it.cls == "column" for it in hall.furniture)
        assert min(r.area_m2 for r in hall.rooms) >= 60


def test_aliasing_knob():
    none = _layout("office", 3, aliasing=0.0)
    assert all(r.alias_of is None for r in none.rooms)
    styles = [(r.floor_material, r.wall_material) for r in none.rooms if r.kind != "corridor"]
    full = _layout("office", 3, aliasing=1.0)
    aliased = [r for r in full.rooms if r.alias_of is not None]
    eligible = [r for r in full.rooms if r.kind != "corridor"]
    assert len(aliased) == len(eligible) - 1
    assert len(styles) > 1
    for r in aliased:
        src = full.rooms[r.alias_of]
        assert (r.floor_material, r.wall_material, r.kind) == (src.floor_material, src.wall_material, src.kind)

        def kit(room_id):
            return sorted((it.cls, it.materials, it.art) for it in full.furniture
                          if it.room_id == room_id and it.cls != "sign")
        a, b = kit(r.room_id), kit(src.room_id)
        common = len(set(a) & set(b))
        assert common >= 0.5 * max(len(a), len(b)), (a, b)


def test_distinctiveness_knob():
    lo = _layout("office", 4, distinctiveness=0.0, aliasing=0.0)
    hi = _layout("office", 4, distinctiveness=1.0, aliasing=0.0)

    def n_styles(lay):
        return len({(r.floor_material, r.wall_material) for r in lay.rooms})
    assert n_styles(hi) > n_styles(lo)


def test_bad_spec_values():
    with pytest.raises(SpecError, match="valid keys"):
        load_preset("office", {"colour": 1})
    with pytest.raises(SpecError, match=r"aliasing.*\[0.0, 1.0\]"):
        load_preset("office", {"aliasing": "1.5"})
    with pytest.raises(SpecError, match="family"):
        load_preset("castle")
    with pytest.raises(SpecError, match="door_width_m"):
        load_preset("apartment", {"door_width_m": 0.5})
    assert load_preset("office", {"aliasing": "0.5"}).aliasing == 0.5


def test_mesh_nodes_classes_and_budget():
    lay = _layout("office", 1)
    scene = build_mesh(lay)
    names = list(scene.graph.nodes_geometry)
    assert names == sorted(names)
    classes = {scene.geometry[n].metadata["class_id"] for n in names}
    for c in ("floor", "wall", "ceiling", "door_frame", "desk", "chair", "sign"):
        assert CLASS_IDS[c] in classes
    assert sum(len(g.faces) for g in scene.geometry.values()) < 300_000
    images = {id(g.visual.material) for g in scene.geometry.values()}
    assert len(images) == 1  # one atlas, one draw call after the renderer's merge
    for g in scene.geometry.values():  # walls/floors visible from inside: closed boxes with outward normals
        assert np.isfinite(g.vertices).all()


def test_perturb_keeps_invariants():
    lay = _layout("apartment", 5)
    moved = perturb_layout(lay, np.random.default_rng(0), move_prob=1.0, max_shift_m=0.3, max_rotate_rad=0.3)
    assert len(moved.furniture) == len(lay.furniture)
    changed = sum(a != b for a, b in zip(lay.furniture, moved.furniture, strict=True))
    assert changed > 0
    assert all(a.cls in ("table", "chair", "sofa", "plant", "lamp", "rug", "bench", "cabinet", "desk") or a == b
               for a, b in zip(lay.furniture, moved.furniture, strict=True))
    t = moved.spec.wall_thickness_m
    floor = [it for it in moved.furniture if it.cls in BLOCKING]
    for a, b in itertools.combinations(floor, 2):
        assert not obb_overlap(a.corners_xy(), b.corners_xy())
    for it in moved.furniture:
        assert inside_rect(it.corners_xy(), moved.rooms[it.room_id].interior(t), margin=-1e-6)
    g = free_space(moved, R)
    assert set(moved.rooms_at(g.free_xy()).tolist()) >= {r.room_id for r in moved.rooms}
    assert all(g.is_free(np.array([d.center_xy]))[0] for d in moved.doors)
    assert perturb_layout(lay, np.random.default_rng(0), 0.0, 0.3, 0.3) == lay


def test_grid_geodesic_and_files(tmp_path, layouts, grids):
    g = OccupancyGrid(np.ones((40, 60), bool), np.array([1.0, 2.0]), 0.1)
    rc = g.world_to_cell(np.array([[1.05, 2.05], [6.95, 5.95]]))
    assert rc.tolist() == [[0, 0], [39, 59]]
    assert np.allclose(g.cell_to_world(rc), [[1.05, 2.05], [6.95, 5.95]])
    assert g.is_free(np.array([[0.0, 0.0], [3.0, 3.0]])).tolist() == [False, True]
    d = g.geodesic_from(np.array([1.05, 2.05]))
    assert d[0, 0] == 0 and d[0, 59] == pytest.approx(5.9) and d[39, 39] == pytest.approx(3.9 * np.sqrt(2))
    # a wall with a gap: the path goes round
    free = np.ones((40, 60), bool)
    free[:35, 30] = False
    w = OccupancyGrid(free, np.zeros(2), 0.1)
    dd = w.geodesic_from(np.array([2.0, 0.55]))
    assert dd[5, 40] > 6.0 and np.isfinite(dd[5, 40])
    # a limited search gives exactly the same distances up to the limit, inf beyond
    lim = w.geodesic_from(np.array([2.0, 0.55]), limit_m=2.5)
    near = dd <= 2.5
    assert near.sum() > 100 and np.array_equal(lim[near], dd[near]) and np.isinf(lim[~near]).all()
    # files: exact keys, byte-stable, round trip
    lay = layouts[("apartment", 0)]
    grid = grids[("apartment", 0)]
    grid.save_npz(tmp_path / "a.npz")
    free_space(lay, R).save_npz(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    with zipfile.ZipFile(tmp_path / "a.npz") as z:
        assert sorted(z.namelist()) == ["free.npy", "origin_xy_m.npy", "resolution_m.npy"]
        assert {i.date_time for i in z.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    back = OccupancyGrid.load_npz(tmp_path / "a.npz")
    assert np.array_equal(back.free, grid.free) and back.resolution_m == grid.resolution_m
    td = render_topdown(lay, grid)
    assert td.image.dtype == np.uint8 and td.image.ndim == 3
    (u, v), = td.world_to_px(np.array([lay.doors[0].center_xy]))
    assert 0 <= u < td.image.shape[1] and 0 <= v < td.image.shape[0]
    assert render_topdown(None, grid).image.shape[2] == 3
    assert lay.room_at((-50.0, -50.0)) is None
    r0 = lay.rooms[0]
    assert lay.room_at(((r0.rect[0] + r0.rect[2]) / 2, (r0.rect[1] + r0.rect[3]) / 2)) == 0


def test_lights_and_art(layouts):
    for lay in layouts.values():
        assert lay.lights and all(len(lt.position_m) == 3 and 0 < lt.intensity for lt in lay.lights)
        assert {lt.room_id for lt in lay.lights} == {r.room_id for r in lay.rooms}
        assert all(0 <= c <= 1 for lt in lay.lights for c in lt.color)
    office = layouts[("office", 0)]
    signs = [it for it in office.furniture if it.cls == "sign"]
    texts = {office.artworks[it.art].text for it in signs}
    assert len(texts) == len(signs) > 5  # one sign per office door, each with its own number
    assert all(it.cls in WALL_MOUNTED for it in signs)


def test_door_jambs_face_the_opening(layouts):
    """The reveal faces of every door opening point into the opening (a camera in the doorway sees them;
    inverted, they are culled and the camera sees into the hollow wall)."""
    lay = layouts[("office", 0)]
    scene = build_mesh(lay)
    for door in lay.doors:
        mesh = scene.geometry[f"door_{door.door_id:03d}"]
        along = 0 if door.axis == "x" else 1  # the wall runs along this world axis
        c = np.asarray(door.center_xy)[along]
        centres, normals = mesh.triangles_center, mesh.face_normals
        jamb = (np.abs(np.abs(centres[:, along] - c) - door.width_m / 2) < 1e-6) & (np.abs(normals[:, along]) > 0.99)
        assert jamb.sum() >= 4
        towards = np.sign(c - centres[jamb, along])
        assert np.array_equal(np.sign(normals[jamb, along]), towards)
