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

from .records import FREE_SPACE_NPZ, SCENE_GLB, SCENE_JSON, derive_seed, dumps
from .spec import DatasetSpec, resolve_mesh


@dataclass(frozen=True)
class SceneAsset:
    """scene_id; mesh : trimesh.Scene (world frame, Z up); lights : scene lights (position_m, color,
    intensity); free : scenes.OccupancyGrid for the robot radius (one connected component);
    layout : the procedural layout, or None for an external scan; double_sided : draw back faces."""

    scene_id: str
    mesh: object
    lights: tuple
    free: object
    layout: object | None
    double_sided: bool
    source: str


def build_scene_asset(spec: DatasetSpec, scene_id: str, index: int, mesh_base_dir: str = ".") -> SceneAsset:
    """Build scene ``index`` (in train, val, test order) of the spec; seeded by the spec seed and scene id."""
    r = spec.robots.radius_m
    if spec.scenes.family == "mesh":
        path = resolve_mesh(mesh_base_dir, spec.scenes.meshes[index])[0]
        ext = scenes.load_external(path, up_axis=spec.scenes.up_axis, robot_radius_m=r,
                                   camera_height_m=spec.camera.height_m)
        mesh = ext.mesh.copy()
        mesh.apply_translation([0.0, 0.0, -float(ext.floor_z_m)])  # our convention: the floor is z = 0
        return SceneAsset(scene_id, mesh, (), ext.free, None, True, os.path.basename(path))
    sspec = scenes.load_preset(spec.scenes.family, spec.scenes.overrides)
    layout = scenes.generate_layout(sspec, np.random.default_rng(derive_seed(spec.seed, scene_id, "layout")))
    free = scenes.free_space(layout, r).largest_component()
    return SceneAsset(scene_id, scenes.build_mesh(layout), tuple(layout.lights), free, layout, False,
                      spec.scenes.family)


def moved_variant(asset: SceneAsset, spec: DatasetSpec) -> tuple[object, object] | None:
    """(mesh, free grid) of the scene with furniture moved, or None when the scene has no layout."""
    if asset.layout is None or spec.appearance.move_prob == 0:
        return None
    a = spec.appearance
    rng = np.random.default_rng(derive_seed(spec.seed, asset.scene_id, "moved"))
    moved = scenes.perturb_layout(asset.layout, rng, a.move_fraction, a.move_shift_m, np.radians(a.move_rotate_deg))
    return scenes.build_mesh(moved), scenes.free_space(moved, spec.robots.radius_m)


def write_scene_files(asset: SceneAsset, root: str | os.PathLike, hashes: dict[str, str]) -> None:
    """Write scene.json, scene.glb and free_space.npz (deterministic bytes) and record their sha256."""
    from scenes.frames import export_scene_glb

    from .records import sha256_file
    from .writer import write_bytes

    sid = asset.scene_id
    scene_json = asset.layout.to_json() if asset.layout is not None else dumps(
        {"kind": "external", "source": asset.source})
    write_bytes(Path(root), SCENE_JSON.format(scene_id=sid), scene_json.encode("utf-8"), hashes)
    write_bytes(Path(root), SCENE_GLB.format(scene_id=sid), export_scene_glb(asset.mesh), hashes)
    rel = FREE_SPACE_NPZ.format(scene_id=sid)
    asset.free.save_npz(Path(root) / rel)
    hashes[rel] = sha256_file(Path(root) / rel)
