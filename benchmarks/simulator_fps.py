"""Simulator speed: ``Simulator.observe_all`` against bare renders of the same poses, same GL context.

Three loops over the same N robot poses (fresh random poses every round), interleaved call by call in a
rotating order so that a busy machine slows them alike:

- ``observe_all``: the API call (N views with the other robots' bodies drawn, depth, who sees whom, frozen
  observation records);
- ``bare``: N calls of ``Renderer.render(pose, robots=others)`` on the Simulator's own renderer: the same
  pixels, without the API (no visibility, no records);
- ``bare_no_bodies``: N calls of ``Renderer.render(pose)``: the scene alone, to show what drawing the
  other robots' bodies costs.

Rates are robot views per second; ratios are observe_all / bare and observe_all / bare_no_bodies from the
summed times of each round, median over rounds. The machine is shared: compare ratios, not rates.

    python benchmarks/simulator_fps.py [--scene office:3] [--size 128] [--robots 4] [--rounds 5]
                                       [--frames 20] [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import machine_info, markdown_table  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="office:3", help="what Simulator(scene) takes (default office:3)")
    ap.add_argument("--size", type=int, default=128, help="image side, pixels")
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=5, help="rounds of fresh poses (median ratio reported)")
    ap.add_argument("--frames", type=int, default=20, help="calls of each loop per round")
    ap.add_argument("--quick", action="store_true", help="3 rounds of 8 calls (about a minute)")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    args = ap.parse_args(argv)
    if args.quick:
        args.rounds, args.frames = 3, 8

    import numpy as np

    from covpr_sim import Simulator
    from covpr_sim.records import CameraIntrinsics

    t0 = time.perf_counter()
    sim = Simulator(args.scene, camera=CameraIntrinsics(args.size, args.size, 90.0), robots=args.robots, seed=0)
    build_s = time.perf_counter() - t0
    renderer = sim.renderer
    rng = np.random.default_rng(0)

    others = [[q for j, q in enumerate(sim.poses) if j != i] for i in range(sim.num_robots)]

    def run(mode: int) -> float:
        t = time.perf_counter()
        if mode == 0:
            sim.observe_all()
        elif mode == 1:
            for p, o in zip(sim.poses, others, strict=True):
                renderer.render(p, depth=True, robots=o)
        else:
            for p in sim.poses:
                renderer.render(p, depth=True)
        return time.perf_counter() - t

    for mode in (0, 1, 2):  # warm-up: shader compile, buffer upload
        run(mode)
    names = ("observe_all", "bare", "bare_no_bodies")
    per_round = []
    for _ in range(args.rounds):
        for i in range(sim.num_robots):
            sim.place_random(i, rng)
        others = [[q for j, q in enumerate(sim.poses) if j != i] for i in range(sim.num_robots)]
        total = [0.0, 0.0, 0.0]
        for f in range(args.frames):
            for m in range(3):
                mode = (m + f) % 3
                total[mode] += run(mode)
        per_round.append(total)
    # the API's own work per view, timed alone: which bodies may be in view, who sees whom from the depth
    from covpr_sim.placement.visibility import sees_row
    from covpr_sim.render.view import bodies_in_view

    depth = renderer.render(sim.poses[0]).depth_m
    drawn, t0 = [], time.perf_counter()
    for _ in range(args.frames):
        for k in range(sim.num_robots):
            drawn.append(len(bodies_in_view(renderer, sim.poses, k)))
            sees_row(k, sim.poses, depth, sim._body_points, sim.camera)
    api_ms = (time.perf_counter() - t0) * 1e3 / len(drawn)
    for _ in range(10 * args.frames):  # how many of the others are drawn at random poses
        for i in range(sim.num_robots):
            sim.place_random(i, rng)
        drawn += [len(bodies_in_view(renderer, sim.poses, k)) for k in range(sim.num_robots)]
    views = args.frames * args.robots
    rates = {f"{n}_views_per_s": round(statistics.median(views / t[k] for t in per_round), 2)
             for k, n in enumerate(names)}
    sim.close()
    ratios = {"observe_all_vs_bare": round(statistics.median(t[1] / t[0] for t in per_round), 3),
              "observe_all_vs_bare_no_bodies": round(statistics.median(t[2] / t[0] for t in per_round), 3)}
    result = {
        "benchmark": "simulator_fps",
        "machine": machine_info(),
        "config": {"scene": args.scene, "size": args.size, "robots": args.robots, "rounds": args.rounds,
                   "frames": args.frames, "scene_build_s": round(build_s, 2),
                   "bodies_drawn_per_view": round(float(np.mean(drawn)), 3)},
        "rates": rates,
        "ratios": ratios,
        "timings_ms": {"api_per_view": round(api_ms, 3)},
        "load_average_end": round(os.getloadavg()[0], 2),
    }
    print(markdown_table(
        ["scene", "size", "robots", "observe_all (views/s)", "bare (views/s)", "bare, no bodies (views/s)",
         "observe_all / bare", "observe_all / bare, no bodies"],
        [[args.scene, f"{args.size}x{args.size}", args.robots, *rates.values(),
          *(f"{v:.3f}" for v in ratios.values())]]))
    print(f"\nmedian of {args.rounds} rounds of {args.frames} interleaved calls; machine: {result['machine']} "
          f"(shared: compare ratios, not rates); load average at the end: {result['load_average_end']}\n"
          f"API work alone: {api_ms:.2f} ms per view; bodies drawn per view at random poses: "
          f"{result['config']['bodies_drawn_per_view']} of {args.robots - 1}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result


if __name__ == "__main__":
    main()
