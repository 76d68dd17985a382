"""``build_mesh(layout) -> trimesh.Scene``: the deterministic triangle mesh of a layout.

Nodes (sorted names, one geometry each, ``metadata["class_id"]`` from :mod:`scenes.semantics`):
``room_<id>_floor|ceiling|walls``, ``door_<id>`` (reveals, threshold and trim), ``item_<id>_<cls>``
(plus ``item_<id>_monitor`` for desks), ``fixtures`` (ceiling light panels) and ``exterior``.

Surfaces face the viewer inside rooms (counter-clockwise winding seen from inside, so back-face culling
works); rooms are closed boxes joined by door tunnels, so every ray from inside hits something. All faces
share one texture atlas (:mod:`scenes.atlas`); tiling materials repeat every ``material.tile_m`` metres by
splitting faces at tile boundaries. Same layout, same bytes: no randomness except seeded per-item detail.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh
from PIL import Image

from .artwork import artwork_image
from .atlas import AtlasEntry, pack
from .cache import KeptCache
from .generate import shared_material
from .layout import FurnitureItem, SceneLayout
from .materials import texture
from .semantics import CLASS_IDS

Z = np.array([0.0, 0.0, 1.0])
SEAM_M = 0.01  # hidden overlap where surfaces meet


class _AtlasMaterial(trimesh.visual.material.PBRMaterial):
    """PBR material whose hash is computed once: trimesh hashes the material (texture bytes included) for
    every mesh it exports, which made GLB export of a 150-node office take seconds."""

    def __hash__(self) -> int:
        h = self.__dict__.get("_fixed_hash")
        if h is None:
            h = super().__hash__()
            self.__dict__["_fixed_hash"] = h
        return h


class Atlas:
    """The packed texture plus lookups for materials and artworks."""

    def __init__(self, layout: SceneLayout) -> None:
        n = layout.spec.texture_size_px
        imgs: list[tuple[object, np.ndarray, bool]] = [(("m", m.material_id), texture(m, n), True) for m in layout.materials]
        imgs += [(("a", a.art_id), artwork_image(a, max(32, n // 2)), False) for a in layout.artworks]
        self.image, self.entries = pack(imgs)
        self.size = (self.image.shape[1], self.image.shape[0])
        self.tile = {m.material_id: m.tile_m for m in layout.materials}
        image = Image.fromarray(self.image)
        # scene.glb stores the atlas as PNG: zlib level 1 instead of Pillow's default 6 (same pixels,
        # deterministic bytes; GLB export time in benchmarks/scene_build.py); Pillow reads save options from
        # encoderinfo
        image.encoderinfo = {"compress_level": 1}
        self.material = _AtlasMaterial(name="atlas", baseColorTexture=image, metallicFactor=0.0, roughnessFactor=0.9)

    def mat(self, mid: int) -> tuple[AtlasEntry, float]:
        return self.entries[("m", mid)], self.tile[mid]

    def art(self, aid: int) -> AtlasEntry:
        return self.entries[("a", aid)]


_ATLASES: KeptCache[Atlas] = KeptCache(2)  # scenes may be built on two threads (the generator's lookahead)


def atlas_for(layout: SceneLayout) -> Atlas:
    """The layout's atlas, reused while the same materials and artworks come again: a scene's variant with
    furniture moved (appearance change) has the same surfaces, and textures are most of a build's time."""
    key = (layout.spec.texture_size_px, tuple(layout.materials), tuple(layout.artworks))
    return _ATLASES.get_or_build(key, lambda: Atlas(layout))


class Builder:
    """Accumulates textured quads and triangles for one node."""

    def __init__(self, atlas: Atlas) -> None:
        self.atlas = atlas
        self.v: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.count = 0
        self.f: list[np.ndarray] = []

    def quads(self, origin, u, v, s0, s1, t0, t1, entry: AtlasEntry, tile: float | None) -> None:
        """Rectangle origin + s*u + t*v, s in [s0, s1], t in [t0, t1] (u, v unit vectors, normal u x v).
        tile: texture repeat in metres (split at multiples of it), None = stretch the image once."""
        if s1 - s0 < 1e-6 or t1 - t0 < 1e-6:
            return
        origin, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
        if tile is None:
            ss, ts = np.array([s0, s1]), np.array([t0, t1])
            fs = [(0.0, 1.0)]
            ft = [(0.0, 1.0)]
        else:
            ss = _breaks(s0, s1, tile)
            ts = _breaks(t0, t1, tile)
            fs = _fracs(ss, tile)
            ft = _fracs(ts, tile)
        ns, nt = len(ss) - 1, len(ts) - 1
        si, ti = np.meshgrid(np.arange(ns), np.arange(nt), indexing="ij")
        si, ti = si.ravel(), ti.ravel()
        a0, a1 = ss[si], ss[si + 1]
        b0, b1 = ts[ti], ts[ti + 1]
        cs = np.stack([a0, a1, a1, a0], 1)  # (Q, 4)
        ct = np.stack([b0, b0, b1, b1], 1)
        verts = origin + cs[..., None] * u + ct[..., None] * v  # (Q, 4, 3)
        fs_a = np.array(fs)[si]
        ft_a = np.array(ft)[ti]
        fu = np.stack([fs_a[:, 0], fs_a[:, 1], fs_a[:, 1], fs_a[:, 0]], 1)
        fv = np.stack([ft_a[:, 0], ft_a[:, 0], ft_a[:, 1], ft_a[:, 1]], 1)
        q = len(si)
        self.v.append(verts.reshape(-1, 3))
        self.uv.append(entry.uv(fu.ravel(), fv.ravel(), self.atlas.size))
        base = self.count + 4 * np.arange(q)[:, None]
        self.f.append(np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=0))
        self.count += 4 * q

    def solid_tris(self, verts: np.ndarray, faces: np.ndarray, entry: AtlasEntry) -> None:
        """Arbitrary triangles, all mapped to the centre of ``entry`` (flat colour)."""
        self.v.append(np.asarray(verts, dtype=np.float64))
        uv = entry.uv(np.array([0.5]), np.array([0.5]), self.atlas.size)
        self.uv.append(np.repeat(uv, len(verts), axis=0))
        self.f.append(np.asarray(faces, dtype=np.int64) + self.count)
        self.count += len(verts)

    def box(self, c, size, mid: int, front_art: tuple[AtlasEntry, tuple[float, float, float, float]] | None = None,
            top_art: AtlasEntry | None = None, skip_bottom: bool = True) -> None:
        """Axis-aligned box (local frame) centred at c with material ``mid``; optional art on +y / +z."""
        entry, tile = self.atlas.mat(mid)
        cx, cy, cz = c
        hx, hy, hz = (s / 2 for s in size)
        X, Y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
        faces = [
            ((cx + hx, cy - hy, cz - hz), Y, Z, 2 * hy, 2 * hz, "+x"),
            ((cx - hx, cy + hy, cz - hz), -Y, Z, 2 * hy, 2 * hz, "-x"),
            ((cx + hx, cy + hy, cz - hz), -X, Z, 2 * hx, 2 * hz, "+y"),
            ((cx - hx, cy - hy, cz - hz), X, Z, 2 * hx, 2 * hz, "-y"),
            ((cx - hx, cy - hy, cz + hz), X, Y, 2 * hx, 2 * hy, "+z"),
            ((cx - hx, cy + hy, cz - hz), X, -Y, 2 * hx, 2 * hy, "-z"),
        ]
        for o, u, v, lu, lv, name in faces:
            if name == "-z" and skip_bottom:
                continue
            if name == "+y" and front_art is not None:
                self._art_quad(o, u, v, lu, lv, *front_art)
            elif name == "+z" and top_art is not None:
                self._art_quad(o, u, v, lu, lv, top_art, (0.0, 0.0, 1.0, 1.0))
            else:
                self.quads(o, u, v, 0.0, lu, 0.0, lv, entry, min(tile, 1.0) if tile else None)

    def _art_quad(self, o, u, v, lu, lv, entry: AtlasEntry, sub: tuple[float, float, float, float]) -> None:
        """One quad showing the sub-rectangle (fu0, fv0, fu1, fv1) of an artwork."""
        o, u, v = (np.asarray(a, dtype=np.float64) for a in (o, u, v))
        verts = np.array([o, o + u * lu, o + u * lu + v * lv, o + v * lv])
        fu0, fv0, fu1, fv1 = sub
        self.v.append(verts)
        self.uv.append(entry.uv(np.array([fu0, fu1, fu1, fu0]), np.array([fv0, fv0, fv1, fv1]), self.atlas.size))
        self.f.append(np.array([[0, 1, 2], [0, 2, 3]]) + self.count)
        self.count += 4

    def frustum(self, c, r0: float, r1: float, h: float, mid: int, sections: int = 10) -> None:
        """Vertical truncated cone (bottom radius r0, top r1, height h) from c upward, flat colour."""
        a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
        ca, sa = np.cos(a), np.sin(a)
        bot = np.stack([c[0] + r0 * ca, c[1] + r0 * sa, np.full(sections, c[2])], 1)
        top = np.stack([c[0] + r1 * ca, c[1] + r1 * sa, np.full(sections, c[2] + h)], 1)
        verts = np.concatenate([bot, top, [[c[0], c[1], c[2] + h]]])
        i = np.arange(sections)
        j = (i + 1) % sections
        side = np.concatenate([np.stack([i, j, j + sections], 1), np.stack([i, j + sections, i + sections], 1)])
        cap = np.stack([i + sections, j + sections, np.full(sections, 2 * sections)], 1)
        self.solid_tris(verts, np.concatenate([side, cap]), self.atlas.mat(mid)[0])

    def blob(self, c, radii, mid: int, rng: np.random.Generator) -> None:
        """A jittered ellipsoid (foliage), 80 triangles."""
        ico = trimesh.creation.icosphere(subdivisions=1)
        v = ico.vertices * (1 + rng.uniform(-0.15, 0.15, (len(ico.vertices), 1))) * np.asarray(radii) + np.asarray(c)
        self.solid_tris(v, ico.faces, self.atlas.mat(mid)[0])

    def mesh(self, class_name: str, transform: np.ndarray | None = None) -> trimesh.Trimesh | None:
        if not self.v:
            return None
        v = np.concatenate(self.v)
        if transform is not None:
            v = v @ transform[:3, :3].T + transform[:3, 3]
        m = trimesh.Trimesh(
            vertices=np.round(v, 5), faces=np.concatenate(self.f),
            visual=trimesh.visual.TextureVisuals(uv=np.concatenate(self.uv), material=self.atlas.material),
            process=False,
        )
        m.metadata["class_id"] = CLASS_IDS[class_name]
        m.metadata["class_name"] = class_name
        return m


def _breaks(a: float, b: float, tile: float) -> np.ndarray:
    k0, k1 = math.floor(a / tile + 1e-9) + 1, math.ceil(b / tile - 1e-9)
    inner = np.arange(k0, k1) * tile
    return np.concatenate([[a], inner[(inner > a + 1e-6) & (inner < b - 1e-6)], [b]])


def _fracs(br: np.ndarray, tile: float) -> list[tuple[float, float]]:
    out = []
    for lo, hi in zip(br[:-1], br[1:], strict=True):
        k = math.floor(lo / tile + 1e-9)
        out.append((lo / tile - k, min(hi / tile - k, 1.0)))
    return out


# --- building parts ---------------------------------------------------------------------------------


def _room_nodes(layout: SceneLayout, atlas: Atlas, room) -> dict[str, trimesh.Trimesh]:
    spec = layout.spec
    t, H = spec.wall_thickness_m, spec.ceiling_height_m
    x0, y0, x1, y1 = room.interior(t)
    out = {}
    b = Builder(atlas)
    e, tile = atlas.mat(room.floor_material)
    b.quads((0, 0, 0), (1, 0, 0), (0, 1, 0), x0 - SEAM_M, x1 + SEAM_M, y0 - SEAM_M, y1 + SEAM_M, e, tile)
    out["floor"] = b.mesh("floor")
    b = Builder(atlas)
    e, tile = atlas.mat(room.ceiling_material)
    b.quads((0, 0, H), (1, 0, 0), (0, -1, 0), x0 - SEAM_M, x1 + SEAM_M, -y1 - SEAM_M, -y0 + SEAM_M, e, tile)
    out["ceiling"] = b.mesh("ceiling")
    b = Builder(atlas)
    e, tile = atlas.mat(room.wall_material)
    doors = [d for d in layout.doors if room.room_id in d.rooms]
    rx0, ry0, rx1, ry1 = room.rect
    # (origin at the left end seen from inside, inward normal, length, boundary line test)
    sides = [
        ((x1, y0), (0.0, 1.0), lambda d: d.axis == "x" and abs(d.center_xy[1] - ry0) < 1e-6),
        ((x0, y1), (0.0, -1.0), lambda d: d.axis == "x" and abs(d.center_xy[1] - ry1) < 1e-6),
        ((x0, y0), (1.0, 0.0), lambda d: d.axis == "y" and abs(d.center_xy[0] - rx0) < 1e-6),
        ((x1, y1), (-1.0, 0.0), lambda d: d.axis == "y" and abs(d.center_xy[0] - rx1) < 1e-6),
    ]
    for (ox, oy), (nx, ny), on_side in sides:
        n = np.array([nx, ny, 0.0])
        u = np.cross(Z, n)
        length = (x1 - x0) if ny else (y1 - y0)
        o = np.array([ox, oy, 0.0])
        # world phase: texture positions measured from the world origin along u
        phase = float(np.dot(o, u))
        ops = sorted((float(np.dot(np.array([*d.center_xy, 0.0]) - o, u)), d.width_m / 2, d.height_m)
                     for d in doors if on_side(d))
        # pieces overlap the floor, ceiling and neighbouring walls by SEAM_M (hidden), so no pixel-wide
        # cracks open where faces of different planes meet; door seams are covered by the trim
        cuts, s = [], -SEAM_M
        for sc, hw, dh in ops:
            cuts.append((s, sc - hw))
            b.quads(o - u * phase, u, Z, phase + sc - hw, phase + sc + hw, dh, H + SEAM_M, e, tile)
            s = sc + hw
        cuts.append((s, length + SEAM_M))
        for a_, b_ in cuts:
            b.quads(o - u * phase, u, Z, phase + a_, phase + b_, -SEAM_M, H + SEAM_M, e, tile)
    out["walls"] = b.mesh("wall")
    return out


def _door_node(layout: SceneLayout, atlas: Atlas, door) -> trimesh.Trimesh | None:
    spec = layout.spec
    t = spec.wall_thickness_m
    cx, cy = door.center_xy
    hw, dh = door.width_m / 2, door.height_m
    b = Builder(atlas)
    frame = shared_material(layout, "door_frame")
    fe, _ = atlas.mat(frame)
    floor_e, floor_tile = atlas.mat(layout.rooms[door.rooms[0]].floor_material)
    # work in a frame where the wall runs along local x; rotate for "y" doors
    if door.axis == "x":
        R = np.eye(3)
    else:
        R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    X, Y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    e = SEAM_M  # reveal faces reach under the floor and behind the trim, closing corner cracks
    b.quads((-hw, -t / 2, 0), Y, Z, -e, t + e, -e, dh + e, fe, None)  # left jamb faces +x (Y x Z)
    b.quads((hw, t / 2, 0), -Y, Z, -e, t + e, -e, dh + e, fe, None)  # right jamb faces -x
    b.quads((-hw, t / 2, dh), X, -Y, -e, 2 * hw + e, -e, t + e, fe, None)  # lintel underside faces -z
    b.quads((0, 0, 0.001), X, Y, -hw - SEAM_M, hw + SEAM_M, -t / 2 - SEAM_M, t / 2 + SEAM_M, floor_e, floor_tile)
    cw, cd = 0.07, 0.02
    for side in (-1, 1):
        yy = side * (t / 2 + cd / 2)
        for sx in (-1, 1):
            b.box((sx * (hw + cw / 2), yy, (dh + cw) / 2 - e), (cw, cd, dh + cw + e), frame, skip_bottom=False)
        b.box((0.0, yy, dh + cw / 2), (2 * hw + 2 * cw, cd, cw), frame)
    m = b.mesh("door_frame")
    if m is None:
        return None
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (cx, cy, 0.0)
    m.vertices = np.round(m.vertices @ R.T + T[:3, 3], 5)
    return m


def _item_transform(it: FurnitureItem) -> np.ndarray:
    c, s = math.cos(it.yaw_rad), math.sin(it.yaw_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (it.center_xy[0], it.center_xy[1], it.z_m)
    return T


def _item_nodes(layout: SceneLayout, atlas: Atlas, it: FurnitureItem) -> dict[str, trimesh.Trimesh]:
    w, d, h = it.size_m
    m = it.materials
    rng = np.random.default_rng(it.variant)
    b = Builder(atlas)
    extra: dict[str, Builder] = {}
    sm = lambda name: shared_material(layout, name)  # noqa: E731
    cls = it.cls
    if cls in ("table", "desk"):
        b.box((0, 0, h - 0.02), (w, d, 0.04), m[0])
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.box((sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), (h - 0.04) / 2), (0.05, 0.05, h - 0.04), m[1])
        if cls == "desk":
            mon = Builder(atlas)
            black = sm("black")
            my = -d / 2 + 0.18
            mon.box((0, my, h + 0.06), (0.08, 0.08, 0.12), black)
            art = (atlas.art(it.art), (0.0, 0.0, 1.0, 1.0)) if it.art >= 0 else None
            mon.box((0, my, h + 0.12 + 0.19), (0.62, 0.04, 0.38), black, front_art=art)
            mon.box((0, my + 0.3, h + 0.01), (0.45, 0.15, 0.02), black)
            extra["monitor"] = mon
    elif cls == "chair":
        b.box((0, 0, 0.45), (w, d, 0.06), m[0])
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.box((sx * (w / 2 - 0.03), sy * (d / 2 - 0.03), 0.21), (0.035, 0.035, 0.42), m[1])
        b.box((0, -d / 2 + 0.03, (0.48 + h) / 2), (w, 0.05, h - 0.48), m[0])
    elif cls == "sofa":
        b.box((0, 0, 0.21), (w, d, 0.42), m[0])
        b.box((0, 0.08, 0.48), (w - 0.32, d - 0.3, 0.12), m[0])
        b.box((0, -d / 2 + 0.11, h / 2), (w, 0.22, h), m[0])
        for sx in (-1, 1):
            b.box((sx * (w / 2 - 0.08), 0, 0.31), (0.16, d, 0.62), m[0])
    elif cls == "bed":
        b.box((0, 0, 0.15), (w, d, 0.3), m[0])
        b.box((0, 0.03, 0.4), (w - 0.06, d - 0.12, 0.2), m[2])
        b.box((0, d / 2 - 0.33 * d, 0.52), (w - 0.02, 0.64 * d, 0.04), m[1])
        npill = 2 if w > 1.3 else 1
        for k in range(npill):
            px = (k - (npill - 1) / 2) * (w / npill)
            b.box((px, -d / 2 + 0.3, 0.55), (min(0.6, w / npill - 0.1), 0.32, 0.1), m[2])
        b.box((0, -d / 2 + 0.03, 0.45), (w, 0.06, 0.9), m[0])
    elif cls == "shelf":
        b.box((-w / 2 + 0.015, 0, h / 2), (0.03, d, h), m[0])
        b.box((w / 2 - 0.015, 0, h / 2), (0.03, d, h), m[0])
        b.box((0, -d / 2 + 0.01, h / 2), (w - 0.06, 0.02, h), m[0])
        levels = max(3, int(h / 0.4))
        lh = (h - 0.05) / levels
        for k in range(levels + 1):
            b.box((0, 0.0, 0.025 + k * lh), (w - 0.06, d - 0.02, 0.025), m[0])
        if it.art >= 0:
            books = atlas.art(it.art)
            for k in range(levels):
                if rng.random() < 0.15:
                    continue
                bw = (w - 0.1) * rng.uniform(0.55, 1.0)
                bx = rng.uniform(-(w - 0.1 - bw) / 2, (w - 0.1 - bw) / 2)
                bh = lh * 0.78
                u0 = rng.uniform(0, 0.4)
                b.box((bx, 0.0, 0.04 + k * lh + bh / 2), (bw, d * 0.7, bh), sm("frame"),
                      front_art=(books, (u0, 0.0, u0 + 0.6 * bw / max(w, 1e-6), 1.0)))
    elif cls in ("cabinet", "counter"):
        body_h = h - 0.04 if cls == "counter" else h
        b.box((0, 0, body_h / 2), (w, d, body_h), m[0])
        if cls == "counter":
            b.box((0, 0.01, h - 0.02), (w + 0.02, d + 0.02, 0.04), m[1])
        ndoor = max(1, int(round(w / 0.55)))
        for k in range(ndoor):
            x = -w / 2 + (k + 0.5) * w / ndoor
            if k > 0:
                b.box((-w / 2 + k * w / ndoor, d / 2 + 0.003, body_h / 2), (0.01, 0.006, body_h - 0.06), sm("black"))
            hz = body_h - 0.15 if body_h < 1.2 else body_h * 0.5
            b.box((x + (0.2 * w / ndoor if k % 2 == 0 else -0.2 * w / ndoor), d / 2 + 0.012, hz), (0.02, 0.024, 0.12),
                  sm("metal"))
    elif cls == "plant":
        ph = min(0.4, 0.32 * h)
        b.frustum((0, 0, 0), 0.32 * w, 0.42 * w, ph, m[0])
        for k in range(2 + int(rng.integers(2))):
            r = w * rng.uniform(0.35, 0.5)
            zc = ph + (h - ph) * (0.35 + 0.3 * k)
            b.blob((rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), min(zc, h - r * 0.8)), (r, r, r * 1.1), m[1], rng)
    elif cls == "lamp":
        b.frustum((0, 0, 0), 0.15, 0.15, 0.03, m[0])
        b.frustum((0, 0, 0.03), 0.015, 0.015, h - 0.3, m[0], sections=6)
        b.frustum((0, 0, h - 0.28), 0.2, 0.13, 0.28, m[1])
    elif cls == "rug":
        b.box((0, 0, h / 2), (w, d, h), m[0], top_art=atlas.art(it.art) if it.art >= 0 else None)
    elif cls == "column":
        b.box((0, 0, h / 2), (w, d, h), m[0])
    elif cls == "partition":
        b.box((0, 0, 0.1 + (h - 0.1) / 2), (w, d, h - 0.1), m[0])
        for sx in (-1, 1):
            b.box((sx * (w / 2 - 0.1), 0, 0.05), (0.06, 0.5, 0.1), m[1])
    elif cls == "bench":
        b.box((0, 0, h - 0.03), (w, d, 0.06), m[0])
        for sx in (-1, 1):
            b.box((sx * (w / 2 - 0.08), 0, (h - 0.06) / 2), (0.06, d - 0.04, h - 0.06), m[1])
    elif cls in ("painting", "whiteboard"):
        frame = m[0] if cls == "painting" else sm("metal")
        b.box((0, 0, h / 2), (w, d, h), frame)
        if it.art >= 0:
            inset = 0.04 if cls == "painting" else 0.025
            b._art_quad((w / 2 - inset, d / 2 + 0.002, inset), (-1, 0, 0), (0, 0, 1), w - 2 * inset, h - 2 * inset,
                        atlas.art(it.art), (0.0, 0.0, 1.0, 1.0))
    elif cls in ("poster", "sign"):
        art = (atlas.art(it.art), (0.0, 0.0, 1.0, 1.0)) if it.art >= 0 else None
        b.box((0, 0, h / 2), (w, d, h), m[0], front_art=art)
    else:
        b.box((0, 0, h / 2), (w, d, h), m[0])
    T = _item_transform(it)
    out = {cls: b.mesh(cls, T)}
    for name, eb in extra.items():
        out[name] = eb.mesh(name, T)
    return out


def _fixtures(layout: SceneLayout, atlas: Atlas) -> trimesh.Trimesh | None:
    b = Builder(atlas)
    H = layout.spec.ceiling_height_m
    mid = shared_material(layout, "fixture")
    for lt in layout.lights:
        room = layout.rooms[lt.room_id]
        long_x = (room.rect[2] - room.rect[0]) >= (room.rect[3] - room.rect[1])
        size = (1.2, 0.3) if room.kind == "corridor" and long_x else ((0.3, 1.2) if room.kind == "corridor" else (0.6, 0.6))
        b.box((lt.position_m[0], lt.position_m[1], H - 0.015), (size[0], size[1], 0.03), mid, skip_bottom=False)
    return b.mesh("light_fixture")


def _exterior(layout: SceneLayout, atlas: Atlas) -> trimesh.Trimesh | None:
    (x0, y0), (x1, y1) = layout.bounds_xy_m
    H = layout.spec.ceiling_height_m
    b = Builder(atlas)
    e, tile = atlas.mat(shared_material(layout, "exterior"))
    X, Y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    b.quads((x0, y0, 0), X, Z, 0, x1 - x0, 0, H, e, tile)  # faces -y
    b.quads((x1, y1, 0), -X, Z, 0, x1 - x0, 0, H, e, tile)  # faces +y
    b.quads((x0, y1, 0), -Y, Z, 0, y1 - y0, 0, H, e, tile)  # faces -x
    b.quads((x1, y0, 0), Y, Z, 0, y1 - y0, 0, H, e, tile)  # faces +x
    b.quads((0, 0, H + 0.02), X, Y, x0, x1, y0, y1, e, tile)  # roof
    return b.mesh("exterior")


def build_mesh(layout: SceneLayout) -> trimesh.Scene:
    """The building as a trimesh.Scene in world coordinates (identity node transforms), deterministic."""
    atlas = atlas_for(layout)
    nodes: dict[str, trimesh.Trimesh | None] = {}
    for room in layout.rooms:
        for part, m in _room_nodes(layout, atlas, room).items():
            nodes[f"room_{room.room_id:03d}_{part}"] = m
    for door in layout.doors:
        nodes[f"door_{door.door_id:03d}"] = _door_node(layout, atlas, door)
    for it in layout.furniture:
        for part, m in _item_nodes(layout, atlas, it).items():
            nodes[f"item_{it.item_id:04d}_{part}"] = m
    nodes["fixtures"] = _fixtures(layout, atlas)
    nodes["exterior"] = _exterior(layout, atlas)
    scene = trimesh.Scene()
    for name in sorted(nodes):
        m = nodes[name]
        if m is not None and len(m.faces):
            scene.add_geometry(m, node_name=name, geom_name=name)
    scene.metadata["texture_count"] = 1
    scene.metadata["atlas_size_px"] = list(atlas.size)
    return scene


def export_glb(scene: trimesh.Scene) -> bytes:
    """GLB bytes of a built scene (deterministic for a deterministic scene)."""
    return scene.export(file_type="glb")
