"""One texture atlas per scene: every material and artwork image packed into a single RGB image, so the
whole building renders with one texture (one draw call after the renderer's merge by material).

Tiling materials repeat by subdividing big faces into tile-sized quads that each map onto the full cell
(see :mod:`scenes.mesh`); cells get a 4-pixel gutter (wrapped for tiling textures, edge-replicated for
artwork) so linear filtering does not bleed between neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

GUTTER_PX = 4


@dataclass(frozen=True)
class AtlasEntry:
    """Pixel rectangle (x, y, w, h) of one image inside the atlas (top-left origin, gutter excluded)."""

    x: int
    y: int
    w: int
    h: int

    def uv(self, fu: np.ndarray, fv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Fractions in [0, 1] of the cell (fv = 1 at the image top) -> (N, 2) UV (OpenGL: v up)."""
        aw, ah = size
        u = (self.x + 0.5 + np.asarray(fu) * (self.w - 1)) / aw
        v = 1.0 - (self.y + 0.5 + (1.0 - np.asarray(fv)) * (self.h - 1)) / ah
        return np.stack([u, v], axis=-1)


def pack(images: list[tuple[object, np.ndarray, bool]]) -> tuple[np.ndarray, dict[object, AtlasEntry]]:
    """images: (key, (h, w, 3) uint8, tiling). Shelf packing in a deterministic order (tallest first, then
    input order). Returns ((H, W, 3) uint8 atlas, key -> AtlasEntry)."""
    g = GUTTER_PX
    order = sorted(range(len(images)), key=lambda i: (-images[i][1].shape[0], i))
    area = sum((im.shape[0] + 2 * g) * (im.shape[1] + 2 * g) for _, im, _ in images)
    widest = max(im.shape[1] + 2 * g for _, im, _ in images)
    width = max(widest, int(np.ceil(np.sqrt(area * 1.1) / 64.0)) * 64)
    x = y = shelf_h = 0
    spots = {}
    for i in order:
        _, im, _ = images[i]
        h, w = im.shape[0] + 2 * g, im.shape[1] + 2 * g
        if x + w > width:
            x, y, shelf_h = 0, y + shelf_h, 0
        spots[i] = (x, y)
        x += w
        shelf_h = max(shelf_h, h)
    height = int(np.ceil((y + shelf_h) / 4.0)) * 4
    atlas = np.zeros((height, width, 3), np.uint8)
    entries = {}
    for i, (key, im, tiling) in enumerate(images):
        x, y = spots[i]
        border = cv2.BORDER_WRAP if tiling else cv2.BORDER_REPLICATE
        padded = cv2.copyMakeBorder(im, g, g, g, g, border)
        atlas[y : y + padded.shape[0], x : x + padded.shape[1]] = padded
        entries[key] = AtlasEntry(x + g, y + g, im.shape[1], im.shape[0])
    return atlas, entries
