"""``covpr-sim scene``: write one procedural scene (``--family F --seed S``) or an external scan
(``--mesh PATH [PATH ...]``: files or folders making one scene) as scene.json, scene.glb, free_space.npz,
topdown.png and views.png. Everything is checked before the output folder is created."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from ..errors import UsageError, naming
from ..records import CameraIntrinsics, Pose
from ._common import output_folder


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scene", help="write one procedural scene or an external scan with its free space")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--family", help="procedural family: apartment, office or hall")
    src.add_argument("--mesh", nargs="+", help="external scan: mesh files (.glb/.gltf/.obj/.ply/.stl/.off) or "
                     "folders of them, together one scene")
    p.add_argument("--seed", type=int, default=0, help="layout seed (procedural)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a SceneSpec field")
    p.add_argument("--up-axis", choices=("auto", "y", "z"), default="auto",
                   help="the scan's up axis; auto (default) tries both and keeps the plausible interior")
    p.add_argument("--max-step", type=float, default=None,
                   help="scans: largest step joining floor regions, metres (default 0.25, "
                   "scenes.walkable.MAX_STEP_M: clears ordinary stair risers)")
    p.add_argument("--storey", type=int, default=None, help="scans: storey to use (0 = lowest; default: the rule "
                   "in docs/scenes.md)")
    p.add_argument("--light-intensity", type=float, default=4.0,
                   help="scans: intensity of the default ceiling lights (0 = ambient and fill light only)")
    p.add_argument("--robot-radius", type=float, default=0.25, help="robot radius for free space, metres")
    p.add_argument("--resolution", type=float, default=0.05, help="free-space cell size, metres")
    p.add_argument("--out", required=True, help="output folder (must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a non-empty folder")
    p.add_argument("--views", type=int, default=6, help="views in views.png (0 = skip rendering)")
    p.set_defaults(run=run)


def _overrides(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--set: expected key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def view_poses(grid, layout, n: int, camera_height_m: float = 1.0) -> list[tuple[Pose, str]]:
    """Up to n (pose, label): one per room (largest first), at the free cell nearest the room centre,
    looking along the direction with the most free space; for scans, spread over the free space."""
    free_xy = grid.free_xy()
    if len(free_xy) == 0:
        return []
    picks: list[tuple[np.ndarray, str, np.ndarray]] = []
    if layout is not None:
        rooms = sorted(layout.rooms, key=lambda r: (-r.area_m2, r.room_id))
        ids = layout.rooms_at(free_xy)
        for room in rooms:
            sel = free_xy[ids == room.room_id]
            if len(sel) == 0:
                continue
            c = np.array([(room.rect[0] + room.rect[2]) / 2, (room.rect[1] + room.rect[3]) / 2])
            corner = np.array([room.rect[0], room.rect[1]])
            target = c + 0.6 * (corner - c)  # stand off-centre, look across the room
            picks.append((sel[int(np.argmin(np.linalg.norm(sel - target, axis=1)))], f"{room.number} {room.name}", c))
            if len(picks) == n:
                break
    else:
        k = np.linspace(0, len(free_xy) - 1, num=min(n, len(free_xy))).astype(int)
        centre = free_xy.mean(axis=0)
        picks = [(free_xy[i], f"view {j}", centre) for j, i in enumerate(k)]
    out = []
    for xy, label, look_at in picks:
        d = look_at - xy
        if np.linalg.norm(d) > 0.3:
            yaw = math.atan2(d[1], d[0])
        else:  # at the centre already: look along the direction with the most free space
            lengths = []
            for cand in np.arange(8) * math.pi / 4:
                steps = np.arange(1, 400)[:, None] * grid.resolution_m * np.array([math.cos(cand), math.sin(cand)])
                lengths.append(int(np.argmin(np.r_[grid.is_free(xy + steps), False])))
            yaw = float(np.argmax(lengths)) * math.pi / 4
        z0 = 0.0
        if grid.floor_z_m is not None:  # scans with levels: the camera stands on the floor under it
            rc = grid.world_to_cell(xy[None])[0]
            z0 = float(np.nan_to_num(grid.floor_z_m[rc[0], rc[1]]))
        out.append((Pose(float(xy[0]), float(xy[1]), z0 + camera_height_m, float(yaw), 0.0), label))
    return out


def contact_sheet(images: list[np.ndarray], labels: list[str], cols: int = 3) -> np.ndarray:
    import cv2

    h, w = images[0].shape[:2]
    rows = math.ceil(len(images) / cols)
    sheet = np.full((rows * (h + 18), cols * w, 3), 255, np.uint8)
    for k, (im, lab) in enumerate(zip(images, labels, strict=True)):
        r, c = divmod(k, cols)
        sheet[r * (h + 18) : r * (h + 18) + h, c * w : (c + 1) * w] = im
        cv2.putText(sheet, lab, (c * w + 4, r * (h + 18) + h + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return sheet


def run(args: argparse.Namespace) -> int:
    from scenes import build_mesh, free_space, generate_layout, load_external, load_preset, render_topdown
    from scenes.external import scan_json
    from scenes.frames import export_scene_glb
    from scenes.io import FREE_SPACE_NPZ, SCENE_GLB, SCENE_JSON, TOPDOWN_PNG, VIEWS_PNG, write_png

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {str(out)!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise UsageError(f"--out: {str(out)!r} is not empty; use --force to write into it")
    if args.seed < 0:
        raise UsageError(f"--seed: expected an integer >= 0, got {args.seed}")
    if not 0 < args.robot_radius <= 1.0:
        raise UsageError(f"--robot-radius: expected metres in (0, 1], got {args.robot_radius}")
    if not 0.01 <= args.resolution <= 1.0:  # finer cells than 1 cm make grids of billions of cells
        raise UsageError(f"--resolution: expected metres in [0.01, 1], got {args.resolution}")
    if not 0 <= args.views <= 64:
        raise UsageError(f"--views: expected 0..64, got {args.views}")
    ext = None
    if args.family is not None:
        from scenes.errors import SpecError

        try:
            spec = load_preset(args.family, _overrides(args.set))
        except SpecError as e:  # name the flag the bad value came from
            msg = str(e)
            raise UsageError(f"--{msg}" if msg.startswith("family:") else
                             f"--set{':' if msg.startswith('unknown key') else ''} {msg}") from None
        layout = generate_layout(spec, np.random.default_rng(args.seed))
        scene = build_mesh(layout)
        grid = free_space(layout, args.robot_radius, args.resolution)
        lights = layout.lights
        double_sided = False
        scene_json = layout.to_json()
    else:
        from scenes.scan_objects import separable_objects

        from ..spec import AppearanceSpec

        if args.set:
            raise UsageError("--set applies to procedural scenes (--family) only")
        from scenes.walkable import MAX_STEP_M

        if args.max_step is None:
            args.max_step = MAX_STEP_M
        if not 0 <= args.max_step <= 1:
            raise UsageError(f"--max-step: expected metres in 0..1, got {args.max_step}")
        if not 0 <= args.light_intensity <= 100:
            raise UsageError(f"--light-intensity: expected 0..100, got {args.light_intensity}")
        ext = load_external(args.mesh, up_axis=args.up_axis, robot_radius_m=args.robot_radius,
                            resolution_m=args.resolution, max_step_m=args.max_step, storey=args.storey,
                            light_intensity=args.light_intensity)
        layout, scene, grid, lights = None, ext.mesh, ext.free, ext.lights
        double_sided = True
        n_objects = len(separable_objects(ext.mesh, ext.free, ext.walkable.walkable_cells,
                                          AppearanceSpec().move_max_size_m))
        scene_json = scan_json(ext, None, n_objects)
    sheet, n_views = None, 0
    if args.views > 0:
        from ..render.renderer import Renderer, point_lights

        poses = view_poses(grid, layout, args.views)
        pls = point_lights(lights)
        intr = CameraIntrinsics(320, 240, 90.0)
        with Renderer(scene, intr, lights=pls, robot_body=None, double_sided=double_sided) as r:
            res = [r.render(p, depth=True) for p, _ in poses]
        if ext is not None and res:
            empty = [float((v.depth_m == 0).mean()) >= 0.9 for v in res]
            if sum(empty) > len(res) / 2:
                from scenes.walkable import ImplausibleFloor

                other = "z" if ext.up_axis == "y" else "y"
                raise ImplausibleFloor(f"mesh: {sum(empty)} of {len(res)} views see almost nothing (wrong up axis "
                                       f"{ext.up_axis!r}?)", axes=(other,), style="cli")
        if res:
            sheet = contact_sheet([v.rgb for v in res], [lab for _, lab in poses])
            n_views = len(res)
    with output_folder(args.out, args.force) as out:  # everything is computed: now write, all or nothing
        with naming(out / SCENE_JSON):  # a full disk's error names the file
            (out / SCENE_JSON).write_text(scene_json, encoding="utf-8")
        with naming(out / SCENE_GLB):
            (out / SCENE_GLB).write_bytes(export_scene_glb(scene))
        with naming(out / FREE_SPACE_NPZ):
            grid.save_npz(out / FREE_SPACE_NPZ)
        topdown = render_topdown(layout, grid, lights=lights if ext is not None else ()).image
        with naming(out / TOPDOWN_PNG):
            write_png(out / TOPDOWN_PNG, topdown)
        if sheet is not None:
            with naming(out / VIEWS_PNG):
                write_png(out / VIEWS_PNG, sheet)
    tris = sum(len(g.faces) for g in scene.geometry.values())
    if layout is not None:
        what = f"{args.family} seed {args.seed}, {len(layout.rooms)} rooms"
    else:
        what = f"scan of {len(ext.sources)} file{'s' if len(ext.sources) > 1 else ''}, up axis {ext.up_axis}"
        if args.up_axis == "auto":
            what += " (auto: " + "; ".join(f"{a}: {o}" for a, o in ext.tried) + ")"
    line = f"wrote {out} ({what}, {tris} triangles, {int(grid.free.sum())} free cells, {n_views} views)"
    if ext is not None:  # one line, as for procedural scenes: what was found and what was left out
        nl = len(ext.lights)
        line += (f"; floor: {ext.walkable.summary()}; {nl} default light{'' if nl == 1 else 's'}; "
                 f"{n_objects} separable object{'' if n_objects == 1 else 's'}")
    print(line)
    return 0
