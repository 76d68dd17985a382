"""Write the example scans that ``datasets/scan_example.toml`` names: six small closed halls, each on two
levels (a platform reached by a flight of stairs), as OBJ files with their MTL, Z up, in metres. They stand in
for your own scans in ``docs/scans_walkthrough.md``; the committed copies in ``datasets/scans/`` are what
this script writes (``tests/test_scans_walkthrough.py`` rebuilds them and compares the bytes).

Each hall differs in size, platform height and colours (walls, floor, platform, pillars), so the halls are
different buildings for the split check (one scan may not serve two splits) and places are told apart by
what a camera sees. Stair risers are 0.2 m, below the walkable analysis's 0.25 m step limit, so both levels
are one free space and the cameras follow the floor onto the platform.

Usage: python scripts/example_scans.py OUT_FOLDER     (the committed ones: datasets/scans)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

T = trimesh.transformations

HALLS = (  # name, width, depth, platform top (m), colour seed
    ("hall_a", 12.0, 6.0, 1.0, 1),
    ("hall_b", 10.0, 7.0, 0.8, 2),
    ("hall_c", 11.0, 6.5, 0.6, 3),
    ("hall_d", 9.0, 8.0, 1.0, 4),
    ("hall_e", 13.0, 5.5, 0.8, 5),
    ("hall_f", 10.0, 6.0, 0.6, 6),
)
RISER_M, TREAD_M, STAIR_W_M, HEADROOM_M, WALL_M = 0.2, 0.3, 1.6, 2.8, 0.1
"""Platforms stay at most 1 m high: the floor slab runs on under the solid platform, and a platform top within
camera height + 0.15 m of it keeps that hidden floor from reading as a walkable storey of its own."""


def box(size, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(size, T.translation_matrix(centre))


def hall_parts(width: float, depth: float, top: float, seed: int) -> list[tuple[str, trimesh.Trimesh, tuple]]:
    """(material, mesh, RGB in 0..1) parts of one hall: the floor at z = 0 for x < 0, a solid platform with its
    top at ``top`` beyond the stairs (n - 1 steps of ``RISER_M`` along the y = -depth/2 wall from x = 0), a
    ceiling ``HEADROOM_M`` above the platform, four walls of their own colours and two pillars per level."""
    rng = np.random.default_rng(seed)
    colour = lambda: tuple(float(c) for c in np.round(rng.uniform(0.25, 0.9, 3), 3))  # noqa: E731
    n = int(round(top / RISER_M))
    px = (n - 1) * TREAD_M
    height = top + HEADROOM_M
    parts = [("floor", box([width, depth, 0.1], [0, 0, -0.05]), colour()),
             ("platform", box([width / 2 - px, depth, top], [(px + width / 2) / 2, 0, top / 2]), colour()),
             ("ceiling", box([width, depth, 0.1], [0, 0, height + 0.05]), (0.92, 0.92, 0.9))]
    steps = [box([TREAD_M, STAIR_W_M, k * RISER_M], [(k - 0.5) * TREAD_M, -depth / 2 + STAIR_W_M / 2, k * RISER_M / 2])
             for k in range(1, n)]
    parts.append(("stairs", trimesh.util.concatenate(steps), colour()))
    for k, (sx, sy) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        size = [WALL_M, depth + WALL_M, height] if sx else [width + WALL_M, WALL_M, height]
        parts.append((f"wall{k}", box(size, [sx * width / 2, sy * depth / 2, height / 2]), colour()))
    pillars = [box([0.4, 0.4, height], [-width / 4, sy * depth / 4, height / 2]) for sy in (-1, 1)]
    pillars += [box([0.4, 0.4, HEADROOM_M], [(px + width / 2) / 2, sy * depth / 4, top + HEADROOM_M / 2])
                for sy in (-1, 1)]
    parts.append(("pillars", trimesh.util.concatenate(pillars), colour()))
    return parts


def write_scan(folder: Path, name: str, parts: list[tuple[str, trimesh.Trimesh, tuple]]) -> None:
    """``name``.obj (one ``usemtl`` group per part) and ``name``.mtl, fixed decimals: the same bytes every run."""
    obj, mtl, base = [f"mtllib {name}.mtl"], [], 1
    for material, mesh, rgb in parts:
        obj.append(f"usemtl {material}")
        obj += [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in mesh.vertices]
        obj += [f"f {a + base} {b + base} {c + base}" for a, b, c in mesh.faces]
        base += len(mesh.vertices)
        mtl += [f"newmtl {material}", "Kd {:.3f} {:.3f} {:.3f}".format(*rgb), ""]
    (folder / f"{name}.obj").write_text("\n".join(obj) + "\n")
    (folder / f"{name}.mtl").write_text("\n".join(mtl))


def write_examples(out: str | Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, width, depth, top, seed in HALLS:
        write_scan(out, name, hall_parts(width, depth, top, seed))
    return [out / f"{name}.obj" for name, *_ in HALLS]


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python scripts/example_scans.py OUT_FOLDER")
    for p in write_examples(sys.argv[1]):
        print(p)
