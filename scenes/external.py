"""External scans: Gibson, Replica, Matterport-style meshes, artist interiors exported as a folder of OBJ
parts, vertex-coloured PLY from a scanner.

Inputs (:func:`mesh_files`): a mesh file (.glb/.gltf/.obj/.ply/.stl/.off), a folder (every mesh file in it
and its subfolders, sorted), or several of these, making one scene. trimesh reads each file; OBJ materials
and textures resolve relative to each OBJ through its MTL; vertex colours are kept. Textures the
environment cannot decode (KTX2/Basis Universal, as in some Habitat-era GLBs) and Draco-compressed meshes
are refused with a SpecError naming the file and the format.

:func:`load_external` turns the parts into one scene in the world frame of :mod:`scenes.frames` (Z up, the
chosen floor at z = 0): it rotates by the up axis (``"auto"``: both axes are tried, see
:func:`choose_up_axis`), finds the walkable floor, its levels and storeys (:mod:`scenes.walkable`), and
shifts the mesh so the chosen storey's main level is z = 0. ``ExternalScene.source_to_world`` is that
(4, 4) transform. Scans bring no lights of their own (trimesh reads none), so :func:`ceiling_lights` adds
point lights under the ceiling by the rule of procedural rooms.
"""

from __future__ import annotations

import errno
import json
import math
import os
import struct
from dataclasses import dataclass

import numpy as np
import trimesh

from .errors import SpecError
from .frames import UP_AXES, up_to_world
from .free_space import OccupancyGrid
from .layout import Light
from .lights import kelvin_to_rgb
from .walkable import (
    MAX_SCAN_TRIANGLES,
    MAX_STEP_M,
    ImplausibleFloor,
    Walkable,
    analyse_walkable,
    check_coordinates,
)

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")
UNDECODABLE = {"KHR_texture_basisu": "KTX2/Basis Universal textures",
               "KHR_draco_mesh_compression": "Draco-compressed meshes",
               "EXT_meshopt_compression": "meshopt-compressed meshes"}
LIGHT_AREA_M2 = 12.0  # one ceiling light per this much floor, as in procedural rooms
LIGHT_BELOW_CEILING_M = 0.3
LIGHT_KELVIN = 4000.0
AUTO_MARGIN = 0.10  # auto up axis: the format's own axis wins unless the other gives 10% more free space


@dataclass(frozen=True, eq=False)
class ExternalScene:
    """A scan ready for the simulator.

    mesh            : trimesh.Scene in the world frame (Z up, metres, chosen floor at z = 0).
    free            : robot free space (world xy); ``free.floor_z_m`` holds the floor height per free cell
                      in the world frame (0 on the main level, e.g. +0.2 on raised aisles).
    walkable        : the floor analysis, heights in the source's up-rotated frame (before the shift).
    source_to_world : (4, 4) float64, source mesh coordinates -> world.
    up_axis         : the up axis used ("y" or "z").
    sources         : the mesh files read, in order.
    lights          : default ceiling lights (world frame); empty when the intensity is 0.
    tried           : (axis, outcome) for every up axis tried: the free area or why it failed.
    """

    mesh: trimesh.Scene
    free: OccupancyGrid
    walkable: Walkable
    source_to_world: np.ndarray
    up_axis: str
    sources: tuple[str, ...]
    lights: tuple[Light, ...]
    tried: tuple[tuple[str, str], ...]

    @property
    def floor_z_m(self) -> float:
        """Height of the chosen floor in the source's up-rotated frame."""
        return self.walkable.floor_z_m

    def describe(self, sources: tuple[str, ...] | None = None, n_objects: int | None = None) -> dict:
        """JSON-ready summary for scene.json (heights in the world frame, metres); ``sources`` replaces the
        file paths (datasets record them relative to the spec)."""
        w = self.walkable

        def z(v: float) -> float:  # world height, no negative zero
            return round(v - w.floor_z_m, 4) + 0.0

        out = {
            "kind": "external",
            "sources": list(self.sources if sources is None else sources),
            "up_axis": self.up_axis,
            "source_to_world": [[round(float(v), 9) for v in row] for row in self.source_to_world],
            "storey": w.storey,
            "storeys": [{"z_m": z(s.z_m), "area_m2": round(s.area_m2, 3), "free_m2": round(s.free_m2, 3)}
                        for s in w.storeys],
            "levels": [{"z_m": z(lv.z_m), "area_m2": lv.area_m2} for lv in w.levels],
            "dropped": [{"what": d.what, "z_m": z(d.z_m), "area_m2": round(d.area_m2, 3), "count": d.count}
                        for d in w.dropped],
            "floor_z_m": "free_space.npz array floor_z_m: (H, W) float32, world z of the floor under each free cell",
            "open_fraction": round(w.open_fraction, 4),
            "lights": [{"position_m": list(lt.position_m), "color": list(lt.color), "intensity": lt.intensity}
                       for lt in self.lights],
        }
        if n_objects is not None:
            out["separable_objects"] = n_objects
        return out


def scan_json(ext: ExternalScene, sources: tuple[str, ...] | None = None, n_objects: int | None = None) -> str:
    """scene.json text of a scan, :meth:`ExternalScene.describe` as canonical JSON (sorted keys, no
    whitespace, no NaN: the records' format, so readers can spot ``"kind":"external"``)."""
    return json.dumps(ext.describe(sources, n_objects), sort_keys=True, separators=(",", ":"), allow_nan=False,
                      ensure_ascii=True)


# --- reading -----------------------------------------------------------------------------------------


def mesh_files(sources: str | os.PathLike | list | tuple) -> tuple[str, ...]:
    """The mesh files of one scene: each source is a file or a folder (every mesh file below it, sorted).
    SpecError for a missing path, an unsupported suffix, a folder without mesh files or an empty file."""
    items = [sources] if isinstance(sources, (str, os.PathLike)) else list(sources)
    if not items:
        raise SpecError("mesh: no files given")
    out: list[str] = []
    for item in items:
        p = os.fspath(item)
        if os.path.isdir(p):
            found = sorted(os.path.join(root, f) for root, dirs, files in os.walk(p)
                           for f in files if f.lower().endswith(MESH_SUFFIXES) and not f.startswith("."))
            if not found:
                raise SpecError(f"mesh: folder {p!r} holds no mesh files ({', '.join(MESH_SUFFIXES)})")
            out += found
        elif os.path.isfile(p):
            if not p.lower().endswith(MESH_SUFFIXES):
                raise SpecError(f"mesh: {p!r} has an unsupported suffix; allowed: {', '.join(MESH_SUFFIXES)}")
            out.append(p)
        else:
            try:
                os.stat(p)
                why = "no such file or folder"
            except OSError as e:  # ELOOP (a symbolic-link loop), EACCES: say so, not "no such file"
                why = "no such file or folder" if e.errno == errno.ENOENT else (e.strerror or "cannot open").lower()
            raise SpecError(f"mesh: {why} {p!r}")
    for p in out:
        if os.path.getsize(p) == 0:
            raise SpecError(f"mesh: {p!r} is empty (0 bytes; hint: an export or copy that did not finish?)")
    return tuple(out)


def _gltf_json(path: str) -> dict | None:
    """The glTF JSON of a .glb/.gltf file, or None if it cannot be parsed (trimesh will then complain)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
        if path.lower().endswith(".glb"):
            if len(data) < 20 or data[:4] != b"glTF":
                return None
            n = struct.unpack_from("<I", data, 12)[0]
            return json.loads(data[20 : 20 + n])
        return json.loads(data)
    except (OSError, ValueError, struct.error):
        return None


def check_decodable(path: str) -> None:
    """SpecError when a glTF file needs an extension this environment cannot decode."""
    if not path.lower().endswith((".glb", ".gltf")):
        return
    doc = _gltf_json(path)
    if not isinstance(doc, dict):
        return
    used = set(doc.get("extensionsUsed", [])) | set(doc.get("extensionsRequired", []))
    images = [im for im in doc.get("images", []) if isinstance(im, dict)]
    if any(im.get("mimeType") == "image/ktx2" or str(im.get("uri", "")).lower().endswith((".ktx2", ".basis"))
           for im in images):
        used.add("KHR_texture_basisu")
    for ext, what in UNDECODABLE.items():
        if ext in used:
            raise SpecError(f"mesh: {path!r} uses {what} ({ext}), which this environment cannot decode; "
                            "convert them first (e.g. gltf-transform to PNG textures / uncompressed meshes)")


def _read_one(path: str) -> trimesh.Scene:
    check_decodable(path)
    try:
        loaded = trimesh.load(path, force="scene", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise SpecError(f"mesh: cannot read {path!r} ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(loaded, trimesh.Scene):
        raise SpecError(f"mesh: cannot read {path!r} as a scene")
    return loaded


def read_parts(sources) -> tuple[trimesh.Scene, tuple[str, ...]]:
    """(one Scene holding every triangle mesh of the sources in their own coordinates, the files read).
    Node names are ``<part>/<node>`` with the part's file name, so parts never clash."""
    files = mesh_files(sources)
    scene = trimesh.Scene()
    corners = []
    triangles = 0
    for k, path in enumerate(files):
        part = _read_one(path)
        tag = os.path.basename(path) if len(files) == 1 else f"{k:03d}_{os.path.basename(path)}"
        for node in sorted(part.graph.nodes_geometry):
            transform, name = part.graph[node]
            g = part.geometry[name]
            if isinstance(g, trimesh.Trimesh) and len(g.faces):
                triangles += len(g.faces)
                if triangles > MAX_SCAN_TRIANGLES:  # before any per-triangle array is built from them
                    raise SpecError(f"mesh: {path!r}: the scan holds more than {MAX_SCAN_TRIANGLES:,} triangles "
                                    f"({triangles:,} so far, about 1 KiB of memory each); decimate it (trimesh, "
                                    "Blender, MeshLab) to fewer triangles")
                transform = np.asarray(transform, dtype=np.float64)
                v = np.asarray(g.vertices, dtype=np.float64)
                # finite vertices and a bounded extent before anything sizes a grid by them (walkable.py)
                check_coordinates(v, repr(path))
                if not np.isfinite(transform).all():
                    raise SpecError(f"mesh: {path!r}: node {node!r} has a NaN or infinite transform")
                box = np.array([[x, y, z] for x in g.bounds[:, 0] for y in g.bounds[:, 1] for z in g.bounds[:, 2]])
                corners.append(box @ transform[:3, :3].T + transform[:3, 3])
                check_coordinates(corners[-1], f"{path!r} (node {node!r}, placed by its transform)")
                scene.add_geometry(g, node_name=f"{tag}/{node}", geom_name=f"{tag}/{name}", transform=transform)
    if not scene.geometry:
        raise SpecError(f"mesh: {', '.join(map(repr, files))} {'has' if len(files) == 1 else 'have'} no triangles "
                        "(only points, lines or empty meshes; a scan needs its surfaces as triangles)")
    if len(files) > 1:
        check_coordinates(np.concatenate(corners), f"{files[0]!r} (+{len(files) - 1} parts)")
    return scene, files


def world_triangles(scene: trimesh.Scene) -> np.ndarray:
    """(F, 3, 3) float64: every triangle of the scene in world coordinates, nodes in sorted order."""
    tris = []
    for node in sorted(scene.graph.nodes_geometry):
        transform, name = scene.graph[node]
        g = scene.geometry[name]
        if isinstance(g, trimesh.Trimesh) and len(g.faces):
            v = np.asarray(g.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
            tris.append(v[np.asarray(g.faces)])
    return np.concatenate(tris) if tris else np.zeros((0, 3, 3))


def _transformed(scene: trimesh.Scene, m: np.ndarray) -> trimesh.Scene:
    """A scene sharing the geometry, with every node transform premultiplied by ``m``."""
    out = trimesh.Scene()
    for node in sorted(scene.graph.nodes_geometry):
        transform, name = scene.graph[node]
        out.add_geometry(scene.geometry[name], node_name=node, geom_name=name,
                         transform=m @ np.asarray(transform, dtype=np.float64))
    return out


def format_axis(files: tuple[str, ...]) -> str:
    """The up axis the first file's format declares or usually has: glTF is Y up, others Z up."""
    return "y" if files[0].lower().endswith((".glb", ".gltf")) else "z"


def choose_up_axis(tris_source: np.ndarray, up_axis: str, files: tuple[str, ...], analyse) -> tuple[str, Walkable,
                                                                                                 tuple]:
    """(axis, walkable analysis, tried) for ``up_axis`` "y", "z" or "auto".

    "auto" analyses the scan with both axes; an axis whose analysis is implausible is out; of two plausible
    ones, the format's own axis (:func:`format_axis`) is kept unless the other gives over 10% more robot free
    space. ``analyse(tris) -> Walkable`` raises ImplausibleFloor for an implausible result.
    """
    if up_axis not in (*UP_AXES, "auto"):
        raise SpecError(f"up_axis: expected 'auto', 'y' or 'z', got {up_axis!r}")
    prior = format_axis(files)
    axes = [up_axis] if up_axis != "auto" else [prior] + [a for a in UP_AXES if a != prior]
    results: dict[str, Walkable] = {}
    tried: list[tuple[str, str]] = []
    errors: dict[str, str] = {}
    for axis in axes:
        r = up_to_world(axis)[:3, :3]
        try:
            w = analyse(tris_source @ r.T)
        except ImplausibleFloor as e:
            errors[axis] = str(e)
            tried.append((axis, str(e)))
            continue
        results[axis] = w
        tried.append((axis, f"{w.storeys[w.storey].free_m2:.1f} m^2 free"))
    if not results:
        if up_axis != "auto":
            other = [a for a in UP_AXES if a != up_axis][0]
            raise ImplausibleFloor(f"{errors[up_axis]} (read with up axis {up_axis})", axes=(other, "auto"))
        raise ImplausibleFloor("; ".join(f"as {a.upper()}-up: {errors[a]}" for a in axes)
                               + " (hint: both up axes were tried; is this an interior scan?)")
    best = prior if prior in results else next(iter(results))
    for axis, w in results.items():
        if w.storeys[w.storey].free_m2 > (1 + AUTO_MARGIN) * results[best].storeys[results[best].storey].free_m2:
            best = axis
    return best, results[best], tuple(tried)


def ceiling_lights(walkable: Walkable, intensity: float, camera_height_m: float = 1.0) -> tuple[Light, ...]:
    """Default lights for a scan, in the analysis frame: one per ~12 m^2 of free space on a regular grid
    over it, 0.3 m below the local ceiling (or 2.6 m above the floor where none is found), intensity scaled
    with the ceiling height squared as in procedural rooms (:mod:`scenes.lights`). Empty for intensity 0."""
    free = walkable.free
    if intensity <= 0 or not free.free.any():
        return ()
    xy = free.free_xy()
    step = math.sqrt(LIGHT_AREA_M2)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    nx, ny = max(1, round((hi[0] - lo[0]) / step)), max(1, round((hi[1] - lo[1]) / step))
    gx = lo[0] + (hi[0] - lo[0]) * (np.arange(nx) + 0.5) / nx
    gy = lo[1] + (hi[1] - lo[1]) * (np.arange(ny) + 0.5) / ny
    cells = np.argwhere(free.free)
    floor = free.floor_z_m[cells[:, 0], cells[:, 1]].astype(np.float64)
    ceil = walkable.ceiling_z_m[cells[:, 0], cells[:, 1]].astype(np.float64)
    color = kelvin_to_rgb(LIGHT_KELVIN)
    out = []
    for y in gy:
        for x in gx:
            d = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
            i = int(np.argmin(d))
            if d[i] > step / 2:
                continue  # no free space under this grid point
            near = d <= max(0.5, d[i] + 0.25)
            c = ceil[near]
            f = float(np.median(floor[near]))
            height = float(np.median(c[np.isfinite(c)]) - f) if np.isfinite(c).any() else 2.6 + LIGHT_BELOW_CEILING_M
            z = f + max(height - LIGHT_BELOW_CEILING_M, camera_height_m + 0.5)
            scale = intensity * (max(height, 1.5) / 2.6) ** 2
            out.append(Light((round(float(xy[i, 0]), 4), round(float(xy[i, 1]), 4), round(z, 4)), color,
                             round(scale, 4), -1))
    return tuple(out)


@dataclass(frozen=True, eq=False)
class ScanView:
    """A mesh ready to render, in the world frame datasets and the Simulator use.

    mesh            : trimesh.Scene in the world frame (Z up, metres).
    up_axis         : the up axis used ("y" or "z").
    lights          : default ceiling lights, world frame (empty when the mesh is not a plausible interior).
    source_to_world : (4, 4) float64, source mesh coordinates -> world.
    frame           : how the world frame was found: "floor" (:func:`load_external`'s rule: the chosen
                      storey's main level at z = 0), "scene.json" (a given ``source_to_world``) or "upright"
                      (no plausible floor: turned upright only, no shift).
    """

    mesh: trimesh.Scene
    up_axis: str
    lights: tuple[Light, ...]
    source_to_world: np.ndarray
    frame: str

    @property
    def floor_shift_m(self) -> float:
        """The vertical shift from the upright source to the world frame, metres (e.g. -15.15)."""
        return float(self.source_to_world[2, 3])


def read_scene(sources, up_axis: str = "auto", light_intensity: float = 4.0, camera_height_m: float = 1.0,
               robot_radius_m: float = 0.25, max_step_m: float = MAX_STEP_M, storey: int | None = None,
               frame: ScanFrame | None = None) -> ScanView:
    """Read the sources for rendering in the frame of datasets and the Simulator, so that a pose copied from
    one renders its view: with ``frame`` (a dataset's scene.json, :func:`read_scan_frame`) exactly that
    transform and those lights; otherwise :func:`load_external`'s world frame for the same arguments (the
    defaults are a dataset spec's), which turns the mesh upright and shifts the chosen floor to z = 0. Any
    mesh renders: one that is no plausible interior is only turned upright (``"auto"``: the format's axis,
    :func:`format_axis`)."""
    if frame is not None:
        scene, _ = read_parts(sources)
        return ScanView(_transformed(scene, frame.source_to_world), frame.up_axis, frame.lights,
                        frame.source_to_world.copy(), "scene.json")
    try:
        ext = load_external(sources, up_axis=up_axis, robot_radius_m=robot_radius_m, camera_height_m=camera_height_m,
                            max_step_m=max_step_m, storey=storey, light_intensity=light_intensity)
    except ImplausibleFloor:
        scene, files = read_parts(sources)
        axis = format_axis(files) if up_axis == "auto" else up_axis
        return ScanView(_transformed(scene, up_to_world(axis)), axis, (), up_to_world(axis), "upright")
    return ScanView(ext.mesh, ext.up_axis, ext.lights, ext.source_to_world, "floor")


@dataclass(frozen=True, eq=False)
class ScanFrame:
    """The world frame a dataset gave a scan, as its scene.json records it: source_to_world (4, 4) float64,
    up_axis, lights (world frame)."""

    source_to_world: np.ndarray
    up_axis: str
    lights: tuple[Light, ...]


def read_scan_frame(text: str, name: str = "scene.json") -> ScanFrame:
    """The :class:`ScanFrame` of a scan's scene.json text (what :func:`scan_json` wrote). SpecError naming
    ``name`` for anything else (a procedural scene's layout, a damaged file)."""
    try:
        doc = json.loads(text)
    except ValueError:
        raise SpecError(f"{name}: not JSON (expected a scan's scene.json)") from None
    if not isinstance(doc, dict) or doc.get("kind") != "external":
        raise SpecError(f"{name}: not a scan's scene.json (no \"kind\": \"external\"); a procedural scene's "
                        "scene.glb is already in the world frame: render it without --scene-json")
    try:
        m = np.array(doc["source_to_world"], dtype=np.float64)
        lights = tuple(Light(tuple(float(v) for v in lt["position_m"]), tuple(float(v) for v in lt["color"]),
                             float(lt["intensity"]), -1) for lt in doc.get("lights", []))
        axis = doc["up_axis"]
    except (KeyError, TypeError, ValueError):
        raise SpecError(f"{name}: source_to_world, up_axis or lights missing or malformed") from None
    if m.shape != (4, 4) or not np.isfinite(m).all() or axis not in UP_AXES:
        raise SpecError(f"{name}: source_to_world must be a finite 4 x 4 matrix and up_axis 'y' or 'z'")
    return ScanFrame(m, axis, lights)


def load_external(sources, up_axis: str = "auto", robot_radius_m: float = 0.25, resolution_m: float = 0.05,
                  camera_height_m: float = 1.0, max_step_m: float = MAX_STEP_M, storey: int | None = None,
                  light_intensity: float = 4.0) -> ExternalScene:
    """Load a scan (a file, a folder, or several) into the world frame with its free space (see the module
    docstring). SpecError (exit 2 on the CLI) for unreadable input or an implausible interior."""
    if not robot_radius_m > 0 or not resolution_m > 0:
        raise SpecError("robot_radius_m and resolution_m must be > 0")
    scene, files = read_parts(sources)
    name = files[0] if len(files) == 1 else f"{files[0]} (+{len(files) - 1} parts)"

    def analyse(tris: np.ndarray) -> Walkable:
        return analyse_walkable(tris, robot_radius_m, resolution_m, camera_height_m, max_step_m, storey, name)

    axis, walk, tried = choose_up_axis(world_triangles(scene), up_axis, files, analyse)
    shift = np.eye(4)
    shift[2, 3] = -walk.floor_z_m
    to_world = shift @ up_to_world(axis)
    g = walk.free
    free = OccupancyGrid(g.free, g.origin_xy_m, g.resolution_m, (g.floor_z_m - walk.floor_z_m).astype(np.float32))
    lights = tuple(Light((x, y, round(z - walk.floor_z_m, 4)), c, i, r)
                   for (x, y, z), c, i, r in ((lt.position_m, lt.color, lt.intensity, lt.room_id)
                                              for lt in ceiling_lights(walk, light_intensity, camera_height_m)))
    return ExternalScene(_transformed(scene, to_world), free, walk, to_world, axis, files, lights, tried)
