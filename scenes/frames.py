"""Coordinate frames of meshes and the one way scene.glb files are written.

World frame (the frame of every pose, free-space grid and record): right-handed, **Z up**, metres, the
robots' floor at z = 0. glTF is **Y up** by definition (glTF 2.0, section 3.4), so a scene.glb holds the
world mesh rotated by ``WORLD_TO_GLTF`` (-90 deg about X: world +Z becomes glTF +Y, world +Y becomes glTF
-Z). Any glTF viewer, and trimesh, then shows the scene upright; reading it back with ``--up-axis y`` (or
``auto``) gives the world frame again.

An external scan's ``scene.json`` stores ``source_to_world``: the (4, 4) matrix taking a point of the source
mesh file (in its own coordinates, as trimesh reads it) to the world frame: the up-axis rotation followed by
the shift that puts the chosen floor at z = 0.
"""

from __future__ import annotations

import numpy as np
import trimesh

Y_UP_TO_Z_UP = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
"""(4, 4): a Y-up file's coordinates -> Z-up world (+90 deg about X maps +Y to +Z)."""
WORLD_TO_GLTF = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])
"""(4, 4): Z-up world -> glTF's Y-up frame (the inverse of ``Y_UP_TO_Z_UP``)."""
UP_AXES = ("y", "z")


def up_to_world(up_axis: str) -> np.ndarray:
    """(4, 4) rotation taking a mesh whose up axis is ``up_axis`` ("y" or "z") to Z up."""
    if up_axis == "y":
        return Y_UP_TO_Z_UP.copy()
    if up_axis == "z":
        return np.eye(4)
    raise ValueError(f"up_axis: expected one of {UP_AXES}, got {up_axis!r}")


def export_scene_glb(scene: trimesh.Scene) -> bytes:
    """GLB bytes of a world-frame (Z-up) scene as valid Y-up glTF; deterministic for a deterministic scene.

    The rotation goes into the node matrices, so the vertex buffers stay as built (no copy of geometry or
    textures); node names and geometry names are kept.
    """
    out = trimesh.Scene(base_frame=scene.graph.base_frame)
    for node in sorted(scene.graph.nodes_geometry):
        transform, name = scene.graph[node]
        out.add_geometry(scene.geometry[name], node_name=node, geom_name=name,
                         transform=WORLD_TO_GLTF @ np.asarray(transform, dtype=np.float64))
    return out.export(file_type="glb")
