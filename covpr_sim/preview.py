"""``covpr-sim preview``: a montage of query groups, one row each: the group's id, distances and conditions;
every agent's view, and under them the database images nearest to the ego's view (green: within the
positive radius); then the scene's top-down map with the ego (red), its collaborators (blue), view
directions, and the database images within the positive radius (green dots)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from .errors import UsageError
from .imageio import encode_rgb_png, imread
from .records import (
    FREE_SPACE_NPZ,
    SCENE_JSON,
    RecordError,
    read_manifest,
    read_split,
    resolve_in,
    write_atomic,
)
from .spec import QueriesSpec

EGO, COLLAB, POSITIVE = (220, 40, 40), (40, 90, 230), (30, 170, 60)  # RGB


def _topdown(root: Path, scene_id: str):
    import scenes

    grid = scenes.OccupancyGrid.load_npz(root / FREE_SPACE_NPZ.format(scene_id=scene_id))
    layout = None
    text = (root / SCENE_JSON.format(scene_id=scene_id)).read_text(encoding="utf-8")
    if '"kind":"external"' not in text:
        layout = scenes.SceneLayout.from_json(text)
    return scenes.render_topdown(layout, grid, px_per_m=20)


DATABASE_TILES = 3
"""Database images shown per group: those within the positive radius of the ego whose view direction is
nearest to the ego's (then the nearest in position)."""
TEXT_PX = 170
"""Width of the text column at the left of each row."""


def nearest_database(frames, ego, radius_m: float, n: int = DATABASE_TILES) -> list:
    """Up to ``n`` database frames of the ego's scene within ``radius_m`` of it: the smallest yaw difference
    first, then the smallest distance."""
    out = []
    for f in frames:
        if f.scene_id != ego.scene_id:
            continue
        d = math.hypot(f.pose.x_m - ego.pose.x_m, f.pose.y_m - ego.pose.y_m)
        if d <= radius_m:
            dyaw = abs((f.pose.yaw_rad - ego.pose.yaw_rad + math.pi) % (2 * math.pi) - math.pi)
            out.append((round(dyaw, 6), d, f.frame_id, f))
    return [f for *_, f in sorted(out, key=lambda t: t[:3])[:n]]


def _tile(root: Path, rel: str, tile_px: int, color, label: str) -> np.ndarray:
    img = imread(resolve_in(root, rel), cv2.IMREAD_COLOR)  # no OpenCV WARN line before the error
    if img is None:
        raise RecordError(f"{rel}: missing or does not decode; run covpr-sim validate")
    tile = cv2.resize(img[..., ::-1], (tile_px, tile_px), interpolation=cv2.INTER_NEAREST)
    cv2.rectangle(tile, (0, 0), (tile_px - 1, tile_px - 1), color, 3)
    cv2.putText(tile, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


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
    queries = manifest.spec.get("queries") if isinstance(manifest.spec, Mapping) else None
    radius = float((queries or {}).get("positive_radius_m", QueriesSpec.positive_radius_m))  # other writers: the default
    db_xy = {}
    for f in db:
        db_xy.setdefault(f.scene_id, []).append((f.pose.x_m, f.pose.y_m))
    step = max(1, len(qs) // groups)
    chosen = qs[::step][:groups]
    cols = max(max(len(g.agents) for g in chosen), DATABASE_TILES)
    h = 2 * tile_px
    cache = {}
    for g in chosen:
        if g.scene_id not in cache:
            cache[g.scene_id] = _topdown(root, g.scene_id)
    # the map column is as wide as the widest map needs at this height (at most 3 tiles), so a narrow
    # map leaves no empty half
    map_w = min(3 * tile_px, max(int(math.ceil(h * td.image.shape[1] / td.image.shape[0])) for td in cache.values()))
    rows = []
    for g in chosen:
        views = np.full((h, cols * tile_px, 3), 255, np.uint8)
        for k, a in enumerate(g.agents):
            views[:tile_px, k * tile_px:(k + 1) * tile_px] = _tile(
                root, a.rgb, tile_px, EGO if a.agent == 0 else COLLAB, "ego" if a.agent == 0 else f"a{a.agent}")
        for k, f in enumerate(nearest_database(db, g.ego, radius)):
            d = math.hypot(f.pose.x_m - g.ego.pose.x_m, f.pose.y_m - g.ego.pose.y_m)
            views[tile_px:, k * tile_px:(k + 1) * tile_px] = _tile(root, f.rgb, tile_px, POSITIVE, f"db {d:.1f} m")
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
        scale = min(h / m.shape[0], map_w / m.shape[1])  # fit the whole map, keep its aspect ratio
        m = cv2.resize(m, (max(1, int(m.shape[1] * scale)), max(1, int(m.shape[0] * scale))),
                       interpolation=cv2.INTER_AREA)
        m = np.pad(m, ((0, h - m.shape[0]), (0, map_w - m.shape[1]), (0, 0)), constant_values=255)
        text = np.full((h, TEXT_PX, 3), 255, np.uint8)
        lines = [g.query_id, "d = " + ", ".join(f"{d:.1f}" for d in g.distance_m) + " m"]
        lines += [f"{k} = {v}" for k, v in g.condition.items() if k in ("distance_bin_m", "occluders", "moved",
                                                                         "light_scale")]
        lines += ["", "top: the agents", f"below: database < {radius:g} m"]
        for i, line in enumerate(lines):
            cv2.putText(text, line, (6, 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([text, views, m], axis=1))
    montage = np.concatenate(rows, axis=0)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, encode_rgb_png(np.ascontiguousarray(montage)))  # raises on a read-only folder or a full disk
    return len(chosen)
