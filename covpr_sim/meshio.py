"""Loading mesh files with trimesh, with one clear error for missing or unreadable files."""

from __future__ import annotations

import os

import numpy as np
import trimesh

from .errors import UsageError

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")

# glTF and most scans are Y-up; our world is Z-up. Rotating +90 deg about X maps +Y to +Z.
Y_UP_TO_Z_UP = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])


def load_mesh(path: str | os.PathLike, up_axis: str = "z") -> trimesh.Scene:
    """Load any mesh file trimesh reads as a Scene in our Z-up world frame.

    up_axis : "z" (already Z-up) or "y" (rotated +90 deg about X).
    """
    path = os.fspath(path)
    if up_axis not in ("y", "z"):
        raise UsageError(f"up_axis: expected 'y' or 'z', got {up_axis!r}")
    if not os.path.isfile(path):
        raise UsageError(f"mesh: no such file {path!r}")
    if not path.lower().endswith(MESH_SUFFIXES):
        raise UsageError(f"mesh: {path!r} has an unsupported suffix; allowed: {', '.join(MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(path, force="scene", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise UsageError(f"mesh: cannot read {path!r} ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(loaded, trimesh.Scene) or not any(
        isinstance(g, trimesh.Trimesh) and len(g.faces) for g in loaded.geometry.values()
    ):
        raise UsageError(f"mesh: {path!r} contains no triangles")
    if up_axis == "y":
        loaded.apply_transform(Y_UP_TO_Z_UP)
    return loaded
