"""``covpr-sim preview``: a montage of query groups, one row each: every agent's view, then the scene's
top-down map with the ego (red), its collaborators (blue, with their index), view directions, and the
database images within the positive radius (green)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from .errors import UsageError
from .imageio import encode_rgb_png
from .records import (
    FREE_SPACE_NPZ,
    SCENE_JSON,
    RecordError,
    read_manifest,
    read_split,
    resolve_in,
    write_atomic,
)

EGO, COLLAB, POSITIVE = (220, 40, 40), (40, 90, 230), (30, 170, 60)  # RGB


def _topdown(root: Path, scene_id: str):
    import scenes

    grid = scenes.OccupancyGrid.load_npz(root / FREE_SPACE_NPZ.format(scene_id=scene_id))
    layout = None
    text = (root / SCENE_JSON.format(scene_id=scene_id)).read_text(encoding="utf-8")
    if '"kind":"external"' not in text:
        layout = scenes.SceneLayout.from_json(text)
    return scenes.render_topdown(layout, grid, px_per_m=20)


def preview(root: str | os.PathLike, out: str | os.PathLike, split: str = "test", groups: int = 6,
            tile_px: int = 160) -> int:
    """Write the montage PNG; returns the number of groups shown."""
    root = Path(root)
    manifest = read_manifest(root)
    if split not in manifest.splits:
        raise UsageError(f"--split: {split!r} not in this dataset; have {', '.join(manifest.splits)}")
    db, qs = read_split(root, split, manifest)
    if not qs:
        raise UsageError(f"--split: {split!r} has no query groups")
    radius = float(manifest.spec["queries"]["positive_radius_m"])
    db_xy = {}
    for f in db:
        db_xy.setdefault(f.scene_id, []).append((f.pose.x_m, f.pose.y_m))
    step = max(1, len(qs) // groups)
    chosen = qs[::step][:groups]
    width_tiles = max(len(g.agents) for g in chosen) + 2
    rows, cache = [], {}
    for g in chosen:
        tiles = []
        for a in g.agents:
            img = cv2.imread(str(resolve_in(root, a.rgb)), cv2.IMREAD_COLOR)
            if img is None:
                raise RecordError(f"{a.rgb}: missing or does not decode; run covpr-sim validate")
            img = img[..., ::-1]
            tile = cv2.resize(img, (tile_px, tile_px), interpolation=cv2.INTER_NEAREST)
            color = EGO if a.agent == 0 else COLLAB
            cv2.rectangle(tile, (0, 0), (tile_px - 1, tile_px - 1), color, 3)
            cv2.putText(tile, "ego" if a.agent == 0 else f"a{a.agent}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
        if g.scene_id not in cache:
            cache[g.scene_id] = _topdown(root, g.scene_id)
        td = cache[g.scene_id]
        m = np.ascontiguousarray(td.image.copy())
        pts = np.asarray(db_xy.get(g.scene_id, []), dtype=float).reshape(-1, 2)
        e = g.ego.pose
        pos = pts[np.hypot(*(pts - [e.x_m, e.y_m]).T) <= radius] if len(pts) else pts
        for p in td.world_to_px(pos) if len(pos) else []:
            cv2.circle(m, (int(p[0]), int(p[1])), 3, POSITIVE, -1)
        for a in g.agents:
            p = a.pose
            c = td.world_to_px(np.array([[p.x_m, p.y_m]]))[0]
            tip = td.world_to_px(np.array([[p.x_m + 0.8 * math.cos(p.yaw_rad), p.y_m + 0.8 * math.sin(p.yaw_rad)]]))[0]
            color = EGO if a.agent == 0 else COLLAB
            cv2.circle(m, (int(c[0]), int(c[1])), 5, color, -1)
            cv2.line(m, (int(c[0]), int(c[1])), (int(tip[0]), int(tip[1])), color, 2)
        h, w = 2 * tile_px, 3 * tile_px
        scale = min(h / m.shape[0], w / m.shape[1])  # fit the whole map, keep its aspect ratio
        m = cv2.resize(m, (max(1, int(m.shape[1] * scale)), max(1, int(m.shape[0] * scale))),
                       interpolation=cv2.INTER_AREA)
        m = np.pad(m, ((0, h - m.shape[0]), (0, w - m.shape[1]), (0, 0)), constant_values=255)
        views = np.full((h, (width_tiles - 2) * tile_px, 3), 255, np.uint8)
        for k, t in enumerate(tiles):
            views[:tile_px, k * tile_px:(k + 1) * tile_px] = t
        lines = [g.query_id, "d = " + ", ".join(f"{d:.1f}" for d in g.distance_m) + " m"]
        lines += [f"{k} = {v}" for k, v in g.condition.items() if k in ("distance_bin_m", "occluders", "moved",
                                                                         "light_scale")]
        for i, text in enumerate(lines):
            cv2.putText(views, text, (6, tile_px + 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                        cv2.LINE_AA)
        rows.append(np.concatenate([views, m], axis=1))
    montage = np.concatenate(rows, axis=0)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, encode_rgb_png(np.ascontiguousarray(montage)))  # raises on a read-only folder or a full disk
    return len(chosen)
