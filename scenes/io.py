"""Scene folder files: scene.json, scene.glb, free_space.npz, topdown.png (docs/architecture.md section 4)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .free_space import OccupancyGrid
from .layout import SceneLayout

SCENE_JSON = "scene.json"
SCENE_GLB = "scene.glb"
FREE_SPACE_NPZ = "free_space.npz"
TOPDOWN_PNG = "topdown.png"
VIEWS_PNG = "views.png"


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """(H, W, 3) uint8 RGB -> PNG (fixed compression, byte-stable)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    assert ok
    Path(path).write_bytes(buf.tobytes())


def save_layout(path: str | os.PathLike, layout: SceneLayout) -> None:
    Path(path).write_text(layout.to_json(), encoding="utf-8")


def load_layout(path: str | os.PathLike) -> SceneLayout:
    return SceneLayout.from_json(Path(path).read_text(encoding="utf-8"))


def save_grid(path: str | os.PathLike, grid: OccupancyGrid) -> None:
    grid.save_npz(path)
