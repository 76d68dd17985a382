"""Procedural surface textures (numpy + OpenCV): wood, tiles, carpet, concrete, marble, wallpaper, paint,
plaster, ceiling tiles, fabric and flat colours. Every tiling texture is seamless (noise is made periodic by
filtering white noise in the Fourier domain), so one atlas cell repeats across a wall or floor.

``texture(material, size_px) -> (size, size, 3) uint8 RGB``; the same material record gives the same pixels.
Albedos are kept moderate (mostly 0.25..0.75) because the renderer adds ambient, fill and point lights
without tone mapping.
"""

from __future__ import annotations

import cv2
import numpy as np

from .layout import Material

TEXTURE_KINDS = (
    "wood", "tiles", "carpet", "concrete", "marble", "wallpaper", "paint", "plaster", "ceiling_tiles",
    "fabric", "solid",
)
SOLID_PX = 8  # flat colours need no resolution


def periodic_noise(rng: np.random.Generator, n: int, scale: tuple[float, float] = (8.0, 8.0)) -> np.ndarray:
    """(n, n) float32, zero mean, unit std, seamless. scale: feature size in pixels along (x, y)."""
    white = rng.standard_normal((n, n))
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.fftfreq(n)[None, :]
    filt = np.exp(-((fx * scale[0]) ** 2 + (fy * scale[1]) ** 2) * 4.0)
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    out -= out.mean()
    return (out / (out.std() + 1e-9)).astype(np.float32)


def _shade(base: np.ndarray, f: np.ndarray) -> np.ndarray:
    """base (3,) RGB in [0,1] times a (n, n) brightness field -> (n, n, 3) uint8."""
    img = base[None, None, :] * f[..., None]
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def _wood(rng, n, c):
    rows = int(rng.choice([4, 5, 6]))
    y = np.arange(n)[:, None] * np.ones((1, n))
    row = np.minimum((y * rows) // n, rows - 1).astype(int)
    grain = periodic_noise(rng, n, (n / 3, 3.0))
    fine = periodic_noise(rng, n, (n / 8, 1.0))
    rings = np.sin(2 * np.pi * (y / n * rows * 3 + 0.6 * grain))
    tone = 1.0 + rng.uniform(-0.13, 0.13, rows)[row]
    f = tone * (0.9 + 0.06 * rings + 0.05 * fine)
    # plank joints and grooves
    joints = rng.integers(0, n, rows)
    x = np.arange(n)[None, :] * np.ones((n, 1))
    groove = (y % (n // rows) < max(1, n // 128)) | (np.abs(x - joints[row]) < max(1, n // 160))
    f = np.where(groove, f * 0.55, f)
    return _shade(c, f)


def _tiles(rng, n, c):
    k = int(rng.choice([2, 4]))
    grout = max(1, n // 64)
    yy, xx = np.mgrid[0:n, 0:n]
    cell = (yy * k // n) * k + (xx * k // n)
    tone = 1.0 + rng.uniform(-0.06, 0.06, k * k)[cell]
    if rng.random() < 0.35:  # checkerboard of two tones
        tone = tone * np.where(((yy * k // n) + (xx * k // n)) % 2 == 0, 1.0, 0.6)
    f = tone * (1.0 + 0.03 * periodic_noise(rng, n, (6.0, 6.0)))
    edge = ((yy % (n // k)) < grout) | ((xx % (n // k)) < grout)
    img = _shade(c, f)
    img[edge] = np.clip(np.array([0.78, 0.76, 0.72]) * 200, 0, 255).astype(np.uint8)
    return img


def _carpet(rng, n, c):
    f = 1.0 + 0.10 * periodic_noise(rng, n, (1.0, 1.0)) + 0.06 * periodic_noise(rng, n, (n / 6, n / 6))
    if rng.random() < 0.4:  # loop pattern
        yy, xx = np.mgrid[0:n, 0:n]
        p = int(rng.choice([8, 16]))
        f *= 1.0 + 0.08 * (np.sin(2 * np.pi * xx * p / n) * np.sin(2 * np.pi * yy * p / n) > 0.3)
    return _shade(c, f)


def _concrete(rng, n, c):
    f = 1.0 + 0.06 * periodic_noise(rng, n, (n / 4, n / 4)) + 0.05 * periodic_noise(rng, n, (2.0, 2.0))
    img = _shade(c, f)
    for _ in range(int(n * n / 3000)):
        x, y = (int(v) for v in rng.integers(0, n, 2))
        cv2.circle(img, (x, y), int(rng.integers(1, 3)), tuple(int(v) for v in (c * 150)), -1)
    return img


def _marble(rng, n, c):
    xx = np.arange(n)[None, :] / n
    turb = periodic_noise(rng, n, (n / 6, n / 6)) + 0.5 * periodic_noise(rng, n, (n / 20, n / 20))
    v = np.abs(np.sin(2 * np.pi * (2 * xx + 0.35 * turb)))
    f = 0.85 + 0.15 * v**0.3
    return _shade(c, f)


def _wallpaper(rng, n, c):
    img = _shade(c, 1.0 + 0.02 * periodic_noise(rng, n, (3.0, 3.0)))
    alt = np.clip(c * rng.uniform(0.6, 0.85) + rng.uniform(-0.08, 0.08, 3), 0, 1)
    col = tuple(int(v * 255) for v in alt)
    style = int(rng.integers(3))
    if style == 0:  # stripes
        k = int(rng.choice([4, 6, 8]))
        w = n // k
        for i in range(k):
            if i % 2 == 0:
                cv2.rectangle(img, (i * w, 0), (i * w + w // 3, n - 1), col, -1)
    else:  # motifs on a lattice that divides n, so the tile wraps
        k = int(rng.choice([4, 8]))
        s = n // k
        r = max(2, int(s * rng.uniform(0.15, 0.3)))
        for i in range(k):
            for j in range(k):
                cx, cy = i * s + s // 2, j * s + s // 2 + (s // 2 if i % 2 else 0)
                cy %= n
                if style == 1:
                    cv2.circle(img, (cx, cy), r, col, -1, lineType=cv2.LINE_AA)
                else:
                    pts = np.array([[cx, cy - r], [cx + r, cy], [cx, cy + r], [cx - r, cy]], np.int32)
                    cv2.fillConvexPoly(img, pts, col, lineType=cv2.LINE_AA)
    return img


def _paint(rng, n, c):
    return _shade(c, 1.0 + 0.025 * periodic_noise(rng, n, (2.0, 6.0)))


def _plaster(rng, n, c):
    return _shade(c, 1.0 + 0.04 * periodic_noise(rng, n, (n / 10, n / 10)) + 0.02 * periodic_noise(rng, n, (1.0, 1.0)))


def _ceiling_tiles(rng, n, c):
    img = _shade(c, 1.0 + 0.05 * periodic_noise(rng, n, (1.5, 1.5)))
    g = max(1, n // 64)
    img[:g, :] = img[:, :g] = (150, 150, 150)
    return img


def _fabric(rng, n, c):
    yy, xx = np.mgrid[0:n, 0:n]
    p = n // 4
    weave = 0.05 * np.sin(2 * np.pi * xx * p / n) * np.sin(2 * np.pi * yy * p / n)
    f = 1.0 + weave + 0.07 * periodic_noise(rng, n, (n / 8, n / 8)) + 0.04 * periodic_noise(rng, n, (1.0, 1.0))
    return _shade(c, f)


_GENERATORS = {
    "wood": _wood, "tiles": _tiles, "carpet": _carpet, "concrete": _concrete, "marble": _marble,
    "wallpaper": _wallpaper, "paint": _paint, "plaster": _plaster, "ceiling_tiles": _ceiling_tiles,
    "fabric": _fabric,
}


def texture(material: Material, size_px: int) -> np.ndarray:
    """(n, n, 3) uint8 RGB; n = size_px (SOLID_PX for flat colours). Seamless, deterministic."""
    c = np.asarray(material.color, dtype=np.float64)
    if material.kind == "solid":
        return np.broadcast_to(np.clip(c * 255, 0, 255).astype(np.uint8), (SOLID_PX, SOLID_PX, 3)).copy()
    n = max(16, int(size_px) // 16 * 16)
    return _GENERATORS[material.kind](np.random.default_rng(material.seed), n, c)


# --- choosing materials -------------------------------------------------------------------------------

# (kind, tile_m, base colour) templates; colours are perturbed per material
FLOOR_CHOICES = {
    "living": ("wood", "carpet"), "bedroom": ("carpet", "wood"), "kitchen": ("tiles",), "bathroom": ("tiles",),
    "study": ("wood", "carpet"), "dining": ("wood", "tiles"), "office": ("carpet", "wood"),
    "meeting": ("carpet",), "storage": ("concrete",), "corridor": ("tiles", "marble", "concrete"),
    "exhibition": ("concrete", "wood", "marble"), "lobby": ("marble", "tiles"), "hall": ("concrete", "wood"),
    "atrium": ("tiles", "marble"),
}
WALL_CHOICES = {"bathroom": ("tiles",), "kitchen": ("tiles", "paint"), "storage": ("plaster",), "corridor": ("paint", "plaster")}
TILE_M = {"wood": 1.6, "tiles": 1.2, "carpet": 1.0, "concrete": 2.0, "marble": 1.6, "wallpaper": 1.0,
          "paint": 1.5, "plaster": 1.5, "ceiling_tiles": 1.2, "fabric": 0.5, "solid": 1.0}
BASE_COLORS = {
    "wood": ((0.62, 0.42, 0.25), (0.72, 0.55, 0.36), (0.45, 0.30, 0.18), (0.78, 0.66, 0.50)),
    "tiles": ((0.80, 0.80, 0.78), (0.55, 0.58, 0.62), (0.75, 0.68, 0.58), (0.42, 0.50, 0.55)),
    "carpet": ((0.45, 0.47, 0.52), (0.55, 0.35, 0.30), (0.35, 0.42, 0.50), (0.52, 0.50, 0.40)),
    "concrete": ((0.58, 0.58, 0.56), (0.50, 0.50, 0.52)),
    "marble": ((0.82, 0.80, 0.78), (0.60, 0.60, 0.62)),
    "wallpaper": ((0.80, 0.75, 0.62), (0.65, 0.72, 0.75), (0.75, 0.65, 0.68), (0.70, 0.75, 0.62)),
    "paint": ((0.85, 0.84, 0.80), (0.70, 0.78, 0.82), (0.82, 0.76, 0.62), (0.72, 0.80, 0.68), (0.85, 0.70, 0.66)),
    "plaster": ((0.80, 0.79, 0.76),),
    "ceiling_tiles": ((0.86, 0.86, 0.84),),
    "fabric": ((0.35, 0.40, 0.55), (0.60, 0.25, 0.22), (0.40, 0.52, 0.38), (0.55, 0.55, 0.55), (0.65, 0.58, 0.45)),
}


def random_color(kind: str, rng: np.random.Generator, spread: float) -> tuple[float, float, float]:
    """A base colour for ``kind``; ``spread`` in [0, 1] scales how far it may move from the templates."""
    pool = BASE_COLORS.get(kind, ((0.6, 0.6, 0.6),))
    base = np.asarray(pool[int(rng.integers(len(pool)))])
    c = base * (1 + rng.uniform(-0.2, 0.2) * spread) + rng.uniform(-0.05, 0.05, 3) * spread
    return tuple(float(round(v, 4)) for v in np.clip(c, 0.05, 0.92))
