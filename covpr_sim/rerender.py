"""``covpr-sim validate --rerender N``: render N sampled images again and compare them with the stored ones.

Rendering is deterministic (same spec, seed and code: the same pixels), so an image that differs from its
re-rendering was edited, or its record was. A database image is rendered from its *recorded* pose; a query
group is placed again from its seed (:meth:`covpr_sim.placement.queries.GroupPlacer.place`, which also
draws its appearance: light, occluders, moved furniture, a degraded ego), and the agent's recorded pose
must be the placed one and its image the placed image. Together with the checksums this catches a pose
edit that keeps the geometry consistent (a yaw turned, a camera moved inside free space), which the cheap
checks every reader runs cannot see.

A pixel differs when a channel differs by more than ``tolerance`` levels (default
:data:`DEFAULT_TOLERANCE`: other GL drivers may round a few edge pixels differently); an image differs when
more than ``max_fraction`` of its pixels do. A scan dataset is rebuilt from its meshes: ``mesh_dir`` is the
folder its spec's ``scenes.meshes`` paths are relative to (the spec file's folder).
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from .errors import UsageError
from .records import Frame, Pose, QueryGroup, read_manifest, read_split, resolve_in

DEFAULT_TOLERANCE = 2
"""Levels (of 255) a re-rendered pixel may differ by in any channel."""
MAX_FRACTION = 0.001
"""Share of an image's pixels that may differ by more than the tolerance."""
POSE_TOLERANCE = 1e-6
"""Metres and radians a recorded query pose may differ from the placed one (both are rounded when placed)."""


def _differs(stored: np.ndarray, fresh: np.ndarray, tolerance: int, max_fraction: float) -> str | None:
    if stored.shape != fresh.shape:
        return f"re-rendered as {fresh.shape}, stored {stored.shape}"
    off = (np.abs(stored.astype(np.int16) - fresh.astype(np.int16)) > tolerance).any(axis=-1)
    share = float(off.mean())
    if share > max_fraction:
        return (f"differs from its re-rendering in {share:.1%} of its pixels (more than {tolerance} levels; the "
                "image, its pose or its record was edited)")
    return None


def _pose_differs(recorded: Pose, placed: Pose) -> str | None:
    for f in ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad"):
        a, b = getattr(recorded, f), getattr(placed, f)
        if f.endswith("_rad"):
            a, b = math.remainder(a, 2 * math.pi), math.remainder(b, 2 * math.pi)
        if abs(a - b) > POSE_TOLERANCE:
            return f"pose.{f} = {getattr(recorded, f)!r}, but its seed places it at {getattr(placed, f)!r} (edited)"
    return None


def _place(placer, spec, group: QueryGroup):
    """The group its seed places (what the generator rendered), or why there is none."""
    from .placement.queries import PlacementError
    from .records import derive_seed

    head, _, q = group.query_id.rpartition("_q")
    if head != group.scene_id or not q.isdigit():
        return f"query id {group.query_id!r} is not one the generator writes ({group.scene_id}_qNNNNN)"
    try:
        return placer.place(int(q), np.random.default_rng(derive_seed(spec.seed, group.scene_id, "query", int(q))))
    except PlacementError as e:
        return f"its seed places no group any more ({e}): the database poses were edited"


def rerender(root: str | os.PathLike, n: int, *, mesh_dir: str | None = None, seed: int = 0,
             tolerance: int = DEFAULT_TOLERANCE, max_fraction: float = MAX_FRACTION) -> tuple[int, list[str]]:
    """Re-render ``n`` images sampled (with ``seed``) from every split; return how many were compared and the
    problems (empty = all match).
    Raises UsageError when the dataset's scenes cannot be rebuilt (a scan without ``mesh_dir``)."""
    from .generate import Unit, _scene_runtime, release_cache, scene_units
    from .imageio import read_rgb
    from .render.view import render_view
    from .spec import resolve_mesh, spec_from_data

    root = Path(root)
    manifest = read_manifest(root)
    spec = spec_from_data(dict(manifest.spec))
    if spec.scenes.family == "mesh":
        if mesh_dir is None:
            raise UsageError("--rerender: a scan dataset is rebuilt from its meshes; pass --mesh-dir (the folder "
                             "its spec's scenes.meshes paths are relative to)")
        for entry in spec.scenes.meshes:
            for p in resolve_mesh(mesh_dir, entry):
                if not os.path.exists(p):
                    raise UsageError(f"--mesh-dir: {p}: no such mesh (scenes.meshes entry {entry!r})")
    index = {u.scene_id: u for u in scene_units(spec)}
    items: list[tuple[str, Frame | QueryGroup, int]] = []  # (split, frame or group, agent)
    records = {}
    for split in manifest.splits:
        db, groups = read_split(root, split, manifest)
        records[split] = db
        items += [(split, f, 0) for f in db]
        items += [(split, g, a.agent) for g in groups for a in g.agents]
    if not items or n <= 0:
        return 0, []
    rng = np.random.default_rng(seed)
    chosen = sorted(rng.choice(len(items), size=min(n, len(items)), replace=False))
    by_scene: dict[str, list[tuple[str, Frame | QueryGroup, int]]] = defaultdict(list)
    for i in chosen:
        by_scene[items[i][1].scene_id].append(items[i])
    problems: list[str] = []
    try:
        for sid, todo in by_scene.items():
            scene = index.get(sid)
            if scene is None:
                problems.append(f"{sid}: not a scene of the manifest's spec")
                continue
            db_xy = np.array([[f.pose.x_m, f.pose.y_m] for f in records[scene.split] if f.scene_id == sid])
            unit = Unit(scene.split, sid, scene.scene_index, "db")
            _, renderer, placer = _scene_runtime(spec, unit, mesh_dir or ".", db_xy.reshape(-1, 2))
            placed: dict[str, object] = {}
            for _split, rec, k in todo:
                if isinstance(rec, Frame):
                    rel, fresh, why = rec.rgb, render_view(renderer, [rec.pose], 0, depth=False).rgb, None
                else:
                    rel = rec.agents[k].rgb
                    if rec.query_id not in placed:
                        placed[rec.query_id] = _place(placer, spec, rec)
                    g = placed[rec.query_id]
                    if isinstance(g, str):
                        problems.append(f"{rel}: {g}")
                        continue
                    if k >= len(g.poses):
                        problems.append(f"{rel}: agent {k}, but its seed places {len(g.poses)} agents (edited)")
                        continue
                    fresh, why = g.rgb[k], _pose_differs(rec.agents[k].pose, g.poses[k])
                try:
                    stored = read_rgb(resolve_in(root, rel))
                except ValueError:
                    problems.append(f"{rel}: does not decode as an image")
                    continue
                why = why or _differs(stored, fresh, tolerance, max_fraction)
                if why:
                    problems.append(f"{rel}: {why}")
    finally:
        release_cache()
    return len(chosen), problems
