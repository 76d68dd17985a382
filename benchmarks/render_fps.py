"""Render throughput: covpr's Renderer against a bare pyrender loop over the same merged, baked meshes.

Frames per second for RGB and RGB+depth at several resolutions, with 1 and 2 worker processes (spawn,
one GL context each), in the style of Habitat-sim's FPS table. Both loops render the same scene, the same
poses and the same lights in the same run; the ratio column is ours / bare, the median over rounds that
alternate the two loops (robust to a busy machine).

On a machine whose EGL device is an NVIDIA GPU the default grid is Habitat-sim's: 128 / 256 / 512 px with
1 and N processes (N = CPU cores); the GL device in use is printed. ``--quick``: 200 px, 1 worker, 40
frames, one round.

    python benchmarks/render_fps.py [--frames 200] [--sizes 128,200,256,512] [--workers 1,2] [--scene office]
        [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import importlib
import math
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_result_args, machine_info, markdown_table, write_results_json  # noqa: E402


def build_scene(kind: str):
    """(trimesh.Scene, lights, free xy sampler) for the benchmark scene."""
    import numpy as np
    import trimesh

    if kind != "box":
        try:
            import scenes

            spec = scenes.load_preset(kind)
            layout = scenes.generate_layout(spec, np.random.default_rng(0))
            grid = scenes.free_space(layout, 0.25)
            rng = np.random.default_rng(1)
            rc = np.argwhere(grid.free)
            xy = grid.cell_to_world(rc[rng.choice(len(rc), 512)])
            return scenes.build_mesh(layout), list(layout.lights), xy
        except (ImportError, AttributeError) as e:  # scenes package not available yet
            print(f"(scene {kind!r} unavailable: {e}; using the box room)", file=sys.stderr)
    s = trimesh.Scene()
    rng = np.random.default_rng(0)
    half, height = 5.0, 3.0
    for i, (c, e) in enumerate([((half, 0, 1.5), (0.2, 10, 3)), ((-half, 0, 1.5), (0.2, 10, 3)),
                                ((0, half, 1.5), (10, 0.2, 3)), ((0, -half, 1.5), (10, 0.2, 3)),
                                ((0, 0, -0.05), (10, 10, 0.1)), ((0, 0, height + 0.05), (10, 10, 0.1))]):
        b = trimesh.creation.box(e)
        b.apply_translation(c)
        b.visual.face_colors = [*rng.integers(60, 255, 3), 255]
        s.add_geometry(b, node_name=f"wall{i}")
    for i in range(40):  # clutter: 40 boxes
        b = trimesh.creation.box(rng.uniform(0.2, 1.0, 3))
        b.apply_translation([*rng.uniform(-4, 4, 2), 0.5])
        b.visual.face_colors = [*rng.integers(0, 255, 3), 255]
        s.add_geometry(b, node_name=f"box{i}")
    from covpr_sim.render.renderer import PointLight

    lights = [PointLight((x, y, 2.8)) for x in (-2.5, 2.5) for y in (-2.5, 2.5)]
    return s, lights, rng.uniform(-4.5, 4.5, (512, 2))


def poses(xy, n):
    from covpr_sim.records import Pose

    return [Pose(float(xy[i % len(xy), 0]), float(xy[i % len(xy), 1]), 1.0, 2 * math.pi * i / 37.0)
            for i in range(n)]


def _worker(mode, size, scene_kind, frames, offset, barrier, out):
    from covpr_sim.records import CameraIntrinsics

    scene, lights, xy = build_scene(scene_kind)
    intr = CameraIntrinsics(size, size, 90.0)
    ps = poses(xy, frames + offset)[offset:]
    if mode.startswith("ours"):
        from covpr_sim.render.renderer import Renderer

        r = Renderer(scene, intr, lights=lights, robot_body=None)
        depth = mode == "ours+depth"
        r.render(ps[0], depth=depth)  # warm-up: shader compile, buffer upload
        barrier.wait()
        t = time.perf_counter()
        for p in ps:
            res = r.render(p, depth=depth)
            _ = res.rgb.sum() if not depth else res.depth_m.sum()
        dt = time.perf_counter() - t
        r.close()
    else:

        from covpr_sim.render.lighting import Lighting
        from covpr_sim.render.renderer import _gl_camera_pose, merge_by_material, scene_items

        pyrender = importlib.import_module("pyrender")  # only after covpr_sim.render has chosen the GL platform

        # the same work as ours: the same baked primitives drawn unlit (FLAT)
        ps_scene = pyrender.Scene()
        ps_scene.add(pyrender.Mesh(merge_by_material(scene_items(scene), lighting=Lighting(lights))))
        cam = ps_scene.add(pyrender.PerspectiveCamera(yfov=math.radians(intr.vfov_deg), znear=0.05, zfar=200.0))
        gl = pyrender.OffscreenRenderer(size, size)
        ps_scene.set_pose(cam, _gl_camera_pose(ps[0]))
        gl.render(ps_scene, flags=pyrender.RenderFlags.FLAT)
        barrier.wait()
        t = time.perf_counter()
        for p in ps:
            ps_scene.set_pose(cam, _gl_camera_pose(p))
            color, depth = gl.render(ps_scene, flags=pyrender.RenderFlags.FLAT)
            _ = color.sum() if mode == "bare" else depth.sum()
        dt = time.perf_counter() - t
        gl.delete()
    out.put(frames / dt)


def measure(mode, size, scene_kind, frames, workers) -> float:
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(workers), ctx.Queue()
    per = frames // workers
    procs = [ctx.Process(target=_worker, args=(mode, size, scene_kind, per, k * per, barrier, out))
             for k in range(workers)]
    for p in procs:
        p.start()
    rates = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(rates)


def gl_device() -> tuple[str, bool]:
    """(description of the GL device this machine renders with, whether it is an NVIDIA GPU)."""
    from covpr_sim.render.backend import ensure_platform, gl_device_description

    ensure_platform()
    line = gl_device_description()
    return line, "NVIDIA" in line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None, help="frames per measurement (split across workers)")
    ap.add_argument("--sizes", default=None, help="default 128,200,256,512 (GPU: 128,256,512)")
    ap.add_argument("--workers", default=None, help="default 1,2 (GPU: 1,N with N = CPU cores)")
    ap.add_argument("--rounds", type=int, default=None, help="alternating rounds per cell (median reported)")
    ap.add_argument("--scene", default="office", help="a scenes family (office, apartment, hall) or 'box'")
    add_result_args(ap)
    args = ap.parse_args()
    device, gpu = gl_device()
    print(device, flush=True)
    frames = args.frames or (40 if args.quick else 200)
    rounds = args.rounds or (1 if args.quick else 3)
    sizes = args.sizes or ("200" if args.quick else "128,256,512" if gpu else "128,200,256,512")
    workers = args.workers or ("1" if args.quick else f"1,{os.cpu_count() or 2}" if gpu else "1,2")
    args.frames, args.rounds = frames, rounds
    rows, rates, ratio_cells = [], {}, []
    for w in [int(x) for x in workers.split(",")]:
        for size in [int(x) for x in sizes.split(",")]:
            row = [w, f"{size}x{size}"]
            for ours, bare in (("ours", "bare"), ("ours+depth", "bare+depth")):
                # alternate the two loops over several rounds; the median ratio resists a noisy machine
                a_s, b_s = [], []
                for k in range(args.rounds):
                    first, second = (ours, bare) if k % 2 == 0 else (bare, ours)
                    x = measure(first, size, args.scene, args.frames, w)
                    y = measure(second, size, args.scene, args.frames, w)
                    a_s.append(x if first == ours else y)
                    b_s.append(y if first == ours else x)
                ratio = statistics.median(a / b for a, b in zip(a_s, b_s, strict=True))
                row += [statistics.median(a_s), statistics.median(b_s), f"{ratio:.2f}"]
                cell = f"{'rgbd' if 'depth' in ours else 'rgb'}_{w}w_{size}px"
                rates[f"ours_fps_{cell}"], rates[f"bare_fps_{cell}"] = statistics.median(a_s), statistics.median(b_s)
                ratio_cells.append((cell, ratio))
            rows.append(row)
            print(markdown_table(["workers", "size", "RGB ours", "RGB bare", "ratio",
                                  "RGB+D ours", "RGB+D bare", "ratio"], [row]).splitlines()[-1], flush=True)
    print(f"\nscene: {args.scene}; {args.frames} frames per measurement, median of {args.rounds} alternating rounds; "
          f"machine: {machine_info()}; {device}; load average at the end: {os.getloadavg()[0]:.1f}\n")
    print(markdown_table(["workers", "size", "RGB ours (fps)", "RGB bare (fps)", "ratio",
                          "RGB+D ours (fps)", "RGB+D bare (fps)", "ratio"], rows))
    ratios = {f"ours_vs_bare_pyrender_{c}": r for c, r in ratio_cells}
    ratios["ours_vs_bare_pyrender"] = statistics.median(r for _, r in ratio_cells)  # over every cell
    print(f"ours_vs_bare_pyrender (median over cells) {ratios['ours_vs_bare_pyrender']:.2f}")
    write_results_json(args.json, "render_fps", rates, ratios, scene=args.scene, gl_device=device,
                       frames=frames, rounds=rounds)


if __name__ == "__main__":
    main()
