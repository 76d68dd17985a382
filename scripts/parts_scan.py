"""Write a folder-of-parts scan, as artist tools export an interior: one OBJ per part, each with its MTL,
a PNG texture, Y up (the OBJ habit). Used by the worked example in docs/scenes.md.

The scene: a 9 x 6 m living room with a wooden floor and a 4 x 2 m reading area raised by 15 cm (a step on
two sides, a ramp on the third), a kitchen through a 1.2 m opening, a table with four legs, two chairs, a
sofa and a cabinet. No lights, no ceiling (as many exports are).

Usage: python scripts/parts_scan.py OUT_FOLDER
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

T = trimesh.transformations
TO_Y_UP = T.rotation_matrix(-np.pi / 2, [1, 0, 0])


def box(size, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(size, T.translation_matrix(centre))


def write_part(folder: Path, name: str, mesh: trimesh.Trimesh, kd, texture: str | None = None, tile_m: float = 1.0):
    """``name``.obj + ``name``.mtl; planar UVs every ``tile_m`` metres when textured."""
    m = trimesh.Trimesh(mesh.triangles.reshape(-1, 3), np.arange(len(mesh.faces) * 3).reshape(-1, 3), process=False)
    n = np.repeat(mesh.face_normals, 3, axis=0)
    v = m.vertices
    uv = np.where(np.abs(n[:, 2:3]) > 0.5, v[:, :2], np.where(np.abs(n[:, 0:1]) > 0.5, v[:, 1:], v[:, [0, 2]]))
    uv = uv / tile_m
    m.apply_transform(TO_Y_UP)
    lines = [f"mtllib {name}.mtl", f"usemtl {name}"]
    lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in m.vertices]
    lines += [f"vt {a:.5f} {b:.5f}" for a, b in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in m.faces]
    (folder / f"{name}.obj").write_text("\n".join(lines) + "\n")
    mtl = [f"newmtl {name}", "Kd {:.3f} {:.3f} {:.3f}".format(*kd)] + ([f"map_Kd {texture}"] if texture else [])
    (folder / f"{name}.mtl").write_text("\n".join(mtl) + "\n")


def textures(folder: Path) -> None:
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:128, 0:128]
    plank = (x // 32) % 2
    grain = 20 * np.sin(y / 3.0 + 4 * plank + rng.normal(0, 0.3, (128, 128)))
    wood = np.stack([150 + grain + 25 * plank, 100 + grain + 15 * plank, 60 + grain / 2], -1)
    Image.fromarray(np.clip(wood, 0, 255).astype(np.uint8)).save(folder / "oak.png")
    tiles = 200 - 60 * (((x % 32) < 2) | ((y % 32) < 2)) + rng.normal(0, 4, (128, 128))
    Image.fromarray(np.clip(np.stack([tiles, tiles, tiles * 0.95], -1), 0, 255).astype(np.uint8)).save(folder / "tiles.png")


def build(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    textures(folder)
    h, t = 2.6, 0.12
    # floor: living room x -4.5..4.5, kitchen x 4.5..8.5 (tiles); a raised reading area in a corner
    write_part(folder, "floor_living", box([9.0, 6.0, 0.1], [0.0, 0.0, -0.05]), (1, 1, 1), "oak.png", 1.5)
    write_part(folder, "floor_kitchen", box([4.0, 6.0, 0.1], [6.5, 0.0, -0.05]), (1, 1, 1), "tiles.png", 1.0)
    platform = trimesh.util.concatenate([
        box([4.0, 2.0, 0.15], [-2.5, 2.0, 0.075]),
        trimesh.convex.convex_hull(np.array([[-0.5, 1.0, 0.15], [-0.5, 3.0, 0.15], [1.0, 1.0, 0.0], [1.0, 3.0, 0.0],
                                             [-0.5, 1.0, 0.0], [-0.5, 3.0, 0.0]], float))])
    write_part(folder, "reading_platform", platform, (1, 1, 1), "oak.png", 1.5)
    walls = [box([t, 6.0 + t, h], [-4.5, 0, h / 2]), box([t, 6.0 + t, h], [8.5, 0, h / 2]),
             box([13.0 + t, t, h], [2.0, -3.0, h / 2]), box([13.0 + t, t, h], [2.0, 3.0, h / 2]),
             box([t, 2.4, h], [4.5, -1.8, h / 2]), box([t, 2.4, h], [4.5, 1.8, h / 2])]  # 1.2 m opening
    write_part(folder, "walls", trimesh.util.concatenate(walls), (0.86, 0.84, 0.78))
    table = [box([1.4, 0.8, 0.04], [1.5, -0.8, 0.74])] + [
        box([0.05, 0.05, 0.72], [1.5 + sx * 0.62, -0.8 + sy * 0.32, 0.36]) for sx in (-1, 1) for sy in (-1, 1)]
    write_part(folder, "table", trimesh.util.concatenate(table), (0.45, 0.28, 0.15))
    for k, (x, y) in enumerate(((1.5, -1.55), (1.5, -0.05))):
        chair = [box([0.45, 0.45, 0.05], [x, y, 0.45]), box([0.45, 0.05, 0.5], [x, y + (0.2 if k else -0.2), 0.72])]
        chair += [box([0.04, 0.04, 0.43], [x + sx * 0.2, y + sy * 0.2, 0.215]) for sx in (-1, 1) for sy in (-1, 1)]
        write_part(folder, f"chair_{k}", trimesh.util.concatenate(chair), (0.2, 0.35, 0.5))
    sofa = [box([2.0, 0.9, 0.42], [-2.0, -2.4, 0.21]), box([2.0, 0.2, 0.45], [-2.0, -2.75, 0.64])]
    write_part(folder, "sofa", trimesh.util.concatenate(sofa), (0.55, 0.2, 0.2))
    write_part(folder, "cabinet", box([0.6, 2.4, 0.9], [8.1, 0.6, 0.45]), (0.9, 0.9, 0.92))
    return folder


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        sys.exit(2)
    out = build(Path(sys.argv[1]))
    print(f"wrote {out} ({len(list(out.glob('*.obj')))} OBJ parts)")
