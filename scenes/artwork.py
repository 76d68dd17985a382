"""Unique images drawn with OpenCV: paintings and posters (abstract, landscape, geometric), door signs with
room numbers, whiteboards with scribbles, monitor screens, book spines and rugs. They give rooms the
distinctive cues real places have. ``artwork_image(art, long_side_px) -> (h, w, 3) uint8 RGB``."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from .layout import Artwork

ART_KINDS = ("painting", "poster", "sign", "whiteboard", "screen", "books", "rug")
_WORDS = ("OPEN", "SPRING", "NORD", "LAB", "FOCUS", "EXPO", "2031", "JAZZ", "ATLAS", "MOVE", "DATA", "CAFE",
          "FIELD", "ORBIT", "NOON", "DELTA", "ECHO", "BLOOM")


def _palette(rng: np.random.Generator, k: int) -> list[tuple[int, int, int]]:
    h0 = rng.random()
    out = []
    for i in range(k):
        h = (h0 + i * rng.uniform(0.08, 0.35)) % 1.0
        r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(0.35, 0.9), rng.uniform(0.35, 0.95))
        out.append((int(r * 255), int(g * 255), int(b * 255)))
    return out


def _painting(rng, w, h):
    pal = _palette(rng, 6)
    img = np.zeros((h, w, 3), np.uint8)
    style = int(rng.integers(3))
    if style == 0:  # landscape: sky gradient, sun, layered hills
        top, bot = np.array(pal[0], float), np.array(pal[1], float)
        t = np.linspace(0, 1, h)[:, None, None]
        img[:] = (top * (1 - t) + bot * t).astype(np.uint8)
        cv2.circle(img, (int(rng.uniform(0.2, 0.8) * w), int(rng.uniform(0.15, 0.4) * h)), int(h * rng.uniform(0.06, 0.12)),
                   pal[2], -1, cv2.LINE_AA)
        for layer in range(3):
            base = h * (0.45 + 0.17 * layer)
            xs = np.linspace(0, w, 24)
            ys = base + np.cumsum(rng.normal(0, h * 0.03, 24))
            pts = np.concatenate([np.stack([xs, ys], 1), [[w, h], [0, h]]]).astype(np.int32)
            cv2.fillPoly(img, [pts], pal[3 + layer], cv2.LINE_AA)
    elif style == 1:  # abstract shapes
        img[:] = pal[0]
        for _ in range(int(rng.integers(6, 14))):
            c = pal[int(rng.integers(1, 6))]
            x, y = int(rng.uniform(0, w)), int(rng.uniform(0, h))
            s = int(rng.uniform(0.05, 0.3) * min(w, h))
            shape = rng.integers(3)
            if shape == 0:
                cv2.circle(img, (x, y), s, c, -1, cv2.LINE_AA)
            elif shape == 1:
                cv2.rectangle(img, (x, y), (x + s, y + int(s * rng.uniform(0.5, 2))), c, -1)
            else:
                cv2.line(img, (x, y), (int(rng.uniform(0, w)), int(rng.uniform(0, h))), c, max(2, s // 6), cv2.LINE_AA)
    else:  # geometric grid (Mondrian-like)
        img[:] = (235, 232, 225)
        xs = np.sort(rng.uniform(0, w, 3)).astype(int)
        ys = np.sort(rng.uniform(0, h, 3)).astype(int)
        for _ in range(4):
            i, j = int(rng.integers(4)), int(rng.integers(4))
            x0, x1 = ([0, *xs, w][i], [0, *xs, w][i + 1])
            y0, y1 = ([0, *ys, h][j], [0, *ys, h][j + 1])
            cv2.rectangle(img, (x0, y0), (x1, y1), pal[int(rng.integers(6))], -1)
        lw = max(2, w // 40)
        for x in xs:
            cv2.line(img, (int(x), 0), (int(x), h), (20, 20, 20), lw)
        for y in ys:
            cv2.line(img, (0, int(y)), (w, int(y)), (20, 20, 20), lw)
    return cv2.GaussianBlur(img, (3, 3), 0)


def _poster(rng, w, h):
    pal = _palette(rng, 4)
    img = np.full((h, w, 3), pal[0], np.uint8)
    cv2.circle(img, (int(w * rng.uniform(0.2, 0.8)), int(h * rng.uniform(0.3, 0.6))), int(w * rng.uniform(0.2, 0.4)),
               pal[1], -1, cv2.LINE_AA)
    word = _WORDS[int(rng.integers(len(_WORDS)))]
    scale = w / 140.0
    cv2.putText(img, word, (int(w * 0.08), int(h * 0.2)), cv2.FONT_HERSHEY_DUPLEX, scale, pal[2], max(1, int(scale * 2)),
                cv2.LINE_AA)
    for i in range(4):
        y = int(h * (0.78 + 0.045 * i))
        cv2.line(img, (int(w * 0.08), y), (int(w * rng.uniform(0.4, 0.9)), y), pal[3], max(1, h // 90))
    return img


def _sign(rng, w, h, text):
    number, _, name = text.partition(" ")
    pal = _palette(rng, 2)
    img = np.full((h, w, 3), (236, 236, 232), np.uint8)
    cv2.rectangle(img, (0, 0), (max(2, w // 12), h), pal[0], -1)
    s1 = h / 40.0
    cv2.putText(img, number, (w // 6, int(h * 0.55)), cv2.FONT_HERSHEY_SIMPLEX, s1, (30, 30, 30), max(1, int(s1 * 2.2)),
                cv2.LINE_AA)
    cv2.putText(img, name, (w // 6, int(h * 0.85)), cv2.FONT_HERSHEY_SIMPLEX, s1 * 0.45, (60, 60, 60),
                max(1, int(s1)), cv2.LINE_AA)
    return img


def _whiteboard(rng, w, h):
    img = np.full((h, w, 3), (242, 243, 245), np.uint8)
    inks = [(30, 60, 170), (170, 30, 30), (30, 30, 30), (20, 120, 50)]
    for _ in range(int(rng.integers(4, 10))):
        ink = inks[int(rng.integers(4))]
        kind = rng.integers(3)
        x, y = int(rng.uniform(0.05, 0.8) * w), int(rng.uniform(0.1, 0.85) * h)
        if kind == 0:
            pts = np.stack([x + np.cumsum(rng.uniform(2, 9, 12)), y + np.cumsum(rng.normal(0, 4, 12))], 1)
            cv2.polylines(img, [pts.astype(np.int32)], False, ink, 2, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + int(w * 0.15), y + int(h * 0.15)), ink, 2, cv2.LINE_AA)
        else:
            cv2.putText(img, _WORDS[int(rng.integers(len(_WORDS)))], (x, y), cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
                        h / 160.0, ink, 2, cv2.LINE_AA)
    return img


def _screen(rng, w, h):
    pal = _palette(rng, 4)
    img = np.full((h, w, 3), (25, 28, 34), np.uint8)
    lh = max(3, h // 18)
    for i in range(1, h // lh - 1):
        indent = int(rng.integers(0, 4)) * w // 16
        length = int(rng.uniform(0.1, 0.6) * w)
        cv2.rectangle(img, (w // 20 + indent, i * lh), (w // 20 + indent + length, i * lh + lh // 2),
                      pal[int(rng.integers(4))], -1)
    return img


def _books(rng, w, h):
    img = np.full((h, w, 3), (40, 32, 26), np.uint8)
    x = 0
    while x < w:
        bw = int(rng.uniform(0.02, 0.05) * w)
        bh = int(rng.uniform(0.7, 1.0) * h)
        col = _palette(rng, 1)[0]
        cv2.rectangle(img, (x, h - bh), (x + bw - 1, h - 1), col, -1)
        cv2.rectangle(img, (x, h - int(bh * 0.8)), (x + bw - 1, h - int(bh * 0.75)), (220, 210, 170), -1)
        x += bw + int(rng.integers(0, 2))
    return img


def _rug(rng, w, h):
    pal = _palette(rng, 3)
    img = np.full((h, w, 3), pal[0], np.uint8)
    b = max(2, min(w, h) // 10)
    cv2.rectangle(img, (b, b), (w - b, h - b), pal[1], max(2, b // 2))
    cv2.ellipse(img, (w // 2, h // 2), (w // 5, h // 5), 0, 0, 360, pal[2], -1, cv2.LINE_AA)
    noise = rng.normal(0, 6, (h, w, 1))
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def artwork_size(art: Artwork, long_side_px: int) -> tuple[int, int]:
    """(width, height) in pixels, multiples of 4."""
    n = max(16, long_side_px // 4 * 4)
    if art.aspect >= 1:
        return n, max(8, int(n / art.aspect) // 4 * 4)
    return max(8, int(n * art.aspect) // 4 * 4), n


def artwork_image(art: Artwork, long_side_px: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB, deterministic in the artwork record."""
    rng = np.random.default_rng(art.seed)
    w, h = artwork_size(art, long_side_px)
    if art.kind == "painting":
        return _painting(rng, w, h)
    if art.kind == "poster":
        return _poster(rng, w, h)
    if art.kind == "sign":
        return _sign(rng, w, h, art.text)
    if art.kind == "whiteboard":
        return _whiteboard(rng, w, h)
    if art.kind == "screen":
        return _screen(rng, w, h)
    if art.kind == "books":
        return _books(rng, w, h)
    if art.kind == "rug":
        return _rug(rng, w, h)
    raise ValueError(f"artwork kind {art.kind!r} not in {ART_KINDS}")
