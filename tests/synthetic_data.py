"""A tiny, fast, valid dataset (docs/architecture.md section 4); images vary smoothly with the camera pose.

Each scene is a rectangular room whose walls carry a procedural texture (coloured panels plus smooth
sinusoids) and whose floor and ceiling are shaded by position; a pinhole camera (hfov 90 deg) is ray-cast
against the box, so nearby poses see nearly the same image and retrieval is learnable. Written through
:mod:`covpr_sim.records` only; the manifest is written last with the sha256 of every file.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import cv2
import numpy as np

from covpr_sim import records as R

WALL_HEIGHT_M = 2.5
CAMERA_Z_M = 1.0
HFOV_DEG = 90.0


class Room:
    """A box room [0, width_m] x [0, depth_m] with a scene-specific wall texture."""

    def __init__(self, rng: np.random.Generator, width_m: float, depth_m: float) -> None:
        self.w, self.d = width_m, depth_m
        self.perimeter = 2 * (width_m + depth_m)
        self.panel_m = 0.8
        self.panels = rng.uniform(0.1, 0.9, size=(int(math.ceil(self.perimeter / self.panel_m)) + 1, 3))
        self.freq = rng.uniform(1.0, 4.0, size=(3, 3, 2))  # (channel, term, [s, z]) rad/m
        self.phase = rng.uniform(0, 2 * np.pi, size=(3, 3))
        self.floor = rng.uniform(0.2, 0.6, size=3)

    def wall(self, s: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(..., ) perimeter coordinate and height in metres -> (..., 3) colour in [0, 1]."""
        panel = self.panels[np.clip((s / self.panel_m).astype(int), 0, len(self.panels) - 1)]
        wave = np.stack([np.sin(self.freq[c, :, 0] * s[..., None] + self.freq[c, :, 1] * z[..., None]
                                + self.phase[c]).mean(-1) for c in range(3)], -1)
        return np.clip(0.7 * panel + 0.3 * (0.5 + 0.5 * wave), 0, 1)

    def render(self, x: float, y: float, yaw: float, size: int, rng: np.random.Generator) -> np.ndarray:
        """Camera at (x, y, CAMERA_Z_M) looking along yaw (rad, CCW from +X) -> (size, size, 3) uint8 RGB."""
        f = 0.5 * size / math.tan(math.radians(HFOV_DEG) / 2)
        off = (0.5 * size - (np.arange(size) + 0.5)) / f  # left of centre is positive (CCW)
        ang = yaw + np.arctan(off)  # (W,)
        c, s_ = np.cos(ang), np.sin(ang)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (self.w - x) / c, np.where(c < 0, -x / c, np.inf))
            ty = np.where(s_ > 0, (self.d - y) / s_, np.where(s_ < 0, -y / s_, np.inf))
        t = np.minimum(tx, ty)
        hx, hy = x + t * c, y + t * s_
        per = np.where(tx <= ty, np.where(c > 0, hy, self.d + self.w + (self.d - hy)),
                       np.where(s_ > 0, self.d + (self.w - hx), 2 * self.d + self.w + hx))
        t_perp = t * np.cos(ang - yaw)  # (W,) depth along the optical axis
        rows = (0.5 * size - (np.arange(size) + 0.5)) / f  # (H,) up is positive
        z = CAMERA_Z_M + rows[:, None] * t_perp[None, :]  # (H, W)
        img = self.wall(np.broadcast_to(per, z.shape), z)
        floor = (z < 0)[..., None]
        ceil = (z > WALL_HEIGHT_M)[..., None]
        shade = 0.5 + 0.5 * np.cos(np.broadcast_to(hx + hy, z.shape))[..., None]
        img = np.where(floor, self.floor * (0.6 + 0.4 * shade), img)
        img = np.where(ceil, np.full(3, 0.9), img)
        img = img * 255 + rng.normal(0, 4, img.shape)
        return np.clip(img, 0, 255).astype(np.uint8)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    path.write_bytes(buf.tobytes())


def write_synthetic_dataset(
    out: str | Path,
    *,
    scenes: dict[str, int] | None = None,
    size: int = 64,
    room_m: tuple[float, float] = (5.0, 4.0),
    grid_m: float = 1.0,
    yaws: int = 4,
    queries_per_scene: int = 12,
    max_collaborators: int = 2,
    max_distance_m: float = 1.0,
    seed: int = 0,
    study_conditions: bool = False,
) -> Path:
    """Write a dataset with ``scenes`` = split -> number of scenes (default train 2, val 1, test 1).
    ``study_conditions``: groups also record ``heading_bin_deg`` (the yaw difference to the nearest 45
    degrees), ``ego_view_depth_m``, ``same_room`` and the query-time flags, as the generator does."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = scenes or {"train": 2, "val": 1, "test": 1}
    spec = {"kind": "synthetic", "scenes": scenes, "size": size, "room_m": list(room_m), "grid_m": grid_m,
            "yaws": yaws, "queries_per_scene": queries_per_scene, "max_collaborators": max_collaborators,
            "max_distance_m": max_distance_m}
    splits: dict[str, list[str]] = {}
    counts: dict[str, dict[str, int]] = {}
    for split, n_scenes in scenes.items():
        db: list[R.Frame] = []
        qs: list[R.QueryGroup] = []
        splits[split] = []
        n_images = 0
        for si in range(n_scenes):
            sid = f"{split}_{si:02d}"
            splits[split].append(sid)
            rng = np.random.default_rng(R.derive_seed(seed, sid))
            room = Room(rng, *room_m)
            sdir = out / R.SCENE_DIR.format(scene_id=sid)
            sdir.mkdir(parents=True, exist_ok=True)
            (out / R.SCENE_JSON.format(scene_id=sid)).write_text(R.dumps({"kind": "box", "size_m": list(room_m)}))
            res = 0.1
            with open(out / R.FREE_SPACE_NPZ.format(scene_id=sid), "wb") as fh:
                np.savez(fh, free=np.ones((int(room_m[1] / res), int(room_m[0] / res)), bool),
                         origin_xy_m=np.zeros(2), resolution_m=np.float64(res))
            xs = np.arange(grid_m / 2, room_m[0], grid_m)
            ys = np.arange(grid_m / 2, room_m[1], grid_m)
            for ix, x in enumerate(xs):
                for iy, y in enumerate(ys):
                    for k in range(yaws):
                        yaw = 2 * math.pi * k / yaws
                        fid = f"{sid}_{ix}_{iy}_{k}"
                        rel = R.DATABASE_RGB.format(split=split, scene_id=sid, frame_id=fid)
                        _write_png(out / rel, room.render(x, y, yaw, size, rng))
                        db.append(R.Frame(fid, sid, 0, R.Pose(float(x), float(y), CAMERA_Z_M, yaw, 0.0), rel))
                        n_images += 1
            for qi in range(queries_per_scene):
                qid = f"{sid}_q{qi:03d}"
                ex, ey = rng.uniform(0.4, room_m[0] - 0.4), rng.uniform(0.4, room_m[1] - 0.4)
                eyaw = 2 * math.pi * rng.integers(yaws) / yaws + rng.uniform(-0.4, 0.4)
                n = int(rng.integers(1, max_collaborators + 1))
                poses = [(ex, ey, eyaw)]
                for _ in range(n):
                    d, a = rng.uniform(0.2, max_distance_m), rng.uniform(0, 2 * math.pi)
                    cx = float(np.clip(ex + d * math.cos(a), 0.2, room_m[0] - 0.2))
                    cy = float(np.clip(ey + d * math.sin(a), 0.2, room_m[1] - 0.2))
                    poses.append((cx, cy, eyaw + rng.uniform(-0.3, 0.3)))
                agents = []
                for k, (x, y, yaw) in enumerate(poses):
                    rel = R.QUERY_RGB.format(split=split, scene_id=sid, query_id=qid, agent=k)
                    _write_png(out / rel, room.render(x, y, yaw, size, rng))
                    agents.append(R.Frame(f"{qid}_a{k}", sid, k, R.Pose(x, y, CAMERA_Z_M, yaw, 0.0), rel))
                    n_images += 1
                dist = tuple(math.dist(poses[0][:2], p[:2]) for p in poses[1:])
                cond = {"distance_bin_m": int(math.ceil(max(dist))), "team_size": n + 1}
                sees = tuple((False,) * (n + 1) for _ in range(n + 1))
                if study_conditions:
                    turn = abs(math.degrees(math.remainder(poses[1][2] - eyaw, 2 * math.pi)))
                    cond.update(heading_bin_deg=45 * round(turn / 45), ego_view_depth_m=round(rng.uniform(0.5, 3), 3),
                                same_room=bool(rng.random() < 0.7), occluder=bool(rng.random() < 0.3),
                                light_changed=bool(rng.random() < 0.3), moved=False)
                    seen = bool(rng.random() < 0.5)
                    sees = tuple(tuple(seen and i == 0 and j > 0 for j in range(n + 1)) for i in range(n + 1))
                qs.append(R.QueryGroup(qid, sid, tuple(agents), dist, dist, sees,
                                       tuple(max(0.0, 1 - d / 3) for d in dist), cond))
        (out / split).mkdir(parents=True, exist_ok=True)
        R.write_jsonl(out / R.DATABASE_JSONL.format(split=split), db)
        R.write_jsonl(out / R.QUERIES_JSONL.format(split=split), qs)
        counts[split] = {"database": len(db), "queries": len(qs), "images": n_images}
    files = {p.relative_to(out).as_posix(): R.sha256_file(p) for p in sorted(out.rglob("*"))
             if p.is_file() and p.name != R.MANIFEST_FILE}
    manifest = R.Manifest(name="synthetic", code_version="test", spec=spec,
                          spec_sha256=hashlib.sha256(R.dumps(spec).encode()).hexdigest(), seed=seed,
                          splits=splits, counts=counts, files=files)
    R.write_atomic(out / R.MANIFEST_FILE, R.dumps(manifest.to_dict()))
    return out
