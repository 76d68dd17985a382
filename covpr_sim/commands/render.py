"""``covpr-sim render MESH --pose x,y,z,yaw_deg --out view.png [--depth d.png]``: render any mesh file.

Poses are in the world frame of datasets and the Simulator (:mod:`covpr_sim.records`): a scan is turned
upright and its chosen floor shifted to z = 0 by the rule the generator uses (:func:`scenes.load_external`,
with a spec's defaults or the flags given), or placed exactly as a dataset placed it with ``--scene-json``
(its ``scenes/<id>/scene.json``), so a pose copied from a dataset renders that dataset's image. Scans are
drawn double-sided, as datasets draw them."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..errors import UsageError
from ..records import CameraIntrinsics, Pose


def parse_pose(text: str) -> Pose:
    """``x,y,z,yaw_deg[,pitch_deg]`` (metres, degrees) -> Pose."""
    parts = text.split(",")
    if len(parts) not in (4, 5):
        raise UsageError(f"--pose: expected x,y,z,yaw_deg[,pitch_deg] (metres, degrees), got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise UsageError(f"--pose: expected numbers x,y,z,yaw_deg[,pitch_deg], got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise UsageError(f"--pose: values must be finite, got {text!r}")
    pitch = math.radians(vals[4]) if len(vals) == 5 else 0.0
    return Pose(vals[0], vals[1], vals[2], math.radians(vals[3]), pitch)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render one view of any mesh trimesh loads (.glb/.obj/.ply)")
    p.add_argument("mesh", nargs="+", help="mesh files (.glb, .gltf, .obj, .ply, .stl, .off) or folders of them, "
                   "together one scene")
    p.add_argument("--pose", required=True, help="camera pose x,y,z,yaw_deg[,pitch_deg] in the world frame of "
                   "datasets and the Simulator (Z up, the scan's chosen floor at z = 0)")
    p.add_argument("--out", required=True, help="RGB output, 8-bit PNG")
    p.add_argument("--depth", help="optional depth output, 16-bit PNG in millimetres (0 = no hit)")
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--hfov-deg", type=float, default=90.0)
    p.add_argument("--scene-json", help="a dataset's scenes/<id>/scene.json for this scan: place the mesh and its "
                   "lights exactly as that dataset did (its source_to_world)")
    p.add_argument("--up-axis", choices=("auto", "y", "z"), default="auto",
                   help="the mesh's up axis; auto: the one giving a plausible interior, else the format's (glTF: y)")
    p.add_argument("--storey", type=int, default=None, help="scans: the storey whose floor is z = 0 (scenes.storey; "
                   "default: the rule in docs/scenes.md)")
    p.add_argument("--max-step", type=float, default=None,
                   help="scans: largest step joining floor regions, metres (scenes.max_step_m; default 0.25)")
    p.add_argument("--light-intensity", type=float, default=None,
                   help="intensity of the default ceiling lights added to interiors (default 4, as in dataset specs; "
                   "0 = ambient and fill light)")
    p.add_argument("--single-sided", action="store_true", help="cull back faces (datasets draw scans double-sided)")
    p.add_argument("--double-sided", action="store_true", help=argparse.SUPPRESS)  # the default now; kept for scripts
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from scenes.external import read_scan_frame, read_scene
    from scenes.walkable import MAX_STEP_M

    from ..imageio import write_depth_png, write_rgb_png

    pose = parse_pose(args.pose)
    intr = CameraIntrinsics(args.width, args.height, args.hfov_deg)
    for flag, path in (("--out", args.out), ("--depth", args.depth)):
        if path is not None and Path(path).suffix.lower() != ".png":
            raise UsageError(f"{flag}: expected a .png path, got {path!r}")
    max_step = MAX_STEP_M if args.max_step is None else args.max_step
    if not 0 <= max_step <= 1:
        raise UsageError(f"--max-step: expected metres in 0..1, got {args.max_step}")
    intensity = 4.0 if args.light_intensity is None else args.light_intensity
    if not 0 <= intensity <= 100:
        raise UsageError(f"--light-intensity: expected 0..100, got {args.light_intensity}")
    frame = None
    if args.scene_json is not None:
        if args.storey is not None or args.max_step is not None or args.up_axis != "auto" \
                or args.light_intensity is not None:
            raise UsageError("--scene-json: gives the frame and the lights itself; drop --storey, --max-step, "
                             "--up-axis and --light-intensity")
        try:
            text = Path(args.scene_json).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise UsageError(f"--scene-json: cannot read {args.scene_json!r} ({e.strerror or e})") from None
        frame = read_scan_frame(text, f"--scene-json {args.scene_json!r}")
    view = read_scene(args.mesh, up_axis=args.up_axis, light_intensity=intensity, max_step_m=max_step,
                      storey=args.storey, frame=frame)

    from ..render.renderer import Renderer, point_lights

    lights = point_lights(view.lights)
    with Renderer(view.mesh, intr, lights=lights, robot_body=None, double_sided=not args.single_sided) as r:
        res = r.render(pose, depth=args.depth is not None)
    write_rgb_png(args.out, res.rgb)
    if args.depth is not None:
        write_depth_png(args.depth, res.depth_m)
    where = {"floor": f"floor shift {view.floor_shift_m:+.2f} m", "scene.json": "frame of --scene-json",
             "upright": "no floor found: upright, not shifted"}[view.frame]
    print(f"wrote {args.out}" + (f" and {args.depth}" if args.depth else "")
          + f" ({intr.width}x{intr.height}, up axis {view.up_axis}, {where}, {len(lights)} default lights)")
    return 0
