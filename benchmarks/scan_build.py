"""Scan build benchmark: ``covpr-sim scene --mesh`` on a scanner-like mesh of about 170k triangles.

The scan is built here: a procedural apartment (seed 0) flattened into one vertex-coloured PLY mesh and
subdivided to at least ``--triangles`` faces, as a scanner would deliver it (one fused surface, small
triangles, no textures, no lights). Reported: seconds of the whole command in a fresh process (import, read,
up-axis auto = two floor analyses, lights, scene.glb, top-down map, 6 rendered views), and in-process
seconds per stage (the views are rendered on the Z-up reading; poses are in the mesh's own frame), and the
command's CPU time (user + system over all its threads), which does not grow with other jobs' load. Target: under 15 s on the project's 2-core machine.

Usage: python benchmarks/scan_build.py [--triangles 170000] [--rounds 3] [--quick] [--json PATH]
The machine is shared: absolute seconds vary with its load (the load average is recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, markdown_table  # noqa: E402


def scanner_mesh(min_faces: int) -> trimesh.Trimesh:
    """A procedural apartment as one vertex-coloured mesh with at least ``min_faces`` small triangles."""
    import scenes
    from scenes.external import world_triangles

    spec = scenes.load_preset("apartment", {"texture_size_px": 32})
    layout = scenes.generate_layout(spec, np.random.default_rng(0))
    tris = world_triangles(scenes.build_mesh(layout))
    mesh = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(len(tris) * 3).reshape(-1, 3), process=False)
    while len(mesh.faces) < min_faces:  # split the longest-edged faces first, like a scanner's even sampling
        edge = np.max(np.linalg.norm(mesh.triangles - np.roll(mesh.triangles, 1, axis=1), axis=2), axis=1)
        pick = np.argsort(-edge)[: max(1, (min_faces - len(mesh.faces)) // 3 + 1)]
        v, f = trimesh.remesh.subdivide(mesh.vertices, mesh.faces, face_index=pick)
        mesh = trimesh.Trimesh(v, f, process=False)
    z = mesh.vertices[:, 2]
    shade = np.clip(120 + 40 * np.sin(mesh.vertices[:, 0]) + 30 * (z > 0.05), 0, 255).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.stack([shade, shade - 10, shade - 25, np.full_like(shade, 255)], 1))
    return mesh


def write_results_json(path: str | None, doc: dict) -> None:
    """The JSON layout the benchmark scripts share: benchmark, machine, load_average, rates, ratios, ..."""
    if not path:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(p)


def stage_times(ply: Path) -> dict[str, float]:
    """In-process seconds: read, up-axis auto (both analyses), lights, glb export."""
    from scenes.external import choose_up_axis, read_parts, world_triangles
    from scenes.frames import export_scene_glb
    from scenes.walkable import analyse_walkable

    t0 = time.perf_counter()
    scene, files = read_parts(ply)
    tris = world_triangles(scene)
    t1 = time.perf_counter()
    w_z = analyse_walkable(tris)
    t2 = time.perf_counter()
    choose_up_axis(tris, "auto", files, analyse_walkable)
    t3 = time.perf_counter()
    export_scene_glb(scene)
    t4 = time.perf_counter()
    from covpr_sim.commands.scene import view_poses
    from covpr_sim.records import CameraIntrinsics
    from covpr_sim.render.renderer import Renderer

    with Renderer(scene, CameraIntrinsics(320, 240, 90.0), robot_body=None, double_sided=True) as r:
        t5 = time.perf_counter()
        for p, _ in view_poses(w_z.free, None, 6):
            r.render(p, depth=True)
        t6 = time.perf_counter()
    return {"read_s": t1 - t0, "analysis_one_axis_s": t2 - t1, "up_axis_auto_s": t3 - t2, "glb_export_s": t4 - t3,
            "renderer_setup_s": t5 - t4, "six_views_320x240_s": t6 - t5,
            "free_m2": float(w_z.free.free.sum()) * w_z.free.resolution_m**2}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--triangles", type=int, default=170_000)
    ap.add_argument("--rounds", type=int, default=3, help="command runs (the median is reported)")
    ap.add_argument("--quick", action="store_true", help="one round (about a minute)")
    ap.add_argument("--json", metavar="PATH", default=None, help="also write the results as JSON to PATH")
    args = ap.parse_args()
    rounds = 1 if args.quick else args.rounds
    print(machine_info())
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "scan.ply"
        mesh = scanner_mesh(args.triangles)
        mesh.export(ply)
        n = len(mesh.faces)
        stages = stage_times(ply)
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        cmd_s, cpu_s, out_line = [], [], ""
        for k in range(rounds):
            out = Path(tmp) / f"out{k}"
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            r = subprocess.run([sys.executable, "-c", "import sys; from covpr_sim.cli import main; sys.exit(main())",
                                "scene", "--mesh", str(ply), "--out", str(out)], env=env, capture_output=True,
                               text=True)
            cmd_s.append(time.perf_counter() - t)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu_s.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
            if r.returncode != 0:
                print(r.stdout, r.stderr)
                return 1
            out_line = r.stdout.strip().splitlines()[0]
    med, cpu = float(np.median(cmd_s)), float(np.median(cpu_s))
    rows = [["triangles", n], ["`covpr-sim scene --mesh` (fresh process, median)", f"{med:.1f} s"],
            ["its CPU time (user + system, all threads)", f"{cpu:.1f} s"],
            ["read + flatten", f"{stages['read_s']:.2f} s"], ["floor analysis, one axis", f"{stages['analysis_one_axis_s']:.2f} s"],
            ["up axis auto (both axes)", f"{stages['up_axis_auto_s']:.2f} s"], ["scene.glb export", f"{stages['glb_export_s']:.2f} s"],
            ["renderer setup", f"{stages['renderer_setup_s']:.2f} s"],
            ["6 views 320 x 240 (with depth)", f"{stages['six_views_320x240_s']:.2f} s"],
            ["robot free space", f"{stages['free_m2']:.1f} m^2"]]
    print(markdown_table(["what", "value"], rows))
    print(out_line)
    print(f"target: under 15 s on 2 cores -> {'met' if med < 15 else 'NOT met'} ({med:.1f} s wall, {cpu:.1f} s CPU, "
          f"rounds {rounds}, load average {os.getloadavg()[0]:.1f}; shared machine: with a load average above the "
          "core count the wall time mostly measures waiting, while the CPU time bounds the idle wall time)")
    write_results_json(args.json, {
        "benchmark": "scan_build", "machine": machine_info(), "load_average": list(os.getloadavg()),
        "rates": {"scene_mesh_command_s": med, "scene_mesh_command_cpu_s": cpu, **{k: v for k, v in stages.items() if k.endswith("_s")}},
        "ratios": {"command_s_over_target_15_s": med / 15.0}, "triangles": n, "rounds": cmd_s, "rounds_cpu_s": cpu_s})
    return 0


if __name__ == "__main__":
    sys.exit(main())
