"""What ``Simulator(scene)`` accepts, resolved to the :class:`~covpr_sim.scene_asset.SceneAsset` that the
dataset generator uses too, with the one-scene DatasetSpec that describes it.

- ``"office:3"`` (or ``"office"`` = seed 0): the procedural family and layout seed, the same building as
  ``covpr-sim scene --family office --seed 3``;
- a scan: a mesh file, a folder of parts, or a list of files that together make one scene (what
  ``covpr-sim scene --mesh`` and a spec's ``scenes.meshes`` entry take), loaded by the generator's own
  scene builder (:func:`covpr_sim.scene_asset.build_scene_asset`), so the floor is at z = 0, lights and
  free space are derived exactly as in a dataset;
- a built ``scenes.SceneLayout`` or ``SceneAsset``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

import scenes

from ..scene_asset import SceneAsset, build_scene_asset
from ..spec import AppearanceSpec, CameraSpec, DatasetSpec, QueriesSpec, RobotsSpec, ScenesSpec
from .errors import SimulatorError


def dataset_spec(*, seed: int, robot_radius_m: float, camera_height_m: float, appearance: AppearanceSpec,
                 scan: str | tuple[str, ...] | None = None, up_axis: str = "auto") -> DatasetSpec:
    """The one-scene DatasetSpec that describes a simulator's scene (scans and the moved variant are built
    from a spec by the generator's functions). No queries: placement is the caller's business."""
    if scan is not None:
        scn = ScenesSpec(family="mesh", train=0, test=1, meshes=(scan,), up_axis=up_axis)
    else:
        scn = ScenesSpec(train=0, test=1)
    return DatasetSpec(name="simulator", seed=seed, scenes=scn, camera=CameraSpec(height_m=camera_height_m),
                       robots=RobotsSpec(team_size=(1,), radius_m=robot_radius_m),
                       queries=QueriesSpec(train=0, test=0), appearance=appearance)


def parse_procedural(text: str) -> tuple[str, int] | None:
    """("office", 3) for "office:3", ("office", 0) for "office"; None when ``text`` names no family."""
    family, sep, seed = text.partition(":")
    if family not in scenes.FAMILIES:
        return None
    if not sep:
        return family, 0
    if not seed.isdigit():
        raise SimulatorError(f"scene: expected FAMILY:SEED with a non-negative integer seed, got {text!r}")
    return family, int(seed)


def layout_asset(layout, robot_radius_m: float, scene_id: str) -> SceneAsset:
    """A SceneAsset of a procedural layout, as the generator builds it."""
    free = scenes.free_space(layout, robot_radius_m).largest_component()
    return SceneAsset(scene_id, scenes.build_mesh(layout), tuple(layout.lights), free, layout, False, layout.family)


def resolve_scene(scene, *, seed: int, robot_radius_m: float, camera_height_m: float, up_axis: str = "auto",
                  appearance: AppearanceSpec | None = None) -> tuple[SceneAsset, DatasetSpec]:
    """(SceneAsset, describing DatasetSpec) for ``scene`` (see the module docstring); free space for
    ``robot_radius_m`` (a given SceneAsset keeps its own)."""
    appearance = appearance or AppearanceSpec()
    kw = dict(seed=seed, robot_radius_m=robot_radius_m, camera_height_m=camera_height_m, appearance=appearance)
    if isinstance(scene, SceneAsset):
        return scene, dataset_spec(**kw)
    if isinstance(scene, scenes.SceneLayout):
        return layout_asset(scene, robot_radius_m, f"{scene.family}_layout"), dataset_spec(**kw)
    if isinstance(scene, str):
        proc = parse_procedural(scene)
        if proc is not None:
            family, layout_seed = proc
            layout = scenes.generate_layout(scenes.load_preset(family), np.random.default_rng(layout_seed))
            return layout_asset(layout, robot_radius_m, f"{family}_{layout_seed}"), dataset_spec(**kw)
    if isinstance(scene, (str, os.PathLike)):
        paths = [os.fspath(scene)]
    elif isinstance(scene, Sequence) and scene and all(isinstance(p, (str, os.PathLike)) for p in scene):
        paths = [os.fspath(p) for p in scene]
    else:
        raise SimulatorError(f"scene: expected 'FAMILY:SEED', a scan (a mesh file, a folder or a list of files), "
                             f"a scenes.SceneLayout or a SceneAsset, got {type(scene).__name__}")
    for p in paths:
        if not os.path.exists(p):
            raise SimulatorError(
                f"scene: {p!r} is neither a procedural family ({', '.join(scenes.FAMILIES)}, optionally with "
                f"':SEED') nor an existing scan (a mesh file or folder, what `covpr-sim scene --mesh` takes)")
    paths = [os.path.abspath(p) for p in paths]
    base = os.path.commonpath([os.path.dirname(p) for p in paths])
    entry = paths[0] if len(paths) == 1 else tuple(paths)
    spec = dataset_spec(**kw, scan=entry, up_axis=up_axis)
    return build_scene_asset(spec, "scan", 0, base), spec
