"""Procedural indoor scenes and external scans for collaborative VPR.

World frame: Z up, metres, floor at z = 0, yaw CCW from +X (the conventions of :mod:`covpr_sim.records`).
Pipeline: ``load_preset(family) -> SceneSpec``; ``generate_layout(spec, rng) -> SceneLayout`` (pure);
``build_mesh(layout) -> trimesh.Scene``; ``free_space(layout, robot_radius_m) -> OccupancyGrid``;
``render_topdown(layout, grid)``; ``perturb_layout`` for query-time furniture moves; ``load_external`` for
scans (a mesh file, a folder of parts or several files; floors from :mod:`scenes.walkable`, moved objects
from :mod:`scenes.scan_objects`); :mod:`scenes.frames` writes every scene.glb as Y-up glTF. This package imports numpy, scipy, OpenCV and trimesh (with Pillow for its textures)
only: never pyrender, torch or covpr_sim.
"""

from .errors import SpecError
from .external import ExternalScene, load_external
from .free_space import OccupancyGrid, free_space
from .furniture import perturb_layout
from .generate import generate_layout
from .layout import Artwork, Door, FurnitureItem, Light, Material, Room, SceneLayout, Wall
from .mesh import build_mesh
from .semantics import CLASS_IDS, CLASS_NAMES
from .spec import FAMILIES, SceneSpec, load_preset
from .topdown import TopDown, render_topdown

__all__ = [
    "CLASS_IDS", "CLASS_NAMES", "FAMILIES", "Artwork", "Door", "ExternalScene", "FurnitureItem", "Light",
    "Material", "OccupancyGrid", "Room", "SceneLayout", "SceneSpec", "SpecError", "TopDown", "Wall",
    "build_mesh", "free_space", "generate_layout", "load_external", "load_preset", "perturb_layout",
    "render_topdown",
]
