"""Scene build benchmark: per family, seconds to generate + mesh one scene (and GLB export), triangles,
textures, free-space time, and render FPS at 200 x 200 versus a plain textured box room in the same run.

Also the unlit ceiling of each family: a bare pyrender loop with ``RenderFlags.FLAT`` (textured triangles,
no lighting) over the same merged scene from the same poses; ``procedural_vs_unlit`` = lit FPS / that.
The renderer bakes its lighting and culls rooms hidden behind walls (``culling_speedup`` = FPS with portal
culling / FPS drawing every triangle, same renderer, same poses), and the same scene at 100 x 100
(``fps_100px_vs_200px``) shows whether a frame's cost is in its pixels or in its triangles.

Two what-ifs bound what is left: ``untiled_vs_box`` renders the scene built with every texture stretched
once over its face instead of repeating every ``tile_m`` (the triangle count that shader-side texture
repetition would give; not the shipped look), and ``offscreen_fps`` renders the full scene from cameras
looking away from the building (every triangle transformed and clipped, no pixel drawn: the cost of the
vertex stage alone).

Usage: python benchmarks/scene_build.py [--seeds 3] [--frames 60] [--quick] [--json PATH]
Targets (2-core CPU): office generate+mesh < 3 s, < 300k triangles, FPS within 20 % of the box room and of
the unlit ceiling.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_result_args, machine_info, markdown_table, peak_rss_mib, write_results_json  # noqa: E402

from scenes import FAMILIES, build_mesh, free_space, generate_layout, load_preset  # noqa: E402
from scenes.mesh import export_glb  # noqa: E402


def box_room() -> trimesh.Scene:
    """A 6 x 4 x 2.6 m room seen from inside (inverted box), one checker texture."""
    from PIL import Image

    box = trimesh.creation.box([6.0, 4.0, 2.6])
    box.invert()
    box.apply_translation([0, 0, 1.3])
    box = box.subdivide().subdivide()
    uv = (box.vertices[:, :2] + box.vertices[:, 1:]) / 2.0
    check = (np.indices((64, 64)).sum(0) % 2 * 150 + 60).astype(np.uint8)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(np.stack([check] * 3, -1)))
    s = trimesh.Scene()
    s.add_geometry(box, node_name="box")
    return s


@contextlib.contextmanager
def stretched_textures():
    """Build meshes with each texture stretched once over a face, instead of split at tile boundaries."""
    import scenes.mesh as mesh

    quads = mesh.Builder.quads
    mesh.Builder.quads = lambda self, o, u, v, s0, s1, t0, t1, entry, tile: quads(self, o, u, v, s0, s1, t0, t1,
                                                                                 entry, None)
    try:
        yield
    finally:
        mesh.Builder.quads = quads


def fps(renderer, poses, frames: int) -> float:
    renderer.render(poses[0])  # warm-up (uploads, shader compile)
    t = time.perf_counter()
    for k in range(frames):
        renderer.render(poses[k % len(poses)])
    return frames / (time.perf_counter() - t)


def unlit_fps(scene, intr, poses, frames: int) -> float:
    """FPS of a bare pyrender loop with RenderFlags.FLAT over the merged scene (no lights at all)."""
    import pyrender

    from covpr_sim.render.renderer import _gl_camera_pose, merge_by_material, scene_items

    ps = pyrender.Scene(ambient_light=(1.0, 1.0, 1.0))
    ps.add(pyrender.Mesh(merge_by_material(scene_items(scene))))
    cam = ps.add(pyrender.PerspectiveCamera(yfov=math.radians(intr.vfov_deg), znear=0.05, zfar=200.0))
    gl = pyrender.OffscreenRenderer(intr.width, intr.height)
    try:
        ps.set_pose(cam, _gl_camera_pose(poses[0]))
        gl.render(ps, flags=pyrender.RenderFlags.FLAT)  # warm-up
        t = time.perf_counter()
        for k in range(frames):
            ps.set_pose(cam, _gl_camera_pose(poses[k % len(poses)]))
            gl.render(ps, flags=pyrender.RenderFlags.FLAT)
        return frames / (time.perf_counter() - t)
    finally:
        gl.delete()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=None, help="default 3 (--quick: 1)")
    ap.add_argument("--frames", type=int, default=None, help="default 60 (--quick: 30)")
    add_result_args(ap)
    args = ap.parse_args()
    args.seeds = args.seeds or (1 if args.quick else 3)
    args.frames = args.frames or (30 if args.quick else 60)
    rates, ratios = {}, {}
    from covpr_sim.records import CameraIntrinsics, Pose
    from covpr_sim.render.culling import cells_from_layout
    from covpr_sim.render.renderer import PointLight, Renderer, point_lights

    intr = CameraIntrinsics(200, 200, 90.0)
    rows = []
    box = box_room()
    # four ceiling lights, like any scene view (the renderer always uses the 4 nearest): same shader cost
    box_lights = [PointLight((sx * 1.5, sy * 1.0, 2.3), (1, 1, 1), 4.0) for sx in (-1, 1) for sy in (-1, 1)]
    with Renderer(box, intr, lights=box_lights, robot_body=None) as r:
        box_fps = fps(r, [Pose(0.0, 0.0, 1.0, k * math.pi / 8, 0.0) for k in range(16)], args.frames)
    rates["box_fps"] = box_fps
    rows.append(["box room", "-", "-", sum(len(g.faces) for g in box.geometry.values()), 1, "-", "-", box_fps, "100%",
                 "-", "-", "-", "-", "-", "-"])
    for family in FAMILIES:
        gen, mesh, glb, fs, tris, fpss = [], [], [], [], [], []
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            lay = generate_layout(load_preset(family), np.random.default_rng(seed))
            t1 = time.perf_counter()
            scene = build_mesh(lay)
            t2 = time.perf_counter()
            export_glb(scene)
            t3 = time.perf_counter()
            grid = free_space(lay, 0.25)
            t4 = time.perf_counter()
            gen.append(t1 - t0)
            mesh.append(t2 - t1)
            glb.append(t3 - t2)
            fs.append(t4 - t3)
            tris.append(sum(len(g.faces) for g in scene.geometry.values()))
            if seed == 0:  # one GL context per process: render the first seed only
                xy = grid.free_xy()
                pick = xy[np.linspace(0, len(xy) - 1, 16).astype(int)]
                poses = [Pose(float(p[0]), float(p[1]), 1.0, k * math.pi / 3, 0.0) for k, p in enumerate(pick)]
                pls = point_lights(lay.lights)
                with Renderer(scene, intr, lights=pls, robot_body=None, cells=cells_from_layout(lay)) as r:
                    fpss.append(fps(r, poses, args.frames))
                with Renderer(scene, intr, lights=pls, robot_body=None) as r:
                    uncut = fps(r, poses, args.frames)
                with Renderer(scene, CameraIntrinsics(100, 100, 90.0), lights=pls, robot_body=None,
                              cells=cells_from_layout(lay)) as r:
                    small = fps(r, poses, args.frames)
                flat = unlit_fps(scene, intr, poses, args.frames)
                with stretched_textures():
                    untiled_scene = build_mesh(lay)
                with Renderer(untiled_scene, intr, lights=pls, robot_body=None, cells=cells_from_layout(lay)) as r:
                    untiled = fps(r, poses, args.frames)
                away = [Pose(1e3 + k, 0.0, 1.0, 0.0, 0.0) for k in range(len(poses))]  # the building is behind
                with Renderer(scene, intr, lights=pls, robot_body=None) as r:
                    offscreen = fps(r, away, args.frames)
                untiled_tris = sum(len(g.faces) for g in untiled_scene.geometry.values())
        rows.append([
            family, f"{np.mean(gen) + np.mean(mesh):.2f} (max {max(g + m for g, m in zip(gen, mesh, strict=True)):.2f})",
            f"{np.mean(glb):.2f}", int(np.mean(tris)), int(scene.metadata["texture_count"]),
            "x".join(str(v) for v in scene.metadata["atlas_size_px"]), f"{np.mean(fs):.2f}", fpss[0],
            f"{100 * fpss[0] / box_fps:.0f}%", flat, f"{100 * fpss[0] / flat:.0f}%", uncut, small,
            f"{untiled_tris}: {untiled:.1f} ({100 * untiled / box_fps:.0f}%)", offscreen,
        ])
        rates[f"{family}_fps"], rates[f"{family}_unlit_fps"] = fpss[0], flat
        rates[f"{family}_no_culling_fps"], rates[f"{family}_100px_fps"] = uncut, small
        rates[f"{family}_untiled_fps"], rates[f"{family}_offscreen_fps"] = untiled, offscreen
        rates[f"{family}_untiled_triangles"] = untiled_tris
        ratios[f"untiled_vs_box_{family}"] = untiled / box_fps
        ratios[f"culling_speedup_{family}"] = fpss[0] / uncut
        ratios[f"fps_100px_vs_200px_{family}"] = small / fpss[0]
        ratios[f"procedural_vs_box_{family}"] = fpss[0] / box_fps
        ratios[f"procedural_vs_unlit_{family}"] = fpss[0] / flat
    headers = ["scene", "generate+mesh s", "glb export s", "triangles", "textures", "atlas px", "free space s",
               "FPS 200x200", "vs box", "unlit FPS", "vs unlit", "no culling FPS", "FPS 100x100",
               "what-if untiled: triangles: FPS (vs box)", "offscreen FPS"]
    print(f"machine: {machine_info()}")
    print(f"seeds per family: {args.seeds}; frames: {args.frames}; peak RSS {peak_rss_mib():.0f} MiB")
    print(markdown_table(headers, rows))
    write_results_json(args.json, "scene_build", rates, ratios, seeds=args.seeds, frames=args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
