"""Rendering beside another thread of the same process: how much the GIL costs the render thread.

pyrender makes a hundred or so OpenGL calls per frame, and PyOpenGL releases the GIL around each one. A
thread beside it that runs Python takes the GIL at every release and keeps it until the switch interval
asks for it back (``sys.setswitchinterval``, 5 ms by default), so the render thread waits at almost every
call. This benchmark renders a procedural apartment (seed 0, 16 free-space poses, 200 x 200, portal culling,
as ``scene_build.py``) with a companion thread running the whole time:

- ``alone``: no companion;
- ``gil_free``: sha256 over a 32 MiB buffer (C code that releases the GIL: the cores are shared, the GIL is not);
- ``png_encoder``: the generator's encoder thread's work, encoding one frame's RGB and depth PNGs repeatedly;
- ``python``: a pure-Python loop;
- ``scene_build``: building the apartment's mesh again and again, as the generator's lookahead thread does.

Every companion that holds the GIL runs at each switch interval of ``--switch-intervals``. The jobs take
turns in every round (the machine is shared), and each rate is reported against ``alone`` with a 95 %
bootstrap interval over rounds, with the render thread's CPU per frame.

Usage: python benchmarks/render_beside_threads.py [--rounds 4] [--block 40] [--switch-intervals 0.005,0.0002]
       [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    add_result_args,
    interleaved,
    machine_info,
    markdown_table,
    rate,
    rate_ratio,
    with_interval,
    write_results_json,
)


def companions(layout, frame) -> dict[str, Callable[[threading.Event], None]]:
    """name -> a loop that runs until its event is set."""
    from covpr_sim.imageio import encode_depth_png, encode_rgb_png
    from scenes import build_mesh

    def gil_free(stop):
        buf = bytes(32 << 20)
        while not stop.is_set():
            hashlib.sha256(buf).digest()

    def png_encoder(stop):
        while not stop.is_set():
            encode_rgb_png(frame.rgb)
            encode_depth_png(frame.depth_m)

    def python(stop):  # bytecode only: holds the GIL but for the switch interval
        total = 0
        while not stop.is_set():
            for i in range(1_000):
                total += i * i

    def scene_build(stop):
        while not stop.is_set():
            build_mesh(layout)

    return {"gil_free": gil_free, "png_encoder": png_encoder, "python": python, "scene_build": scene_build}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 4; --quick: 2)")
    ap.add_argument("--block", type=int, default=None, help="frames per job per round (default 40; --quick: 10)")
    ap.add_argument("--switch-intervals", default="0.005,0.0002", help="seconds, for the GIL-holding companions")
    add_result_args(ap)
    args = ap.parse_args()
    rounds = args.rounds or (2 if args.quick else 4)
    block = args.block or (10 if args.quick else 40)
    intervals = [float(s) for s in args.switch_intervals.split(",")]

    from covpr_sim.records import CameraIntrinsics, Pose
    from covpr_sim.render.culling import cells_from_layout
    from covpr_sim.render.renderer import Renderer, point_lights
    from scenes import build_mesh, free_space, generate_layout, load_preset

    intr = CameraIntrinsics(200, 200, 90.0)
    lay = generate_layout(load_preset("apartment"), np.random.default_rng(0))
    xy = free_space(lay, 0.25).free_xy()
    pick = xy[np.linspace(0, len(xy) - 1, 16).astype(int)]
    poses = [Pose(float(p[0]), float(p[1]), 1.0, k * math.pi / 3, 0.0) for k, p in enumerate(pick)]
    default_interval = sys.getswitchinterval()
    cpu: dict[str, float] = {}
    with Renderer(build_mesh(lay), intr, lights=point_lights(lay.lights), robot_body=None,
                  cells=cells_from_layout(lay)) as r:
        loops = companions(lay, r.render(poses[0]))
        k = [0]

        def job(name: str, loop, interval: float):
            def run() -> int:
                stop = threading.Event()
                th = threading.Thread(target=loop, args=(stop,), daemon=True) if loop else None
                sys.setswitchinterval(interval)
                if th:
                    th.start()
                    time.sleep(0.02)  # the companion is running before the first frame
                c = time.thread_time()
                for _ in range(block):
                    r.render(poses[k[0] % len(poses)])
                    k[0] += 1
                cpu[name] = cpu.get(name, 0.0) + time.thread_time() - c
                stop.set()
                if th:
                    th.join()
                sys.setswitchinterval(default_interval)
                return block
            return run

        jobs = {"alone": job("alone", None, default_interval),
                "gil_free": job("gil_free", loops["gil_free"], default_interval)}
        for name in ("png_encoder", "python", "scene_build"):
            for s in intervals:
                jobs[f"{name}@{s:g}"] = job(f"{name}@{s:g}", loops[name], s)
        t = interleaved(jobs, rounds)
    frames = {name: t[name][:, 0].sum() + block for name in t}  # the warm-up round counts in cpu
    rates, ratios, rows = {}, {}, []
    cpu_alone = cpu["alone"] / frames["alone"]
    for name in jobs:
        est = rate_ratio(t[name], t["alone"])
        rates[f"{name}_fps"] = rate(t[name])
        rates[f"{name}_render_cpu_ms"] = 1e3 * cpu[name] / frames[name]
        if name != "alone":
            ratios[f"{name}_vs_alone"], ratios[f"{name}_vs_alone_lo"], ratios[f"{name}_vs_alone_hi"] = est
        companion, _, interval = name.partition("@")
        rows.append([companion, interval or f"{default_interval:g}", rates[f"{name}_fps"], with_interval(est),
                     f"{rates[f'{name}_render_cpu_ms']:.2f} ({cpu[name] / frames[name] / cpu_alone:.2f}x)"])
    print(f"machine: {machine_info()}; apartment seed 0, 200 x 200, {rounds} interleaved rounds of {block} frames "
          "per job, [95 % bootstrap interval over rounds]")
    print(markdown_table(["companion thread", "GIL switch interval s", "render FPS", "rate vs alone",
                          "render thread CPU ms / frame (vs alone)"], rows))
    write_results_json(args.json, "render_beside_threads", rates, ratios, rounds=rounds, block=block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
