"""One scene as the simulator uses it, whether procedural or an external scan, and its files on disk.

A :class:`SceneAsset` is everything needed to place robots and render: the mesh, the lights, the free space
for the robot radius, and (for procedural scenes) the layout that rebuilds the mesh exactly.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import scenes

from .records import FREE_SPACE_NPZ, SCENE_GLB, SCENE_JSON, derive_seed
from .spec import DatasetSpec, resolve_mesh


@dataclass(frozen=True, eq=False)
class SceneAsset:
    """scene_id; mesh : trimesh.Scene (world frame, Z up); lights : scene lights (position_m, color,
    intensity); free : scenes.OccupancyGrid for the robot radius (one connected component);
    layout : the procedural layout, or None for an external scan; double_sided : draw back faces;
    scan : the scenes.ExternalScene for a scan (None for procedural scenes); objects : the scan's separable
    objects standing on the floor (what ``appearance.move_prob`` moves); sources : the scan's files relative
    to the spec's folder."""

    scene_id: str
    mesh: object
    lights: tuple
    free: object
    layout: object | None
    double_sided: bool
    source: str
    scan: object | None = None
    objects: tuple = ()
    sources: tuple = ()

    @property
    def cells(self):
        """Rooms and doors for the renderer's portal culling (procedural scenes), or None (scans)."""
        if self.layout is None:
            return None
        from .render.culling import cells_from_layout

        return cells_from_layout(self.layout)


def build_scene_asset(spec: DatasetSpec, scene_id: str, index: int, mesh_base_dir: str = ".") -> SceneAsset:
    """Build scene ``index`` (in train, val, test order) of the spec; seeded by the spec seed and scene id.
    A scan with ``appearance.move_prob > 0`` and no separable object to move is a SpecError (exit 2)."""
    r = spec.robots.radius_m
    if spec.scenes.family == "mesh":
        from scenes.scan_objects import separable_objects

        entry = spec.scenes.meshes[index]
        sc = spec.scenes
        ext = scenes.load_external(resolve_mesh(mesh_base_dir, entry), up_axis=sc.up_axis, robot_radius_m=r,
                                   camera_height_m=spec.camera.height_m, max_step_m=sc.max_step_m,
                                   storey=sc.storey, light_intensity=sc.scan_light_intensity)
        objects = separable_objects(ext.mesh, ext.free, ext.walkable.walkable_cells, spec.appearance.move_max_size_m)
        if spec.appearance.move_prob > 0 and not objects:
            raise scenes.SpecError(
                f"appearance.move_prob: scan {entry!r} has no separable object standing on the floor (at most "
                f"appearance.move_max_size_m = {spec.appearance.move_max_size_m:g} m across) to move; set "
                "appearance.move_prob = 0 for this scan")
        sources = tuple(os.path.relpath(f, mesh_base_dir).replace(os.sep, "/") for f in ext.sources)
        return SceneAsset(scene_id, ext.mesh, ext.lights, ext.free, None, True, ", ".join(sources),
                          scan=ext, objects=objects, sources=sources)
    family = spec.scenes.family_of(index)
    sspec = scenes.load_preset(family, spec.scenes.overrides)
    layout = scenes.generate_layout(sspec, np.random.default_rng(layout_seed(spec, scene_id)))
    free = scenes.free_space(layout, r).largest_component()
    return SceneAsset(scene_id, scenes.build_mesh(layout), tuple(layout.lights), free, layout, False, family)


def layout_seed(spec: DatasetSpec, scene_id: str) -> int:
    """The seed of a procedural scene's layout: with its family and overrides it names the building (two
    specs share a building exactly when these agree)."""
    return derive_seed(spec.seed, scene_id, "layout")


def moved_variant(asset: SceneAsset, spec: DatasetSpec) -> tuple[object, object] | None:
    """(mesh, free grid) of the scene with furniture (procedural) or separable objects (scans) moved, or
    None when ``move_prob`` is 0."""
    if spec.appearance.move_prob == 0:
        return None
    a = spec.appearance
    rng = np.random.default_rng(derive_seed(spec.seed, asset.scene_id, "moved"))
    if asset.layout is None:
        from scenes.external import world_triangles
        from scenes.scan_objects import move_objects
        from scenes.walkable import analyse_walkable

        ext = asset.scan
        mesh, n_moved = move_objects(asset.mesh, asset.objects, asset.free, ext.walkable.walkable_cells, rng,
                                     a.move_fraction, a.move_shift_m, np.radians(a.move_rotate_deg))
        if n_moved == 0:  # never a silent no-op: groups marked "moved" must see something moved
            # the hint names the setting in a spec and in the Simulator (which has no move_prob: moved=True)
            if not asset.objects:
                raise scenes.SpecError(
                    f"appearance.move_prob: scan {asset.source!r} has no separable object standing on the floor "
                    f"(at most appearance.move_max_size_m = {a.move_max_size_m:g} m across) to move; set "
                    "appearance.move_prob = 0 for this scan (Simulator: set_appearance(moved=False))")
            raise scenes.SpecError(
                f"appearance.move_prob: none of the {len(asset.objects)} separable objects of scan "
                f"{asset.source!r} can move by up to appearance.move_shift_m = {a.move_shift_m:g} m without "
                "leaving the floor; raise appearance.move_shift_m or set appearance.move_prob = 0 (Simulator: "
                "AppearanceSpec(move_shift_m=...) or set_appearance(moved=False))")
        walk = analyse_walkable(world_triangles(mesh), spec.robots.radius_m, asset.free.resolution_m,
                                spec.camera.height_m, spec.scenes.max_step_m, ext.walkable.storey, asset.source)
        return mesh, walk.free
    moved = scenes.perturb_layout(asset.layout, rng, a.move_fraction, a.move_shift_m, np.radians(a.move_rotate_deg))
    return scenes.build_mesh(moved), scenes.free_space(moved, spec.robots.radius_m)


def write_scene_files(asset: SceneAsset, root: str | os.PathLike, hashes: dict[str, str]) -> None:
    """Write scene.json, scene.glb and free_space.npz (deterministic bytes) and record their sha256."""
    from scenes.frames import export_scene_glb

    from .records import sha256_file
    from .writer import write_bytes

    sid = asset.scene_id
    if asset.layout is not None:
        scene_json = asset.layout.to_json()
    else:
        from scenes.external import scan_json

        scene_json = scan_json(asset.scan, asset.sources, len(asset.objects))
    write_bytes(Path(root), SCENE_JSON.format(scene_id=sid), scene_json.encode("utf-8"), hashes)
    write_bytes(Path(root), SCENE_GLB.format(scene_id=sid), export_scene_glb(asset.mesh), hashes)
    rel = FREE_SPACE_NPZ.format(scene_id=sid)
    asset.free.save_npz(Path(root) / rel)
    hashes[rel] = sha256_file(Path(root) / rel)
