"""``covpr-sim validate``: is a dataset folder complete and intact? Returns a list of problems (empty = ok).

Checks, in order: the manifest (format version, paths inside the folder, scene-disjoint splits); every
listed file exists as a regular file inside the folder (not a symbolic link) with its sha256, and nothing
unlisted lies beside them; the JSON-lines records parse, their counts match the manifest and they point at
listed images; every image decodes with the spec's size (depth: 16-bit); every camera stands in its scene's free space,
``camera.height_m`` above the floor under it (the scene's ``free_space.npz`` ``floor_z_m``, or z = 0 where
it has none), within ``CAMERA_Z_TOLERANCE_M``: a camera at the main floor's height over a raised level is
under or inside geometry; query groups are well formed (team size, agent order, distances that match the
poses, an ego positive within the positive radius).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .records import (
    FREE_SPACE_NPZ,
    MANIFEST_FILE,
    RecordError,
    read_manifest,
    read_split,
    sha256_file,
)
from .spec import spec_from_data

MAX_PROBLEMS = 50
CAMERA_Z_TOLERANCE_M = 0.05
"""How far a camera may sit from ``camera.height_m`` above the floor under it (metres): the generator puts it
there to 0.1 mm; the slack accepts scan floors a few centimetres uneven in datasets written before cameras
followed the local floor, and no camera under a raised level or a step (10 cm and more)."""


def _linked(root: Path, rel: str) -> bool:
    """Is ``root/rel`` or any folder on the way to it (below ``root``) a symbolic link?"""
    p = root
    for part in rel.split("/"):
        p = p / part
        if p.is_symlink():
            return True
    return False


def validate(root: str | os.PathLike, check_images: bool = True) -> list[str]:
    root = Path(root)
    try:
        manifest = read_manifest(root)
    except RecordError as e:
        return [str(e)]
    problems: list[str] = []

    def bad(msg: str) -> bool:
        problems.append(msg)
        return len(problems) >= MAX_PROBLEMS

    try:
        spec = spec_from_data(dict(manifest.spec))
    except (RecordError, ValueError) as e:
        return [f"manifest.spec: {e}"]

    # files: listed ones exist and match; nothing unlisted
    real_root = root.resolve()
    for rel, sha in manifest.files.items():
        p = root / rel
        if _linked(root, rel) or (p.exists() and not p.resolve().is_relative_to(real_root)):
            if bad(f"{rel}: a symbolic link (dataset files must be regular files inside the dataset folder)"):
                return problems
        elif not p.is_file():
            if bad(f"{rel}: missing"):
                return problems
        elif sha256_file(p) != sha:
            if bad(f"{rel}: sha256 differs from the manifest (corrupted or modified)"):
                return problems
    listed = set(manifest.files) | {MANIFEST_FILE}
    for dirpath, _, names in os.walk(root):
        for n in names:
            rel = os.path.relpath(os.path.join(dirpath, n), root).replace(os.sep, "/")
            if rel not in listed and bad(f"{rel}: not listed in the manifest"):
                return problems

    intr = spec.camera.intrinsics
    free_cache: dict[str, tuple[np.ndarray, np.ndarray, float, np.ndarray | None]] = {}
    height = spec.camera.height_m

    def cell(scene_id: str, x: float, y: float) -> tuple[int, int] | None:
        if scene_id not in free_cache:
            with np.load(root / FREE_SPACE_NPZ.format(scene_id=scene_id)) as z:
                floor = np.asarray(z["floor_z_m"], np.float32) if "floor_z_m" in z.files else None
                free_cache[scene_id] = (z["free"], np.asarray(z["origin_xy_m"], float), float(z["resolution_m"]),
                                        floor)
        free, origin, res, _ = free_cache[scene_id]
        c, r = int(math.floor((x - origin[0]) / res)), int(math.floor((y - origin[1]) / res))
        return (r, c) if 0 <= r < free.shape[0] and 0 <= c < free.shape[1] else None

    def pose_free(scene_id: str, x: float, y: float) -> bool:
        rc = cell(scene_id, x, y)
        return rc is not None and bool(free_cache[scene_id][0][rc])

    def pose_height(scene_id: str, pose) -> str | None:
        """None when the camera stands camera.height_m above the floor under it (a free pose), else why not."""
        rc = cell(scene_id, pose.x_m, pose.y_m)
        floor_grid = free_cache[scene_id][3]
        floor = 0.0 if floor_grid is None or rc is None else float(floor_grid[rc])
        if not math.isfinite(floor) or abs(pose.z_m - (floor + height)) <= CAMERA_Z_TOLERANCE_M:
            return None
        where = ("below the floor under it: under or inside geometry" if pose.z_m <= floor else
                 "under or inside geometry" if pose.z_m < floor + height - CAMERA_Z_TOLERANCE_M else "too high")
        return (f"camera at z = {pose.z_m:g} m, but camera.height_m = {height:g} m above the floor under it "
                f"(z = {floor:.3f} m, free_space.npz) is z = {floor + height:.3f} m ({where})")

    def check_image(rel: str, depth: bool) -> str | None:
        if rel not in manifest.files:
            return f"{rel}: referenced by a record but not listed in the manifest"
        if not check_images or not (root / rel).is_file():
            return None
        import cv2

        img = cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED)
        if img is None:
            return f"{rel}: does not decode as an image"
        want = (intr.height, intr.width) if depth else (intr.height, intr.width, 3)
        if img.shape != want or img.dtype != (np.uint16 if depth else np.uint8):
            return f"{rel}: expected {'x'.join(map(str, want))} {'uint16' if depth else 'uint8'}, got {img.shape} {img.dtype}"
        return None

    teams = set(spec.robots.team_size)
    for split, scene_ids in manifest.splits.items():
        try:
            db, groups = read_split(root, split, verify=False)
        except (RecordError, OSError) as e:
            if bad(f"{split}: {e}"):
                return problems
            continue
        counts = manifest.counts.get(split, {})
        if counts.get("database") != len(db) or counts.get("queries") != len(groups):
            bad(f"{split}: {len(db)} database frames and {len(groups)} query groups, manifest says "
                f"{counts.get('database')} and {counts.get('queries')}")
        scenes = set(scene_ids)
        ids: set[str] = set()
        db_xy: dict[str, list[tuple[float, float]]] = {}
        for f in db:
            msgs = []
            if f.scene_id not in scenes:
                msgs.append(f"{split}/database {f.frame_id}: scene {f.scene_id!r} is not in split {split!r}")
            elif not pose_free(f.scene_id, f.pose.x_m, f.pose.y_m):
                msgs.append(f"{split}/database {f.frame_id}: pose outside free space")
            elif (why := pose_height(f.scene_id, f.pose)) is not None:
                msgs.append(f"{split}/database {f.frame_id}: {why}")
            if f.frame_id in ids:
                msgs.append(f"{split}/database {f.frame_id}: duplicate frame id")
            ids.add(f.frame_id)
            msgs += [m for m in (check_image(f.rgb, False), f.depth and check_image(f.depth, True)) if m]
            db_xy.setdefault(f.scene_id, []).append((f.pose.x_m, f.pose.y_m))
            if any(bad(m) for m in msgs):
                return problems
        radius = spec.queries.positive_radius_m
        for g in groups:
            msgs = []
            where = f"{split}/queries {g.query_id}"
            if g.scene_id not in scenes:
                msgs.append(f"{where}: scene {g.scene_id!r} is not in split {split!r}")
            if len(g.agents) not in teams:
                msgs.append(f"{where}: {len(g.agents)} agents, spec allows {sorted(teams)}")
            if [a.agent for a in g.agents] != list(range(len(g.agents))):
                msgs.append(f"{where}: agents must be numbered 0..N with the ego first")
            if any(g.sees[i][i] for i in range(len(g.agents))):
                msgs.append(f"{where}: an agent cannot see its own body (sees diagonal)")
            e = g.ego.pose
            for n, a in enumerate(g.collaborators):
                d = math.hypot(a.pose.x_m - e.x_m, a.pose.y_m - e.y_m)
                if abs(d - g.distance_m[n]) > 1e-3:
                    msgs.append(f"{where}: distance_m[{n}] = {g.distance_m[n]} but the poses are {d:.4f} m apart")
            if g.scene_id in scenes:
                for a in g.agents:
                    if not pose_free(g.scene_id, a.pose.x_m, a.pose.y_m):
                        msgs.append(f"{where}: agent {a.agent} outside free space")
                    elif (why := pose_height(g.scene_id, a.pose)) is not None:
                        msgs.append(f"{where}: agent {a.agent} {why}")
                xy = np.asarray(db_xy.get(g.scene_id, []), dtype=float).reshape(-1, 2)
                if len(xy) == 0 or np.hypot(*(xy - [e.x_m, e.y_m]).T).min() > radius + 1e-6:
                    msgs.append(f"{where}: no database image within {radius} m of the ego")
            for a in g.agents:
                msgs += [m for m in (check_image(a.rgb, False), a.depth and check_image(a.depth, True)) if m]
            if any(bad(m) for m in msgs):
                return problems
    return problems
