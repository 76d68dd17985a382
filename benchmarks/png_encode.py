"""PNG encoding of dataset frames: milliseconds per frame and file size for zlib settings, interleaved.

Frames are rendered from a procedural apartment at the dataset size (200 x 200 by default), as the
generator writes them; each setting encodes every frame once per round, the settings take turns in every
round (the machine is shared), and each ratio to the shipped setting (``covpr_sim.imageio``) has a 95 %
bootstrap interval over rounds.

Usage: python benchmarks/png_encode.py [--frames 100] [--size 200] [--rounds 6] [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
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

from covpr_sim.imageio import RGB_PNG_PARAMS  # noqa: E402

SETTINGS = {
    "shipped (level 1, Huffman only)": RGB_PNG_PARAMS,
    "level 1, default strategy": [cv2.IMWRITE_PNG_COMPRESSION, 1],
    "level 3, default strategy": [cv2.IMWRITE_PNG_COMPRESSION, 3],
    "level 1, run-length": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE],
}


def frames(n: int, size: int) -> list[np.ndarray]:
    """n BGR frames (size x size) of apartment seed 0 from free-space poses, as the generator renders them."""
    from covpr_sim.records import CameraIntrinsics, Pose
    from covpr_sim.render.culling import cells_from_layout
    from covpr_sim.render.renderer import Renderer, point_lights
    from scenes import build_mesh, free_space, generate_layout, load_preset

    lay = generate_layout(load_preset("apartment"), np.random.default_rng(0))
    xy = free_space(lay, 0.25).free_xy()
    pick = xy[np.linspace(0, len(xy) - 1, n).astype(int)]
    with Renderer(build_mesh(lay), CameraIntrinsics(size, size, 90.0), lights=point_lights(lay.lights),
                  robot_body=None, cells=cells_from_layout(lay)) as r:
        return [np.ascontiguousarray(r.render(Pose(float(p[0]), float(p[1]), 1.0, k * math.pi / 3, 0.0)).rgb[..., ::-1])
                for k, p in enumerate(pick)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None, help="default 100 (--quick: 30)")
    ap.add_argument("--size", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=None, help="default 6 (--quick: 3)")
    add_result_args(ap)
    args = ap.parse_args()
    imgs = frames(args.frames or (30 if args.quick else 100), args.size)
    sizes = {name: float(np.mean([len(cv2.imencode(".png", im, p)[1]) for im in imgs])) for name, p in SETTINGS.items()}

    def job(params):
        def run() -> int:
            for im in imgs:
                cv2.imencode(".png", im, params)
            return len(imgs)
        return run

    t = interleaved({name: job(p) for name, p in SETTINGS.items()}, args.rounds or (3 if args.quick else 6))
    shipped = next(iter(SETTINGS))
    rows, rates, ratios = [], {}, {}
    for name in SETTINGS:
        key = name.split(" (")[0].replace(",", "").replace(" ", "_")
        ms = 1e3 / rate(t[name])
        speed = rate_ratio(t[shipped], t[name])  # how many times faster the shipped setting encodes
        rates[f"encode_ms_{key}"], rates[f"file_kib_{key}"] = ms, sizes[name] / 1024
        if name != shipped:
            ratios[f"shipped_speedup_vs_{key}"], ratios[f"shipped_speedup_vs_{key}_lo"], \
                ratios[f"shipped_speedup_vs_{key}_hi"] = speed
            ratios[f"shipped_size_vs_{key}"] = sizes[shipped] / sizes[name]
        rows.append([name, ms, sizes[name] / 1024, "-" if name == shipped else with_interval(speed),
                     f"{sizes[shipped] / sizes[name]:.2f}"])
    print(f"machine: {machine_info()}; {len(imgs)} frames {args.size} x {args.size} (apartment seed 0), "
          f"{len(t[shipped])} interleaved rounds [95 % bootstrap interval over rounds]")
    print(markdown_table(["setting", "ms per frame", "KiB per frame", "shipped is x faster", "shipped size / this"],
                         rows))
    write_results_json(args.json, "png_encode", rates, ratios, frames=len(imgs), size=args.size)


if __name__ == "__main__":
    main()
