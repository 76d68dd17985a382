"""Meshes the scan tests build themselves (Z up unless said otherwise, metres): rooms as folders of OBJ
parts, vertex-coloured PLY, halls with a step and a ramp, two storeys, a ball, walls without a floor, a hall
with a platform reached by stairs, a hall with a 15 cm step and walls standing on either level."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

T = trimesh.transformations


def box(size, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(size, T.translation_matrix(centre))


def walls(width: float, depth: float, height: float, z0: float = 0.0, t: float = 0.1) -> list[trimesh.Trimesh]:
    """Four wall slabs around [-w/2, w/2] x [-d/2, d/2], standing on z0."""
    return [box([t, depth + t, height], [sx * width / 2, 0, z0 + height / 2]) for sx in (-1, 1)] + [
        box([width + t, t, height], [0, sy * depth / 2, z0 + height / 2]) for sy in (-1, 1)]


def write_obj(path: Path, mesh: trimesh.Trimesh, material: str, texture: str | None = None,
              color=(0.8, 0.8, 0.8)) -> None:
    """One OBJ part with its own MTL; with ``texture`` the faces get planar UVs and map_Kd names it."""
    mtl = path.with_suffix(".mtl")
    lines = [f"mtllib {mtl.name}", f"usemtl {material}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    uv = (mesh.vertices[:, :2] - mesh.vertices[:, :2].min(0)) / 1.0
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n")
    m = [f"newmtl {material}", "Kd {:.3f} {:.3f} {:.3f}".format(*color)]
    if texture:
        m.append(f"map_Kd {texture}")
    mtl.write_text("\n".join(m) + "\n")


def parts_folder(folder: Path, width=6.0, depth=4.0, height=2.5) -> Path:
    """floor.obj (checker PNG texture), walls.obj, table.obj, each with an MTL: a Y-up export, as artist
    tools write OBJ (the Z-up geometry rotated -90 deg about X)."""
    folder.mkdir(parents=True, exist_ok=True)
    to_y = T.rotation_matrix(-np.pi / 2, [1, 0, 0])
    check = (np.indices((64, 64)).sum(0) // 8 % 2 * 150 + 80).astype(np.uint8)
    tex = np.stack([check, check // 2 + 60, check // 3 + 40], -1)
    Image.fromarray(tex).save(folder / "oak.png")
    floor = box([width, depth, 0.1], [0, 0, -0.05])
    wall = trimesh.util.concatenate(walls(width, depth, height))
    table = trimesh.util.concatenate([box([1.0, 0.6, 0.05], [1.2, 0.5, 0.725])] + [
        box([0.05, 0.05, 0.7], [1.2 + sx * 0.45, 0.5 + sy * 0.25, 0.35]) for sx in (-1, 1) for sy in (-1, 1)])
    for name, mesh, kw in (("floor", floor, {"texture": "oak.png"}), ("walls", wall, {"color": (0.9, 0.9, 0.85)}),
                           ("table", table, {"color": (0.5, 0.3, 0.2)})):
        m = mesh.copy()
        m.apply_transform(to_y)
        write_obj(folder / f"{name}.obj", m, name, **kw)
    return folder


def vertex_coloured_room(width=6.0, depth=4.0, height=2.5) -> trimesh.Trimesh:
    """A closed room (floor, walls, ceiling) as one mesh with per-vertex colours (red floor, light walls)."""
    parts = [box([width, depth, 0.1], [0, 0, -0.05]), box([width, depth, 0.1], [0, 0, height + 0.05])]
    parts += walls(width, depth, height)
    m = trimesh.util.concatenate(parts).subdivide()
    col = np.where(m.vertices[:, 2:3] < 0.01, [200, 40, 40, 255], [220, 220, 200, 255]).astype(np.uint8)
    return trimesh.Trimesh(m.vertices, m.faces, vertex_colors=col, process=False)


def stepped_hall() -> trimesh.Trimesh:
    """A 14 x 6 m hall on three levels: x < 0 at z = 0; 0 < x < 3 at z = 0.15 (a 15 cm step at x = 0);
    x > 5 at z = 0.45, reached only by a ramp (x 3..5, y > 0, 8.5 deg) beside a solid block (y < 0)."""
    parts = [box([6.0, 6.0, 0.1], [-3.0, 0, -0.05]), box([3.0, 6.0, 0.25], [1.5, 0, 0.025]),
             box([3.0, 6.0, 0.55], [6.5, 0, 0.175])]
    parts.append(trimesh.convex.convex_hull(np.array(
        [[3, 0, 0.15], [5, 0, 0.45], [3, 3, 0.15], [5, 3, 0.45], [3, 0, -0.1], [5, 0, -0.1], [3, 3, -0.1],
         [5, 3, -0.1]], float)))
    parts.append(box([2.0, 3.0, 3.0], [4.0, -1.5, 1.4]))
    parts += [w.apply_translation([1.0, 0, 0]) for w in walls(14.0, 6.0, 3.0, z0=-0.1)]
    return trimesh.util.concatenate(parts)


def two_storey(width=8.0, depth=6.0, storey_h=3.0) -> trimesh.Trimesh:
    """Two storeys of one box room each, slabs 0.1 m thick, a roof; the upper storey has a table."""
    parts = [box([width, depth, 0.1], [0, 0, -0.05]), box([width, depth, 0.1], [0, 0, storey_h + 0.05]),
             box([width, depth, 0.1], [0, 0, 2 * storey_h + 0.15])]
    parts += walls(width, depth, 2 * storey_h + 0.2)
    parts.append(box([1.2, 0.8, 0.75], [1.0, 1.0, storey_h + 0.1 + 0.375]))
    return trimesh.util.concatenate(parts)


def ball(radius=3.0) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=radius)


def walls_only(width=6.0, depth=4.0, height=3.2) -> trimesh.Trimesh:
    return trimesh.util.concatenate(walls(width, depth, height))


def plane(width: float, depth: float, z: float, up: bool = True) -> trimesh.Trimesh:
    """A single-sided rectangle centred on the origin at height z, facing up (or down)."""
    v = np.array([[-width / 2, -depth / 2, z], [width / 2, -depth / 2, z], [width / 2, depth / 2, z],
                  [-width / 2, depth / 2, z]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]] if up else [[0, 2, 1], [0, 3, 2]], process=False)


def two_level_hall(top=1.0, riser=0.2, width=12.0, depth=6.0, headroom=3.0, stair_w=1.6) -> trimesh.Trimesh:
    """A closed hall (ceiling ``top + headroom``): the floor at z = 0 for x < 0, a solid platform with its
    top at ``top`` for x > (n - 1) x 0.3 m (n = top / riser), reached by a flight of n - 1 steps of exactly
    ``riser`` (0.3 m treads, ``stair_w`` wide) along the y = -depth/2 wall, starting at x = 0."""
    n = int(round(top / riser))
    tread = 0.3
    px = (n - 1) * tread
    parts = [box([width, depth, 0.1], [0, 0, -0.05]),
             box([width / 2 - px, depth, top], [(px + width / 2) / 2, 0, top / 2]),
             box([width, depth, 0.1], [0, 0, top + headroom + 0.05])]
    parts += [box([tread, stair_w, k * riser], [(k - 0.5) * tread, -depth / 2 + stair_w / 2, k * riser / 2])
              for k in range(1, n)]
    parts += walls(width, depth, top + headroom)
    return trimesh.util.concatenate(parts)


def step_hall(walls_z0: float, width=12.0, depth=8.0, height=3.0, step_m=0.15) -> trimesh.Trimesh:
    """A closed hall whose floor is one upward plane at z = 0, with a solid ``step_m`` platform over the
    half x > 0 (the step lies on a 5 cm cell boundary of the free-space grid) and walls from ``walls_z0``
    (0: standing on the lower floor; below 0: reaching below it) to the ceiling."""
    parts = [plane(width, depth, 0.0), box([width / 2, depth, step_m], [width / 4, 0, step_m / 2]),
             plane(width, depth, height, up=False)]
    parts += walls(width, depth, height - walls_z0, z0=walls_z0)
    return trimesh.util.concatenate(parts)
