"""``covpr-sim generate``: from a DatasetSpec to a complete dataset folder (docs/architecture.md section 4).

Work is cut into units that depend only on the spec: one *scene unit* per scene (build it, write its
files, choose its database poses), then *render units* of up to ``DB_CHUNK`` database frames or
``QUERY_CHUNK`` query groups. Every unit seeds its own generators from the spec seed and its ids
(:func:`covpr_sim.records.derive_seed`), so the bytes written never depend on the number of workers or the
order in which units finish. Units run in worker processes (spawn; one GL context each) or as Ray tasks
(:mod:`covpr_sim.executors`), stream their images to disk and return only records, so memory does not grow
with the dataset.
"""

from __future__ import annotations

import atexit
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scenes.cache import KeptCache

from . import __version__
from .errors import UsageError
from .executors import check_executor, open_pool
from .imageio import encode_depth_png, encode_rgb_png
from .placement.queries import PlacementError
from .records import (
    DATABASE_DEPTH,
    DATABASE_RGB,
    QUERY_DEPTH,
    QUERY_RGB,
    Frame,
    Manifest,
    Pose,
    QueryGroup,
    derive_seed,
)
from .scheduler import run_affine
from .spec import DatasetSpec, spec_from_data
from .writer import (
    PARTIAL_DIR,
    SPEC_STAMP,
    finish,
    folder_state,
    load_unit,
    prepare_output,
    save_unit,
    write_bytes,
)

DB_CHUNK = 64
QUERY_CHUNK = 8


@dataclass(frozen=True)
class Unit:
    """One piece of work. kind: "scene", "db" or "q"; [start, stop) indexes database frames or groups."""

    split: str
    scene_id: str
    scene_index: int
    kind: str
    start: int = 0
    stop: int = 0

    @property
    def unit_id(self) -> str:
        return f"{self.scene_id}/{self.kind}_{self.start:06d}"


def queries_per_scene(total: int, num_scenes: int) -> list[int]:
    """Spread ``total`` groups over scenes: the first ``total % n`` scenes get one more."""
    return [total // num_scenes + (i < total % num_scenes) for i in range(num_scenes)]


def scene_units(spec: DatasetSpec) -> list[Unit]:
    units, index = [], 0
    for split, ids in spec.scene_ids().items():
        for sid in ids:
            units.append(Unit(split, sid, index, "scene"))
            index += 1
    return units


def render_units(spec: DatasetSpec, scene: Unit, num_db: int) -> list[Unit]:
    n_scenes = getattr(spec.scenes, scene.split)
    local = int(scene.scene_id.rsplit("_", 1)[1])
    nq = queries_per_scene(getattr(spec.queries, scene.split), n_scenes)[local]
    units = [Unit(scene.split, scene.scene_id, scene.scene_index, "db", a, min(a + DB_CHUNK, num_db))
             for a in range(0, num_db, DB_CHUNK)]
    units += [Unit(scene.split, scene.scene_id, scene.scene_index, "q", a, min(a + QUERY_CHUNK, nq))
              for a in range(0, nq, QUERY_CHUNK)]
    return units


# --- work done inside workers ---------------------------------------------------------------------------

# (spec sha, scene id, mesh dir) -> (asset, moved variant or None); two kept: the scene rendering now and
# the next one, built ahead on the lookahead thread
_BUILT: KeptCache[tuple[Any, Any]] = KeptCache(2)
_RUNTIME: dict[str, Any] = {}  # key, renderer (its GL context), placer: the scene whose render units run here


def release_cache() -> None:
    """Close the cached renderer (its GL context) before the process exits: PyOpenGL misbehaves when a
    context is destroyed during interpreter shutdown."""
    old = _RUNTIME.pop("renderer", None)
    if old is not None:
        old.close()
    _RUNTIME.clear()
    _BUILT.clear()


atexit.register(release_cache)


def _scene_key(spec: DatasetSpec, unit: Unit, mesh_base_dir: str) -> tuple:
    return spec.sha256(), unit.scene_id, mesh_base_dir


def _scene_build(spec: DatasetSpec, unit: Unit, mesh_base_dir: str):
    """(asset, moved variant or None) of the unit's scene, kept across units: a scene unit's build serves
    that scene's render units. Thread-safe: a serial run builds the next scene on the lookahead thread."""
    from .scene_asset import build_scene_asset, moved_variant

    def build():
        asset = build_scene_asset(spec, unit.scene_id, unit.scene_index, mesh_base_dir)
        return asset, moved_variant(asset, spec)

    return _BUILT.get_or_build(_scene_key(spec, unit, mesh_base_dir), build)


def _scene_runtime(spec: DatasetSpec, unit: Unit, mesh_base_dir: str, db_xy: np.ndarray):
    """(asset, renderer, placer) of the unit's scene, kept (with its GL context) for the next unit of it."""
    asset, moved = _scene_build(spec, unit, mesh_base_dir)
    key = _scene_key(spec, unit, mesh_base_dir)
    if _RUNTIME.get("key") != key or "placer" not in _RUNTIME:
        if (old := _RUNTIME.pop("renderer", None)) is not None:
            old.close()
        _RUNTIME.clear()
        from .placement.queries import GroupPlacer
        from .render.renderer import Renderer, point_lights

        lights = point_lights(asset.lights)
        renderer = Renderer(asset.mesh, spec.camera.intrinsics, lights=lights, camera_height_m=spec.camera.height_m,
                            robot_body=_robot_body(spec), max_robots=max(spec.robots.team_size),
                            max_occluders=max(spec.robots.team_size) if spec.appearance.occluder_prob > 0 else 0,
                            double_sided=asset.double_sided, cells=asset.cells)
        _RUNTIME["renderer"] = renderer  # registered at once, so release_cache closes it even if the rest fails
        if moved is not None:
            renderer.add_variant("moved", moved[0])
        _RUNTIME["placer"] = GroupPlacer(spec, unit.scene_id, asset.free, moved[1] if moved else None, db_xy,
                                         renderer, layout=asset.layout)
        _RUNTIME["key"] = key
    return asset, _RUNTIME["renderer"], _RUNTIME["placer"]


def _robot_body(spec: DatasetSpec):
    from .render.renderer import RobotBody

    return RobotBody(radius_m=min(spec.robots.radius_m, 0.5))


def run_scene_unit(spec: DatasetSpec, unit: Unit, out: Path, mesh_base_dir: str) -> dict[str, Any]:
    """Build the scene, write scene.json / scene.glb / free_space.npz, choose the database poses."""
    from .placement.database import grid_poses, trajectory_poses
    from .placement.queries import check_distance_feasible, free_extent_m
    from .scene_asset import write_scene_files

    asset, _ = _scene_build(spec, unit, mesh_base_dir)
    if getattr(spec.queries, unit.split) > 0:
        check_distance_feasible(spec, unit.scene_id, free_extent_m(asset.free))
    hashes: dict[str, str] = {}
    write_scene_files(asset, out, hashes)
    rng = np.random.default_rng(derive_seed(spec.seed, unit.scene_id, "database"))
    place = grid_poses if spec.database.mode == "grid" else trajectory_poses
    poses = place(asset.free, spec.database, spec.camera, rng)
    return {"files": hashes, "database": [p.to_dict() for p in poses]}


_ENCODER: list[ThreadPoolExecutor] = []


def _encode_and_write(out: Path, rel: str, encode, image: np.ndarray) -> str:
    """Encode one image, write it, return its sha256 (runs on the encoder thread)."""
    one: dict[str, str] = {}
    write_bytes(out, rel, encode(image), one)
    return one[rel]


class _ImageFiles:
    """PNG encoding, hashing and writing on a thread while the next frame renders (OpenCV's encoder,
    hashlib and file writes release the GIL). Encoder settings are the fixed ones of :mod:`.imageio`, and
    files are recorded in submission order, so bytes and manifest are those of encoding inline."""

    def __init__(self, out: Path, hashes: dict[str, str]) -> None:
        if not _ENCODER:
            _ENCODER.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="png"))
        self.out, self.hashes, self.jobs = out, hashes, []

    def put(self, rel: str, encode, image: np.ndarray) -> None:
        self.jobs.append((rel, _ENCODER[0].submit(_encode_and_write, self.out, rel, encode, image)))

    def drain(self) -> None:
        """Wait for every file (re-raising an encoder error) and record the hashes in order."""
        for rel, job in self.jobs:
            self.hashes[rel] = job.result()
        self.jobs = []


def run_render_unit(spec: DatasetSpec, unit: Unit, out: Path, mesh_base_dir: str, db: list[Pose]) -> dict[str, Any]:
    """Render database frames [start, stop) or query groups [start, stop) of one scene and write them."""
    from .render.view import render_view

    db_xy = np.array([[p.x_m, p.y_m] for p in db]).reshape(-1, 2)
    _, renderer, placer = _scene_runtime(spec, unit, mesh_base_dir, db_xy)
    hashes: dict[str, str] = {}
    files = _ImageFiles(out, hashes)
    records: list[dict[str, Any]] = []
    sid, split = unit.scene_id, unit.split
    if unit.kind == "db":
        for k in range(unit.start, unit.stop):
            fid = f"{sid}_d{k:05d}"
            res = render_view(renderer, db[k:k + 1], 0, depth=spec.depth)
            rgb = DATABASE_RGB.format(split=split, scene_id=sid, frame_id=fid)
            files.put(rgb, encode_rgb_png, res.rgb)
            depth = None
            if spec.depth:
                depth = DATABASE_DEPTH.format(split=split, scene_id=sid, frame_id=fid)
                files.put(depth, encode_depth_png, res.depth_m)
            records.append(Frame(fid, sid, 0, db[k], rgb, depth).to_dict())
    else:
        for q in range(unit.start, unit.stop):
            qid = f"{sid}_q{q:05d}"
            g = placer.place(q, np.random.default_rng(derive_seed(spec.seed, sid, "query", q)))
            agents = []
            for k, pose in enumerate(g.poses):
                rgb = QUERY_RGB.format(split=split, scene_id=sid, query_id=qid, agent=k)
                files.put(rgb, encode_rgb_png, g.rgb[k])
                depth = None
                if spec.depth:
                    depth = QUERY_DEPTH.format(split=split, scene_id=sid, query_id=qid, agent=k)
                    files.put(depth, encode_depth_png, g.depth[k])
                agents.append(Frame(f"{qid}_a{k}", sid, k, pose, rgb, depth))
            group = QueryGroup(qid, sid, tuple(agents), g.distance_m, g.geodesic_m, g.sees, g.overlap, g.condition)
            records.append(group.to_dict())
    files.drain()
    return {"files": hashes, "records": records}


def _worker_entry(spec_data: dict, unit: Unit, out: str, mesh_base_dir: str, db: list[dict] | None):
    spec = spec_from_data(spec_data)
    if unit.kind == "scene":
        return run_scene_unit(spec, unit, Path(out), mesh_base_dir)
    return run_render_unit(spec, unit, Path(out), mesh_base_dir, [Pose.from_dict(p) for p in db])


# --- orchestration ---------------------------------------------------------------------------------------


def _remove_new_output(out: Path, existed: bool) -> None:
    """Remove what this run wrote into a folder that was empty (the folder too, if this run made it)."""
    if not existed:
        shutil.rmtree(out, ignore_errors=True)
        return
    for p in out.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def _clear_killed_before_stamp(out: Path) -> None:
    """Empty ``out`` when it holds nothing but what a run killed at its very first write leaves: ``.partial/``
    with no spec stamp and at most the stamp's temporary file (a kill before the rename of
    ``.partial/spec_sha256``). Nothing was built, and no state says so, so the rerun, with or without
    ``--resume``, starts as on an empty folder."""
    part = out / PARTIAL_DIR
    if not out.is_dir() or [p.name for p in out.iterdir()] != [PARTIAL_DIR] or part.is_symlink() or not part.is_dir():
        return
    stamp = Path(SPEC_STAMP).name
    left = list(part.iterdir())
    if any(p.name == stamp or not p.name.lstrip(".").startswith(stamp) or "tmp" not in p.name or p.is_symlink()
           or not p.is_file() for p in left):
        return
    for p in left:
        p.unlink()
    part.rmdir()


def generate(
    spec: DatasetSpec,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    resume: bool = False,
    mesh_base_dir: str = ".",
    progress: bool = True,
    executor: str = "local",
    address: str | None = None,
    wait_for_lock: bool = False,
) -> Manifest:
    """Build the dataset described by ``spec`` into ``out``; return its manifest.

    workers : worker processes (1 = in this process). resume : continue an interrupted run.
    mesh_base_dir : folder that relative ``scenes.meshes`` paths are relative to (the spec's folder).
    executor : "local" or "ray" (units as Ray tasks, see :mod:`covpr_sim.executors`); address : Ray cluster.
    wait_for_lock : another process writing ``out`` makes this call wait for it (then resume or return
    the finished dataset) instead of refusing (the benchmark's runs of one study share their datasets).
    """
    if workers < 1 or workers > 64:
        raise UsageError(f"--workers: expected 1..64, got {workers}")
    check_executor(executor, address)
    from .commands._common import writer_lock

    with writer_lock(out, wait=wait_for_lock):  # one writer per folder for the whole run
        return _generate(spec, Path(out), workers, resume, mesh_base_dir, progress, executor, address)


def _generate(spec: DatasetSpec, out: Path, workers: int, resume: bool, mesh_base_dir: str, progress: bool,
              executor: str, address: str | None) -> Manifest:
    sha = spec.sha256()
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    _clear_killed_before_stamp(out)
    existed, fresh = out.exists(), folder_state(out) == "empty"
    if prepare_output(out, sha, resume):
        from .records import read_manifest

        return read_manifest(out)
    data = spec.to_data()
    from tqdm import tqdm

    try:
        pool = open_pool(executor, workers, out, address)
    except BaseException:  # no Ray cluster at --address, workers that cannot start: nothing was built yet
        if fresh:
            _remove_new_output(out, existed)
        raise
    scenes = scene_units(spec)
    results: dict[str, dict] = {}
    db_of: dict[str, list[dict]] = {}
    per_scene: dict[str, list[Unit]] = {}
    # The render units of a scene are known only once its scene unit has run, so the bar shows a count and
    # no total (no percentage) until every scene's units are known: a growing total made the percentage fall.
    bar = tqdm(total=None, desc="units", disable=not progress, unit="unit", leave=False)

    def follow_ups(u: Unit, r: dict) -> list[Unit]:
        """A finished (or resumed) scene unit yields its render units; render units yield nothing."""
        if u.kind != "scene":
            return []
        db_of[u.scene_id] = r["database"]
        per_scene[u.scene_id] = render_units(spec, u, len(r["database"]))
        if len(per_scene) == len(scenes):
            bar.total = len(scenes) + sum(len(v) for v in per_scene.values())
            bar.refresh()
        return per_scene[u.scene_id]

    def cached(u: Unit) -> dict | None:
        r = load_unit(out, u.unit_id)
        if r is not None:
            results[u.unit_id] = r
            bar.update()
        return r

    def done(u: Unit, r: dict) -> None:
        save_unit(out, u.unit_id, r)
        results[u.unit_id] = r
        finished.append(u.unit_id)
        bar.update()

    def call(u: Unit):
        return _worker_entry, (data, u, str(out), mesh_base_dir, db_of.get(u.scene_id))

    finished: list[str] = []
    try:
        # serial runs build and write the next scene on a thread while this one renders (no GL there)
        run_affine(scenes, follow_ups, call, done, pool, cached, ahead=lambda u: u.kind == "scene")
    except BaseException as e:
        # a failure before any unit finished (a bad scene family, an unwritable file, ^C), or a spec that cannot
        # be met: leave nothing behind that looks resumable, so the corrected rerun starts clean
        if fresh and (not finished or isinstance(e, PlacementError)):
            _remove_new_output(out, existed)
        raise
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown()
        release_cache()
    units = [u for s in scenes for u in per_scene[s.scene_id]]

    files: dict[str, str] = {}
    database: dict[str, list[Frame]] = {}
    queries: dict[str, list[QueryGroup]] = {}
    for s in scenes:
        files.update(results[s.unit_id]["files"])
    for u in units:
        r = results[u.unit_id]
        files.update(r["files"])
        if u.kind == "db":
            database.setdefault(u.split, []).extend(Frame.from_dict(d) for d in r["records"])
        else:
            queries.setdefault(u.split, []).extend(QueryGroup.from_dict(d) for d in r["records"])
    return finish(out, name=spec.name, code_version=__version__, spec=data, spec_sha=sha, seed=spec.seed,
                  splits=spec.scene_ids(), database=database, queries=queries, files=files)

