"""Scene build benchmark: per family, seconds to generate + mesh one scene (and GLB export), triangles,
textures, free-space time, and render FPS at 200 x 200 versus a plain textured box room in the same run.

Also the unlit ceiling of each family: a bare pyrender loop with ``RenderFlags.FLAT`` (textured triangles,
no lighting) over the same merged scene from the same poses; ``procedural_vs_unlit`` = lit FPS / that.
The renderer bakes its lighting and culls rooms hidden behind walls (``culling_speedup`` = FPS with portal
culling / FPS drawing every triangle, same renderer, same poses), and the same scene at 100 x 100
(``fps_100px_vs_200px``) shows whether a frame's cost is in its pixels or in its triangles.

What-ifs bound what is left: ``untiled_vs_box`` renders the scene built with every texture stretched
once over its face instead of repeating every ``tile_m`` (the triangle count that shader-side texture
repetition would give; not the shipped look), ``bare_rooms_vs_box`` the same building without its
furniture (rooms, doors, fixtures, tiled as shipped: how much of the gap the furniture's triangles make),
``bare_untiled_vs_box`` without furniture and untiled (the least geometry this building can have), and
``offscreen_fps`` renders the full scene from cameras looking away from the building (every triangle
transformed and clipped, no pixel drawn: the cost of the vertex stage alone).

Every loop of a family (and the box room's) is open at once and they run interleaved: each round renders
``--block`` frames with every loop in turn, so all of them see the same machine (it is shared), and every
ratio carries a 95 % bootstrap interval over rounds.

Usage: python benchmarks/scene_build.py [--seeds 3] [--rounds 8] [--block 10] [--families apartment,office,hall]
       [--quick] [--json PATH]
Targets (2-core CPU): office generate+mesh < 3 s, < 300k triangles, FPS within 20 % of the box room and of
the unlit ceiling.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    add_result_args,
    interleaved,
    machine_info,
    markdown_table,
    peak_rss_mib,
    rate,
    rate_ratio,
    with_interval,
    write_results_json,
)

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


def triangles(scene: trimesh.Scene) -> int:
    return sum(len(g.faces) for g in scene.geometry.values())


def frames_job(renderer, poses, block: int):
    """A job for :func:`common.interleaved`: render the next ``block`` poses (cycling) with a Renderer."""
    k = [0]

    def job() -> int:
        for _ in range(block):
            renderer.render(poses[k[0] % len(poses)])
            k[0] += 1
        return block
    return job


class UnlitLoop:
    """A bare pyrender loop with RenderFlags.FLAT over the merged scene (no lights at all): the unlit ceiling."""

    def __init__(self, scene, intr, poses, block: int) -> None:
        import pyrender

        from covpr_sim.render.renderer import _gl_camera_pose, merge_by_material, scene_items

        self._pyrender, self._pose = pyrender, _gl_camera_pose
        self.scene = pyrender.Scene(ambient_light=(1.0, 1.0, 1.0))
        self.scene.add(pyrender.Mesh(merge_by_material(scene_items(scene))))
        self.cam = self.scene.add(pyrender.PerspectiveCamera(yfov=math.radians(intr.vfov_deg), znear=0.05, zfar=200.0))
        self.gl = pyrender.OffscreenRenderer(intr.width, intr.height)
        self.poses, self.block, self.k = poses, block, 0

    def __call__(self) -> int:
        for _ in range(self.block):
            self.scene.set_pose(self.cam, self._pose(self.poses[self.k % len(self.poses)]))
            self.gl.render(self.scene, flags=self._pyrender.RenderFlags.FLAT)
            self.k += 1
        return self.block

    def close(self) -> None:
        from covpr_sim.render.renderer import _delete_keeping_display

        _delete_keeping_display(self.gl)  # the Renderers open beside it share the EGL display


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=None, help="default 3 (--quick: 1)")
    ap.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 8; --quick: 4)")
    ap.add_argument("--block", type=int, default=10, help="frames per loop per round")
    ap.add_argument("--families", default=",".join(FAMILIES), help="comma-separated scene families")
    add_result_args(ap)
    args = ap.parse_args()
    args.seeds = args.seeds or (1 if args.quick else 3)
    args.rounds = args.rounds or (4 if args.quick else 8)
    rates, ratios = {}, {}
    from covpr_sim.records import CameraIntrinsics, Pose
    from covpr_sim.render.culling import cells_from_layout
    from covpr_sim.render.renderer import PointLight, Renderer, point_lights

    intr = CameraIntrinsics(200, 200, 90.0)
    rows = []
    box = box_room()
    # four ceiling lights, like any scene view (the renderer always uses the 4 nearest): same shader cost
    box_lights = [PointLight((sx * 1.5, sy * 1.0, 2.3), (1, 1, 1), 4.0) for sx in (-1, 1) for sy in (-1, 1)]
    box_poses = [Pose(0.0, 0.0, 1.0, k * math.pi / 8, 0.0) for k in range(16)]
    box_fps = []
    with contextlib.ExitStack() as keep:
        box_r = keep.enter_context(Renderer(box, intr, lights=box_lights, robot_body=None))
        for family in args.families.split(","):
            gen, mesh, glb, fs, tris = [], [], [], [], []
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
                tris.append(triangles(scene))
                if seed == 0:
                    seed0 = (lay, scene, grid)
            # the first seed's renders, every loop beside the box room's, interleaved in rounds
            lay, scene, grid = seed0
            xy = grid.free_xy()
            pick = xy[np.linspace(0, len(xy) - 1, 16).astype(int)]
            poses = [Pose(float(p[0]), float(p[1]), 1.0, k * math.pi / 3, 0.0) for k, p in enumerate(pick)]
            away = [Pose(1e3 + k, 0.0, 1.0, 0.0, 0.0) for k in range(len(poses))]  # the building is behind
            pls, cells, n = point_lights(lay.lights), cells_from_layout(lay), args.block
            bare = dataclasses.replace(lay, furniture=())
            with stretched_textures():
                untiled, bare_untiled = build_mesh(lay), build_mesh(bare)
            whatifs = {"untiled": untiled, "bare_rooms": build_mesh(bare), "bare_untiled": bare_untiled}
            with contextlib.ExitStack() as opened:
                def open_(sc, size=intr, pls=pls, **kw):
                    return opened.enter_context(Renderer(sc, size, lights=pls, robot_body=None, **kw))

                unlit = UnlitLoop(scene, intr, poses, n)
                opened.callback(unlit.close)
                jobs = {"box": frames_job(box_r, box_poses, n),
                        "ours": frames_job(open_(scene, cells=cells), poses, n),
                        "no_culling": frames_job(open_(scene), poses, n),
                        "100px": frames_job(open_(scene, CameraIntrinsics(100, 100, 90.0), cells=cells), poses, n),
                        "unlit": unlit,
                        **{k: frames_job(open_(sc, cells=cells), poses, n) for k, sc in whatifs.items()},
                        "offscreen": frames_job(open_(scene), away, n)}
                t = interleaved(jobs, args.rounds)
            est = {
                f"procedural_vs_box_{family}": rate_ratio(t["ours"], t["box"]),
                f"procedural_vs_unlit_{family}": rate_ratio(t["ours"], t["unlit"]),
                f"culling_speedup_{family}": rate_ratio(t["ours"], t["no_culling"]),
                f"fps_100px_vs_200px_{family}": rate_ratio(t["100px"], t["ours"]),
                **{f"{k}_vs_box_{family}": rate_ratio(t[k], t["box"]) for k in whatifs},
            }
            for name, (v, lo, hi) in est.items():
                ratios[name], ratios[f"{name}_lo"], ratios[f"{name}_hi"] = v, lo, hi
            box_fps.append(rate(t["box"]))
            for job, name in (("ours", "fps"), ("unlit", "unlit_fps"), ("no_culling", "no_culling_fps"),
                              ("100px", "100px_fps"), ("offscreen", "offscreen_fps"),
                              *((k, f"{k}_fps") for k in whatifs)):
                rates[f"{family}_{name}"] = rate(t[job])
            rates[f"{family}_triangles"] = tris[0]  # seed 0's, the one rendered
            for k, sc in whatifs.items():
                rates[f"{family}_{k}_triangles"] = triangles(sc)
            rates[f"{family}_box_fps"] = box_fps[-1]
            rows.append([
                family, f"{np.mean(gen) + np.mean(mesh):.2f} (max {max(g + m for g, m in zip(gen, mesh, strict=True)):.2f})",
                f"{np.mean(glb):.2f}", int(np.mean(tris)), f"{np.mean(fs):.2f}", box_fps[-1], rates[f"{family}_fps"],
                with_interval(est[f"procedural_vs_box_{family}"]), with_interval(est[f"procedural_vs_unlit_{family}"]),
                with_interval(est[f"culling_speedup_{family}"]), with_interval(est[f"fps_100px_vs_200px_{family}"]),
                *(f"{triangles(sc)}: {with_interval(est[f'{k}_vs_box_{family}'])}" for k, sc in whatifs.items()),
                rates[f"{family}_offscreen_fps"],
            ])
    rates["box_fps"] = float(np.mean(box_fps))
    headers = ["scene", "generate+mesh s", "glb export s", "triangles", "free space s", "box room FPS", "FPS",
               "vs box room", "vs unlit bare", "culling speed-up", "100 px / 200 px",
               "what-if untiled: triangles: vs box", "what-if no furniture: triangles: vs box",
               "what-if no furniture, untiled: triangles: vs box", "offscreen FPS"]
    print(f"machine: {machine_info()}")
    print(f"seeds per family: {args.seeds} (build columns; renders of seed 0); 200 x 200 unless noted; "
          f"{args.rounds} interleaved rounds of {args.block} frames per loop, ratios [95 % bootstrap interval over "
          f"rounds]; box room 192 triangles; peak RSS {peak_rss_mib():.0f} MiB")
    print(markdown_table(headers, rows))
    write_results_json(args.json, "scene_build", rates, ratios, seeds=args.seeds, rounds=args.rounds,
                       block=args.block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
