"""Headless renderer: a scene built once on the GPU (or llvmpipe), many poses rendered from it.

Poses follow :mod:`covpr_sim.records` (Z up, yaw CCW from +X). Internally pyrender's OpenGL camera looks
along its -Z axis with +Y up; :func:`_gl_camera_pose` is the only place that knows this.

Speed: the scene's geometries are merged into one pyrender primitive per distinct material (texture image
and colour factor), so a frame costs a handful of draw calls whatever the number of objects. With ``cells``
(procedural buildings) each frame draws only the triangles of the rooms visible through door openings
(:mod:`.culling`), through the primitives' index buffers: a CPU rasteriser pays for every triangle in view,
hidden or not, and pyrender pays for every extra draw call in Python, so culling works inside the primitives.

Lighting is baked into vertex colours when a scene is loaded (:mod:`.lighting`: ambient, a fixed fill
light and every point light of the surface's room, Lambertian, no shadows), and frames are drawn unlit
(``RenderFlags.FLAT``): per-fragment lighting cost about 4x the unlit rate on CPU rasterisers.
``light_scale`` / ``light_tint`` (appearance change at query time) become a per-frame colour factor, and
moving bodies (robots, people) take the point light of where they stand as a per-frame factor too.

Variants: :meth:`Renderer.add_variant` adds another version of the static scene (for example with
furniture moved, for appearance change at query time) to the same GL context; ``render(variant=...)``
shows one of them.

Occluders: person-sized bodies (:class:`PersonBody`) placed with ``render(occluders=...)``.

Robot bodies: a base cylinder, a mast and a head per robot (:class:`RobotBody`), drawn for the poses passed
to :meth:`Renderer.render` so that robots see each other. Pass the *other* robots only: a camera inside its
own body would see the inside of its head.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..geometry import rotation_world_from_body
from ..records import CameraIntrinsics, Pose
from .backend import ensure_platform
from .culling import Cells, triangle_cells, visible_cells
from .lighting import Lighting, PointLight, frame_gain, point_lights, to_display

__all__ = ["PointLight", "point_lights", "Renderer", "RenderResult", "RobotBody", "PersonBody"]

ensure_platform()

import pyrender  # noqa: E402  (must follow ensure_platform)
import trimesh  # noqa: E402
from OpenGL.GL import GL_ELEMENT_ARRAY_BUFFER, glBindBuffer, glBindVertexArray, glBufferSubData  # noqa: E402

ROBOT_INSTANCE_BASE = 1 << 16
_PARKED = np.diag([1.0, 1.0, 1.0, 1.0])
_PARKED[2, 3] = -1.0e4  # initial pose of dynamic nodes; unused ones are also hidden (is_visible)


@dataclass(frozen=True)
class RobotBody:
    """The body drawn for other robots: all sizes in metres, colour RGB in [0, 1]."""

    radius_m: float = 0.22
    base_height_m: float = 0.3
    mast_radius_m: float = 0.035
    head_size_m: float = 0.14
    color: tuple[float, float, float] = (0.95, 0.45, 0.08)

    def mesh(self, camera_height_m: float) -> trimesh.Trimesh:
        """Body mesh in the robot frame (origin on the floor under the camera, x forward)."""
        base = trimesh.creation.cylinder(radius=self.radius_m, height=self.base_height_m, sections=24)
        base.apply_translation([0, 0, self.base_height_m / 2])
        mast_h = max(camera_height_m - self.base_height_m, 0.05)
        mast = trimesh.creation.cylinder(radius=self.mast_radius_m, height=mast_h, sections=12)
        mast.apply_translation([-0.08, 0, self.base_height_m + mast_h / 2])
        head = trimesh.creation.box([self.head_size_m] * 3)
        # the head sits behind and above the camera so it never enters its own view frustum
        head.apply_translation([-0.08 - self.head_size_m / 2, 0, camera_height_m + self.head_size_m / 4])
        body = trimesh.util.concatenate([base, mast, head])
        body.visual.face_colors = [int(255 * c) for c in self.color] + [255]
        return body


@dataclass(frozen=True)
class PersonBody:
    """A person-sized dynamic occluder: body cylinder and head, metres. Colours cycle over slots."""

    radius_m: float = 0.22
    height_m: float = 1.7
    colors: tuple[tuple[float, float, float], ...] = ((0.2, 0.25, 0.55), (0.55, 0.15, 0.15), (0.2, 0.45, 0.25),
                                                      (0.35, 0.3, 0.3))

    def mesh(self, slot: int) -> trimesh.Trimesh:
        """Mesh standing on the floor at the origin."""
        torso_h = self.height_m * 0.85
        torso = trimesh.creation.cylinder(radius=self.radius_m, height=torso_h, sections=16)
        torso.apply_translation([0, 0, torso_h / 2])
        torso.visual.face_colors = [int(255 * c) for c in self.colors[slot % len(self.colors)]] + [255]
        head = trimesh.creation.icosphere(subdivisions=1, radius=self.height_m * 0.075)
        head.apply_translation([0, 0, torso_h + self.height_m * 0.075])
        head.visual.face_colors = [224, 180, 150, 255]
        return trimesh.util.concatenate([torso, head])


def body_sample_points(mesh: trimesh.Trimesh) -> np.ndarray:
    """(P, 3) points on a body's surface (vertices and face centres) in its own frame, for visibility tests."""
    return np.concatenate([mesh.vertices, mesh.triangles_center]).astype(np.float64)


@dataclass(frozen=True)
class RenderResult:
    """rgb: (H, W, 3) uint8. depth_m: (H, W) float32 metres along the optical axis, 0 = no hit.
    instance_id: (H, W) int32, 0 = background, 1..M scene nodes (``Renderer.instance_names``),
    ``ROBOT_INSTANCE_BASE + k`` the k-th robot passed to render()."""

    rgb: np.ndarray
    depth_m: np.ndarray | None = None
    instance_id: np.ndarray | None = None


class OrderedScene(pyrender.Scene):
    """A pyrender Scene that draws meshes and binds lights in insertion order.

    pyrender keeps nodes in sets, so draw order and light slots follow object ids and change from run to
    run; the shader then sums the lights in another order and a few pixels differ by one level. Datasets
    must be byte-identical, so iteration here is made deterministic.
    """

    def __init__(self, *args, **kwargs) -> None:
        self._order: dict = {}
        super().__init__(*args, **kwargs)

    def add_node(self, node, parent_node=None):
        super().add_node(node, parent_node=parent_node)
        self._order.setdefault(node, len(self._order))

    def _ordered(self, nodes) -> list:
        return sorted(nodes, key=lambda n: self._order.get(n, len(self._order)))

    @property
    def mesh_nodes(self):
        return self._ordered(super().mesh_nodes)

    @property
    def light_nodes(self):
        return self._ordered(super().light_nodes)


def _gl_camera_pose(pose: Pose) -> np.ndarray:
    """(4, 4) world-from-camera in OpenGL's convention: camera -Z = forward, +X = right, +Y = up."""
    r = rotation_world_from_body(pose.yaw_rad, pose.pitch_rad)  # columns forward, left, up
    m = np.eye(4)
    m[:3, 0] = -r[:, 1]  # right
    m[:3, 1] = r[:, 2]  # up
    m[:3, 2] = -r[:, 0]  # backward
    m[:3, 3] = pose.position
    return m


def floor_pose(x_m: float, y_m: float, yaw_rad: float, floor_z_m: float = 0.0) -> np.ndarray:
    """(4, 4) world-from-body for an upright body standing on the floor at (x, y) (at height ``floor_z_m``:
    scans with levels), rotated by yaw."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = (x_m, y_m)
    m[2, 3] = floor_z_m
    return m


def body_pose(pose: Pose, camera_height_m: float) -> np.ndarray:
    """(4, 4) world-from-robot for a camera pose: the body stands on the floor ``camera_height_m`` below the
    camera (the local floor of a scan with levels; z = 0 on procedural floors)."""
    return floor_pose(pose.x_m, pose.y_m, pose.yaw_rad, pose.z_m - camera_height_m)


def occluder_pose(occluder: Sequence[float]) -> np.ndarray:
    """(4, 4) world-from-body of an occluder (x_m, y_m, yaw_rad) on the floor at z = 0, or (x_m, y_m, yaw_rad,
    floor_z_m) on a scan's local floor."""
    return floor_pose(*occluder)


def scene_items(scene: trimesh.Scene | trimesh.Trimesh) -> list[tuple[str, trimesh.Trimesh, np.ndarray]]:
    """(node name, mesh, (4, 4) world-from-mesh) for every triangle mesh, in sorted node order.

    Meshes are not copied: a texture atlas shared by many geometries stays one image object.
    """
    if isinstance(scene, trimesh.Trimesh):
        return [("mesh", scene, np.eye(4))]
    items = []
    for node in sorted(scene.graph.nodes_geometry):
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
            items.append((node, geom, np.asarray(transform, dtype=np.float64)))
    return items


def _texture_of(material):
    """The material's base-colour image (PIL image or array), or None."""
    img = getattr(material, "baseColorTexture", None)
    return getattr(material, "image", None) if img is None else img


def _image_of(material) -> np.ndarray | None:
    img = _texture_of(material)
    if img is None:
        return None
    arr = np.asarray(img.convert("RGBA") if hasattr(img, "convert") else img)
    return arr if arr.ndim == 3 else None


def _color_factor(material) -> tuple[float, ...]:
    f = getattr(material, "baseColorFactor", None)
    if f is None:
        f = getattr(material, "diffuse", None)
    if f is None:
        return (1.0, 1.0, 1.0, 1.0)
    f = np.asarray(f, dtype=np.float64).ravel()
    if f.max() > 1.0:
        f = f / 255.0
    return tuple(np.r_[f, [1.0] * (4 - len(f))][:4].round(6))


def _flat_arrays(mesh: trimesh.Trimesh, transform: np.ndarray) -> dict[str, np.ndarray]:
    """Non-indexed triangle soup in world coordinates with face normals (flat shading, crisp box edges)."""
    faces = mesh.faces
    lin, t = transform[:3, :3], transform[:3, 3]
    normals = mesh.face_normals @ np.linalg.inv(lin)  # inverse-transpose, applied to row vectors
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    out = {
        "positions": (mesh.vertices @ lin.T + t)[faces].reshape(-1, 3).astype(np.float32),
        "normals": np.repeat(normals, 3, axis=0).astype(np.float32),
    }
    vis = mesh.visual
    if vis.kind == "texture" and getattr(vis, "uv", None) is not None and len(vis.uv) == len(mesh.vertices):
        out["texcoord_0"] = vis.uv[faces].reshape(-1, 2).astype(np.float32)
    elif vis.kind == "face":
        out["color_0"] = np.repeat(vis.face_colors, 3, axis=0).astype(np.float32) / 255.0
    elif vis.kind == "vertex":
        out["color_0"] = vis.vertex_colors[faces].reshape(-1, 4).astype(np.float32) / 255.0
    return out


def _material_key(mesh: trimesh.Trimesh, cache: dict[int, str]) -> tuple:
    """Meshes with equal keys share one primitive. Textures are keyed by content, hashed once per image
    object (a texture atlas shared by many materials is hashed once)."""
    vis = mesh.visual
    if vis.kind == "texture" and getattr(vis, "uv", None) is not None and len(vis.uv) == len(mesh.vertices):
        mat = vis.material
        tex = _texture_of(mat)
        if tex is not None:
            if id(tex) not in cache:
                img = _image_of(mat)
                cache[id(tex)] = "" if img is None else hashlib.sha1(img.tobytes()).hexdigest()
            if cache[id(tex)]:
                return ("tex", cache[id(tex)], _color_factor(mat))
        return ("factor", _color_factor(mat))
    if vis.kind in ("face", "vertex"):
        return ("color",)
    return ("factor", _color_factor(getattr(vis, "material", None)))


def merge_by_material(
    items: Sequence[tuple[str, trimesh.Trimesh, np.ndarray]], double_sided: bool = False,
    lighting: Lighting | None = None, point_lights: bool = True,
    textures: dict[str, pyrender.Texture] | None = None,
) -> list[pyrender.Primitive]:
    """One pyrender primitive per distinct material, in a deterministic order.

    lighting: bake it into vertex colours for unlit drawing (normals dropped; material factors and vertex
    colours raised to 1/2.2, see :mod:`.lighting`); None = plain textured triangles with normals.
    point_lights: with ``lighting``, include the point lights (False for moving bodies).
    textures: image hash -> texture, shared across calls (a scene's variants then upload their common
    texture atlas once)."""
    groups: dict[tuple, list[dict[str, np.ndarray]]] = {}
    materials: dict[tuple, object] = {}
    cache: dict[int, str] = {}
    for _, mesh, transform in items:
        key = _material_key(mesh, cache)
        groups.setdefault(key, []).append(_flat_arrays(mesh, transform))
        materials.setdefault(key, getattr(mesh.visual, "material", None))
    prims = []
    for key in sorted(groups, key=repr):
        arrays = groups[key]
        fields = set.intersection(*(set(a) for a in arrays))
        merged = {f: np.concatenate([a[f] for a in arrays]) for f in fields}
        tex = None
        if key[0] == "tex":
            tex = None if textures is None else textures.get(key[1])
            if tex is None:
                tex = pyrender.Texture(source=_image_of(materials[key]), source_channels="RGBA",
                                       sampler=pyrender.Sampler())
                if textures is not None:
                    textures[key[1]] = tex
        factor = key[-1] if key[0] in ("tex", "factor") else (1.0, 1.0, 1.0, 1.0)
        if lighting is not None:
            gain = to_display(lighting.irradiance(merged["positions"], merged.pop("normals"), point_lights))
            if "color_0" in merged:
                c = merged["color_0"]
                gain = to_display(c[:, :3]) * gain
                merged["color_0"] = np.concatenate([gain, c[:, 3:]], axis=1)
            else:
                merged["color_0"] = np.concatenate([gain, np.ones((len(gain), 1), np.float32)], axis=1)
            factor = tuple(np.r_[to_display(np.asarray(factor[:3])), factor[3]].round(6))
        mat = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=factor, baseColorTexture=tex, metallicFactor=0.0, roughnessFactor=0.9,
            doubleSided=double_sided,
        )
        prims.append(pyrender.Primitive(material=mat, mode=pyrender.constants.GLTF.TRIANGLES, **merged))
    return prims


class Renderer:
    """Render RGB, depth and instance ids of one scene from many poses (one GL context each; several may
    be open in one thread, and closing one leaves the others working).

    scene      : a trimesh.Scene (node names become instance names) or a single Trimesh, world frame.
    intrinsics : the pinhole camera.
    lights     : scene point lights, baked into the static scene (:mod:`.lighting`).
    ambient, fill_intensity : the ambient term and the fixed fill light of the baking.
    robot_body : body drawn for the robot poses passed to :meth:`render`; ``None`` draws no bodies.
    max_occluders : person-sized occluder slots (``render(occluders=...)``); 0 = none.
    camera_height_m : height of the camera above the floor on a robot (sets the mast length; a body stands
                 this far below its camera pose, on the local floor).
    double_sided : draw back faces too (for external scans whose walls are single-sided).
    cells      : rooms and door openings for portal culling (:mod:`.culling`; procedural buildings:
                 ``cells_from_layout(layout)``); None draws every triangle. Pixels are the same either way.
    """

    def __init__(
        self,
        scene: trimesh.Scene | trimesh.Trimesh,
        intrinsics: CameraIntrinsics,
        *,
        lights: Sequence[PointLight] = (),
        ambient: float = 0.45,
        fill_intensity: float = 1.6,
        robot_body: RobotBody | None = RobotBody(),
        camera_height_m: float = 1.0,
        max_robots: int = 8,
        person_body: PersonBody = PersonBody(),
        max_occluders: int = 0,
        double_sided: bool = False,
        znear: float = 0.05,
        zfar: float = 200.0,
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
        cells: Cells | None = None,
    ) -> None:
        self.intrinsics = intrinsics
        self.camera_height_m = float(camera_height_m)
        self.cells = cells
        self._culled: dict[str, list[_CulledPrimitive]] = {}  # variant -> its static primitives, when culling
        self._items = scene_items(scene)
        if not self._items:
            raise ValueError("scene: no triangle geometry to render")
        self.instance_names = tuple(item[0] for item in self._items)
        self.lighting = Lighting(lights, ambient, fill_intensity, double_sided)
        self._double_sided = double_sided
        self._flags = pyrender.RenderFlags.SKIP_CULL_FACES if double_sided else pyrender.RenderFlags.NONE
        self._tinted: list[tuple[object, np.ndarray]] = []  # (static material, its baked factor)
        self._textures: dict[str, pyrender.Texture] = {}  # shared by the variants

        self._scene = OrderedScene(bg_color=(*background, 1.0))
        self._variants = {"default": self._scene.add(pyrender.Mesh(self._static_prims(self._items, "default")))}
        self._variant = "default"
        yfov = math.radians(intrinsics.vfov_deg)
        camera = pyrender.PerspectiveCamera(
            yfov=yfov, aspectRatio=intrinsics.width / intrinsics.height, znear=znear, zfar=zfar
        )
        self._camera = self._scene.add(camera, pose=np.eye(4))
        self._robot_nodes = []
        self.robot_mesh: trimesh.Trimesh | None = None
        if robot_body is not None:
            self.robot_mesh = robot_body.mesh(camera_height_m)
            for _ in range(max_robots):  # a primitive binds to one mesh: build one per robot
                self._robot_nodes.append(self._scene.add(self._body(self.robot_mesh), pose=_PARKED.copy()))
        self._occluder_nodes = [self._scene.add(self._body(person_body.mesh(k)), pose=_PARKED.copy())
                                for k in range(max_occluders)]
        self._id_scene = None
        self._gl = pyrender.OffscreenRenderer(intrinsics.width, intrinsics.height)
        Renderer._open += 1
        self._visible: np.ndarray | None = None  # this frame's visible cells (None = all)
        if cells is not None:
            draw_list = self._gl._renderer._sorted_mesh_nodes

            def cull_then_draw(scene):  # called by pyrender inside render(), with the GL context current
                if scene is self._scene:
                    for cp in self._culled.get(self._variant, ()):
                        cp.show(self._visible)
                return draw_list(scene)

            self._gl._renderer._sorted_mesh_nodes = cull_then_draw

    def _static_prims(self, items, variant: str) -> list[pyrender.Primitive]:
        prims = merge_by_material(items, self._double_sided, self.lighting, textures=self._textures)
        if self.cells is not None:
            culled = [_CulledPrimitive(p, self.cells) for p in prims]
            self._culled[variant] = culled
            prims = [cp.primitive for cp in culled]
        self._tinted += [(p.material, np.array(p.material.baseColorFactor, np.float64)) for p in prims]
        return prims

    def _body(self, mesh: trimesh.Trimesh) -> pyrender.Mesh:
        """A moving body: shaded by ambient + fill in its own frame; point light is a per-frame factor."""
        return pyrender.Mesh(merge_by_material([("body", mesh, np.eye(4))], lighting=self.lighting,
                                               point_lights=False))

    def add_variant(self, name: str, scene: trimesh.Scene | trimesh.Trimesh) -> None:
        """Add another version of the static scene (same frame), shown by ``render(variant=name)``."""
        if name in self._variants:
            raise ValueError(f"variant {name!r} exists already")
        node = self._scene.add(pyrender.Mesh(self._static_prims(scene_items(scene), name)))
        node.mesh.is_visible = False
        self._variants[name] = node

    def _show_variant(self, name: str) -> None:
        if name == self._variant:
            return
        if name not in self._variants:
            raise ValueError(f"variant: unknown {name!r}; have {', '.join(self._variants)}")
        self._variants[self._variant].mesh.is_visible = False
        self._variants[name].mesh.is_visible = True
        self._variant = name

    # -- lighting ----------------------------------------------------------------------------------------
    def _set_gain(self, scale: float, tint, robots: Sequence[Pose], occluders) -> None:
        """Per-frame colour factors: appearance change on everything, local point light on moving bodies."""
        g = np.r_[frame_gain(scale, tint), 1.0]
        for mat, base in self._tinted:
            mat.baseColorFactor = base * g
        h = self.camera_height_m
        bodies = [(self._robot_nodes[k], (p.x_m, p.y_m, (p.z_m - h) + 1.0)) for k, p in enumerate(robots)]
        bodies += [(self._occluder_nodes[k], (o[0], o[1], (o[3] if len(o) > 3 else 0.0) + 1.0))
                   for k, o in enumerate(occluders)]
        for node, xyz in bodies:
            f = np.r_[g[:3] * self.lighting.body_gain(xyz), 1.0]
            for prim in node.mesh.primitives:
                prim.material.baseColorFactor = f

    def _place_dynamic(self, robots: Sequence[Pose], occluders: Sequence[tuple[float, float, float]]) -> None:
        if robots and not self._robot_nodes:
            raise ValueError("robots: this renderer was built with robot_body=None")
        if len(robots) > len(self._robot_nodes):
            raise ValueError(f"robots: at most {len(self._robot_nodes)} bodies can be drawn, got {len(robots)}")
        if len(occluders) > len(self._occluder_nodes):
            raise ValueError(f"occluders: at most {len(self._occluder_nodes)} (max_occluders), got {len(occluders)}")
        # unused slots are hidden, not just moved away: pyrender would still draw (and light) them
        for k, node in enumerate(self._robot_nodes):
            node.mesh.is_visible = k < len(robots)
            if k < len(robots):
                self._scene.set_pose(node, body_pose(robots[k], self.camera_height_m))
        for k, node in enumerate(self._occluder_nodes):
            node.mesh.is_visible = k < len(occluders)
            if k < len(occluders):
                self._scene.set_pose(node, occluder_pose(occluders[k]))

    # -- rendering ---------------------------------------------------------------------------------------
    def render(
        self,
        pose: Pose,
        *,
        depth: bool = True,
        ids: bool = False,
        robots: Sequence[Pose] = (),
        occluders: Sequence[tuple[float, float, float]] = (),
        light_scale: float = 1.0,
        light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0),
        variant: str = "default",
    ) -> RenderResult:
        """Render one view.

        robots    : camera poses of the other robots whose bodies are drawn.
        occluders : (x_m, y_m, yaw_rad) of person-sized occluders standing on the floor at z = 0, or
                    (x_m, y_m, yaw_rad, floor_z_m) on a scan's local floor.
        light_scale, light_tint : multiply every light (appearance change).
        variant   : which version of the static scene to show (:meth:`add_variant`).
        """
        self._scene.set_pose(self._camera, _gl_camera_pose(pose))
        self._place_dynamic(robots, occluders)
        self._set_gain(light_scale, light_tint, robots, occluders)
        self._show_variant(variant)
        self._cull_for(pose)
        color, z = self._gl.render(self._scene, flags=self._flags | pyrender.RenderFlags.FLAT)
        rgb = np.ascontiguousarray(color[..., :3])
        inst = self._render_ids(pose, robots) if ids else None
        return RenderResult(rgb=rgb, depth_m=z.astype(np.float32, copy=False) if depth else None, instance_id=inst)

    def render_depth(
        self, pose: Pose, robots: Sequence[Pose] = (), occluders: Sequence[tuple[float, float, float]] = (),
        variant: str = "default",
    ) -> np.ndarray:
        """Depth only (faster): (H, W) float32 metres along the optical axis, 0 = no hit."""
        self._scene.set_pose(self._camera, _gl_camera_pose(pose))
        self._place_dynamic(robots, occluders)
        self._show_variant(variant)
        self._cull_for(pose)
        z = self._gl.render(self._scene, flags=self._flags | pyrender.RenderFlags.DEPTH_ONLY)
        return z.astype(np.float32, copy=False)

    def _cull_for(self, pose: Pose) -> None:
        if self.cells is not None:
            self._visible = visible_cells(self.cells, pose, self.intrinsics, self._camera.camera.znear)

    def _render_ids(self, pose: Pose, robots: Sequence[Pose]) -> np.ndarray:
        """Instance ids by a segmentation pass over an un-merged copy of the scene (built on first use)."""
        if self._id_scene is None:
            s = OrderedScene(bg_color=(0, 0, 0, 1))
            seg: dict = {}
            for i, item in enumerate(self._items, start=1):
                seg[s.add(pyrender.Mesh(merge_by_material([item], self._double_sided)))] = _id_color(i)
            robot_nodes = []
            if self.robot_mesh is not None:
                for k in range(len(self._robot_nodes)):
                    prims = merge_by_material([("robot", self.robot_mesh, np.eye(4))])
                    node = s.add(pyrender.Mesh(prims), pose=_PARKED.copy())
                    seg[node] = _id_color(ROBOT_INSTANCE_BASE + k)
                    robot_nodes.append(node)
            cam = s.add(self._camera.camera, pose=np.eye(4))
            self._id_scene = (s, seg, cam, robot_nodes)
        s, seg, cam, robot_nodes = self._id_scene
        s.set_pose(cam, _gl_camera_pose(pose))
        for k, node in enumerate(robot_nodes):
            node.mesh.is_visible = k < len(robots)
            if k < len(robots):
                s.set_pose(node, body_pose(robots[k], self.camera_height_m))
        color, _ = self._gl.render(s, flags=self._flags | pyrender.RenderFlags.SEG, seg_node_map=seg)
        c = color[..., :3].astype(np.int32)
        return (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]

    def close(self) -> None:
        if self._gl is not None:
            Renderer._open -= 1
            if Renderer._open > 0:
                _delete_keeping_display(self._gl)
            else:
                self._gl.delete()
            self._gl = None

    _open = 0  # renderers with a live GL context in this process (they share one EGL display)

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _CulledPrimitive:
    """A static primitive drawn through an index buffer that holds, each frame, only the triangles of the
    visible cells, in their original order (so depth ties resolve as when drawing everything)."""

    def __init__(self, prim: pyrender.Primitive, cells: Cells) -> None:
        kw = {"positions": prim.positions, "color_0": prim.color_0, "texcoord_0": prim.texcoord_0,
              "normals": prim.normals, "material": prim.material}
        n = len(prim.positions) // 3
        self.triangles = np.arange(3 * n, dtype=np.uint32).reshape(n, 3)
        self.primitive = pyrender.Primitive(**{k: v for k, v in kw.items() if v is not None},
                                            indices=self.triangles, mode=pyrender.constants.GLTF.TRIANGLES)
        member = triangle_cells(cells, prim.positions)  # (T, C)
        groups, self.group_of = np.unique(member, axis=0, return_inverse=True)
        self.group_of = self.group_of.ravel()
        self.groups = groups  # (G, C); an all-False row: the triangles in no cell, always drawn
        self._shown: bytes | None = None

    def show(self, visible: np.ndarray | None) -> None:
        """Upload the triangles of the visible cells (all of them for None) to the element buffer."""
        keep = np.ones(len(self.groups), bool) if visible is None else \
            (self.groups[:, visible].any(axis=1) | ~self.groups.any(axis=1))
        key = keep.tobytes()
        if key == self._shown:
            return
        idx = np.ascontiguousarray(self.triangles[keep[self.group_of]].ravel())
        prim = self.primitive
        glBindVertexArray(prim._vaid)
        glBindBuffer(GL_ELEMENT_ARRAY_BUFFER, prim._buffers[-1])  # pyrender's last buffer: the elements
        if idx.size:
            glBufferSubData(GL_ELEMENT_ARRAY_BUFFER, 0, idx.nbytes, idx)
        glBindVertexArray(0)
        prim._indices = idx  # pyrender draws ``indices.size`` elements
        self._shown = key


def _delete_keeping_display(gl: pyrender.OffscreenRenderer) -> None:
    """Free one offscreen renderer's GL objects and context without ``eglTerminate``: pyrender terminates
    the EGL display, which is shared by every context of the process, so the other renderers would die."""
    plat = gl._platform
    if getattr(plat, "_egl_display", None) is None or getattr(plat, "_egl_context", None) is None:
        gl.delete()  # OSMesa (independent contexts) or nothing left to keep
        return
    from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglDestroyContext, eglMakeCurrent

    if gl._renderer is not None:
        plat.make_current()
        gl._renderer.delete()
        gl._renderer = None
    eglMakeCurrent(plat._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
    eglDestroyContext(plat._egl_display, plat._egl_context)
    plat._egl_context = plat._egl_display = None
    gl._platform = None


def _id_color(i: int) -> np.ndarray:
    return np.array([(i >> 16) & 255, (i >> 8) & 255, i & 255], dtype=np.uint8)
