"""What ``Simulator(scene)`` accepts, resolved to the :class:`~covpr_sim.scene_asset.SceneAsset` that the
dataset generator uses too.

- ``"office:3"`` (or ``"office"`` = seed 0): the procedural family and layout seed, the same building as
  ``covpr-sim scene --family office --seed 3``;
- a path to a scan: anything ``covpr-sim scene --mesh`` and ``scenes.meshes`` take, loaded by the
  generator's own scene builder (:func:`covpr_sim.scene_asset.build_scene_asset`), so the floor is
  shifted to z = 0 and free space is derived exactly as in a dataset;
- a built ``scenes.SceneLayout`` or ``SceneAsset``.
"""

from __future__ import annotations

import os

import numpy as np

import scenes

from ..scene_asset import SceneAsset, build_scene_asset
from ..spec import AppearanceSpec, CameraSpec, DatasetSpec, QueriesSpec, RobotsSpec, ScenesSpec
from .errors import SimulatorError


def dataset_spec(*, seed: int, robot_radius_m: float, camera_height_m: float, appearance: AppearanceSpec,
                 scan: str | None = None, up_axis: str = "z") -> DatasetSpec:
    """The one-scene DatasetSpec that describes a simulator's scene (scans and the moved variant are built
    from a spec by the generator's functions). No queries: placement is the caller's business."""
    scn = ScenesSpec(family="mesh", train=0, test=1, meshes=(scan,), up_axis=up_axis) if scan else ScenesSpec(
        train=0, test=1)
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


def resolve_scene(scene, *, seed: int, robot_radius_m: float, camera_height_m: float, up_axis: str = "z",
                  appearance: AppearanceSpec | None = None) -> SceneAsset:
    """The SceneAsset for ``scene`` (see the module docstring); free space for ``robot_radius_m``."""
    if isinstance(scene, SceneAsset):
        return scene
    if isinstance(scene, scenes.SceneLayout):
        return layout_asset(scene, robot_radius_m, f"{scene.family}_layout")
    if isinstance(scene, (str, os.PathLike)):
        text = os.fspath(scene)
        proc = parse_procedural(text) if isinstance(scene, str) else None
        if proc is not None:
            family, layout_seed = proc
            layout = scenes.generate_layout(scenes.load_preset(family), np.random.default_rng(layout_seed))
            return layout_asset(layout, robot_radius_m, f"{family}_{layout_seed}")
        if not os.path.exists(text):
            raise SimulatorError(
                f"scene: {text!r} is neither a procedural family ({', '.join(scenes.FAMILIES)}, optionally "
                f"with ':SEED') nor an existing scan (anything `covpr-sim scene --mesh` takes)")
        path = os.path.abspath(text)
        spec = dataset_spec(seed=seed, robot_radius_m=robot_radius_m, camera_height_m=camera_height_m,
                            appearance=appearance or AppearanceSpec(), scan=path, up_axis=up_axis)
        return build_scene_asset(spec, "scan", 0, os.path.dirname(path))
    raise SimulatorError(f"scene: expected 'FAMILY:SEED', a scan path, a scenes.SceneLayout or a SceneAsset, "
                     f"got {type(scene).__name__}")
