"""The multi-robot simulator: a scene, N robots that move, see and are seen (docs/simulator.md).

Conventions (world frame Z up, metres, yaw counter-clockwise from +X, depth along the optical axis) are
those of :mod:`covpr_sim.records`. Robots are upright discs of ``robot_radius_m`` whose camera stands
``camera_height_m`` above the floor under it (on a scan with levels, the local floor: a pose's ``z_m`` is
that floor's height plus the camera height, :meth:`Simulator.camera_z`); a robot's pose is its camera's
pose, and its body stands on that floor. Free space is the scene's
occupancy grid for that radius (where a robot *centre* may stand). Every view is rendered by
:func:`covpr_sim.render.view.render_view`, the function the dataset generator renders with.

A Simulator owns one GL context: use it from the thread that made it, and close it (``with`` block or
:meth:`Simulator.close`) when done.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from scenes.errors import SpecError

from ..records import CameraIntrinsics, Pose, derive_seed
from ..spec import AppearanceSpec
from .errors import SimulatorError
from .motion import Disc, first_blocked, geodesic_path, move
from .scene import resolve_scene

ACTIONS = ("forward", "backward", "turn_left", "turn_right")
FORWARD_STEP_M = 0.25
"""Default ``amount`` of "forward" / "backward", metres."""
TURN_STEP_RAD = math.radians(10.0)
"""Default ``amount`` of "turn_left" / "turn_right", radians."""
DEFAULT_CAMERA = CameraIntrinsics(128, 128, 90.0)
MAX_ROBOTS = 16
MAX_OCCLUDERS = 8
MAX_PITCH_RAD = math.radians(60.0)
CLEARANCE_M = 0.05
"""Extra gap between robots placed by :meth:`Simulator.place_random` (as in the generator's groups)."""


@dataclass(frozen=True, eq=False)
class Observation:
    """What robot ``robot`` sees, rendered from ``pose``. Arrays are read-only.

    rgb         : (H, W, 3) uint8.
    depth_m     : (H, W) float32, metres along the optical axis, 0 = no hit.
    sees        : indices of the other robots whose bodies are in view and in line of sight (at least
                  ``placement.visibility.MIN_VISIBLE_POINTS`` body points unoccluded), ascending.
    instance_id : (H, W) int32 or None (``Simulator(instance=True)``): 0 background, 1..M scene nodes
                  (``Simulator.renderer.instance_names``), ``ROBOT_INSTANCE_BASE + j`` robot j's body.
    """

    robot: int
    pose: Pose
    rgb: np.ndarray
    depth_m: np.ndarray
    sees: tuple[int, ...]
    instance_id: np.ndarray | None = None


@dataclass(frozen=True)
class StepResult:
    """The outcome of :meth:`Simulator.step`.

    pose       : the robot's pose afterwards.
    distance_m : how far it drove (less than asked when it collided); 0 for turns.
    turned_rad : how far it turned (signed, counter-clockwise positive); 0 for drives.
    collided   : the move stopped at an obstacle before its full length.
    obstacle   : what stopped it: "scene" (a wall, furniture, the edge of the floor), "robot J" or
                 "occluder K"; None when it did not collide.
    """

    pose: Pose
    distance_m: float
    turned_rad: float
    collided: bool
    obstacle: str | None = None


class Robot:
    """Handle on one robot of a Simulator: ``sim.robots[i].pose`` reads and writes its pose."""

    __slots__ = ("_sim", "index")

    def __init__(self, sim: Simulator, index: int) -> None:
        self._sim, self.index = sim, index

    @property
    def pose(self) -> Pose:
        return self._sim.poses[self.index]

    @pose.setter
    def pose(self, pose: Pose) -> None:
        self._sim.set_pose(self.index, pose)

    def __repr__(self) -> str:
        return f"Robot({self.index}, {self.pose})"


class SceneLoadError(SimulatorError, SpecError):
    """A scene ``Simulator(scene)`` cannot load (an unreadable or implausible scan, an unknown family): the
    documented :class:`SimulatorError`, and still the ``scenes.SpecError`` that the loaders raise."""


class Simulator:
    """Robots in one scene: move them, render what each sees, know who sees whom.

    scene           : "FAMILY:SEED" (e.g. "office:3"), a scan (a mesh file, a folder of parts or a list of
                      files: what ``covpr-sim scene --mesh`` takes), a ``scenes.SceneLayout`` or a
                      ``SceneAsset`` (see :mod:`covpr_sim.sim.scene`).
    camera          : every robot's camera (pinhole intrinsics).
    robots          : number of robots, 1..16; they start at random free poses drawn from ``seed``.
    seed            : seeds the start poses and the moved-furniture variant (not the scene layout: that is
                      the ":SEED" of ``scene``).
    camera_height_m, pitch_deg : camera height above the floor and pitch (degrees, positive looks up).
    robot_radius_m  : robot footprint radius; free space is computed for it.
    up_axis         : the scan's up axis: "auto" (try both, keep the plausible interior), "y" or "z".
                      Cameras stand ``camera_height_m`` above the local floor (a scan's main floor is z = 0,
                      its raised levels higher), as in datasets; robots climb steps as they drive.
    bodies          : draw the other robots' bodies in each view.
    instance        : also render instance ids in every observation (an extra pass).
    appearance      : the spec knobs that build the moved-furniture variant (``move_fraction``,
                      ``move_shift_m``, ``move_rotate_deg``); ``set_appearance`` applies it.
    """

    def __init__(
        self,
        scene,
        *,
        camera: CameraIntrinsics = DEFAULT_CAMERA,
        robots: int = 2,
        seed: int = 0,
        camera_height_m: float = 1.0,
        pitch_deg: float = 0.0,
        robot_radius_m: float = 0.25,
        up_axis: str = "auto",
        bodies: bool = True,
        instance: bool = False,
        appearance: AppearanceSpec | None = None,
    ) -> None:
        if not isinstance(camera, CameraIntrinsics):
            raise SimulatorError(f"camera: expected a covpr_sim.records.CameraIntrinsics, got {type(camera).__name__}")
        _check(isinstance(robots, int) and not isinstance(robots, bool) and 1 <= robots <= MAX_ROBOTS, "robots",
               f"an integer in 1..{MAX_ROBOTS}", robots)
        _check(isinstance(seed, int) and 0 <= seed < 2**63, "seed", "an integer in 0..2^63-1", seed)
        _check(_finite(camera_height_m) and 0.1 <= camera_height_m <= 2.5, "camera_height_m", "metres in 0.1..2.5",
               camera_height_m)
        _check(_finite(pitch_deg) and abs(pitch_deg) <= 60, "pitch_deg", "degrees in -60..60", pitch_deg)
        _check(_finite(robot_radius_m) and 0.05 <= robot_radius_m <= 1.0, "robot_radius_m", "metres in 0.05..1.0",
               robot_radius_m)
        _check(up_axis in ("auto", "y", "z"), "up_axis", "'auto', 'y' or 'z'", up_axis)
        self.camera = camera
        self.camera_height_m = float(camera_height_m)
        self.pitch_rad = math.radians(pitch_deg)
        self.robot_radius_m = float(robot_radius_m)
        self.bodies, self.instance, self.seed = bool(bodies), bool(instance), seed
        appearance = AppearanceSpec() if appearance is None else appearance
        if not isinstance(appearance, AppearanceSpec):
            raise SimulatorError(f"appearance: expected a covpr_sim.spec.AppearanceSpec, got {type(appearance).__name__}")
        try:
            self.scene, spec = resolve_scene(scene, seed=seed, robot_radius_m=self.robot_radius_m,
                                             camera_height_m=self.camera_height_m, up_axis=up_axis,
                                             appearance=appearance)
        except SpecError as e:  # an unreadable or implausible scan, an unknown family: the documented type
            raise SceneLoadError(f"scene: {e}") from None
        # the moved variant is built by the generator's function, from the same spec with moves switched on
        self._move_spec = dataclasses.replace(spec, appearance=dataclasses.replace(spec.appearance, move_prob=1.0))

        from ..placement.queries import PERSON_RADIUS_M
        from ..render.renderer import Renderer, RobotBody, body_sample_points, point_lights
        from ..render.view import PLAIN

        lights = point_lights(self.scene.lights)
        self.renderer = Renderer(self.scene.mesh, camera, lights=lights, camera_height_m=self.camera_height_m,
                                 robot_body=RobotBody(radius_m=min(self.robot_radius_m, 0.5)),
                                 max_robots=max(robots - 1, 1), max_occluders=MAX_OCCLUDERS,
                                 double_sided=self.scene.double_sided, cells=self.scene.cells)
        self._person_radius_m = PERSON_RADIUS_M
        self._body_points = body_sample_points(self.renderer.robot_mesh)
        self._appearance = PLAIN
        self._free = self.scene.free
        self._moved_free = None
        self._free_xy = None  # (grid, its free cell centres (F, 2)) for place_random
        self._poses: list[Pose] = []
        self.robots: tuple[Robot, ...] = tuple(Robot(self, i) for i in range(robots))
        rng = np.random.default_rng(derive_seed(seed, "start"))
        try:
            for i in range(robots):
                self._poses.append(self._random_pose(i, rng))
        except SimulatorError:
            self.close()  # no GL context left behind by a refused construction
            raise

    # -- state ----------------------------------------------------------------------------------------
    @property
    def num_robots(self) -> int:
        return len(self.robots)

    @property
    def poses(self) -> tuple[Pose, ...]:
        """Every robot's camera pose, robot 0 first."""
        return tuple(self._poses)

    @property
    def free_space(self):
        """The ``scenes.OccupancyGrid`` in force: the scene's, or the moved variant's while ``moved``."""
        return self._free

    @property
    def appearance(self):
        """The :class:`covpr_sim.render.view.Appearance` applied to every view."""
        return self._appearance

    def camera_z(self, x_m: float, y_m: float) -> float:
        """World z of a robot's camera at (x, y): ``camera_height_m`` above the floor there (exactly
        ``camera_height_m`` on procedural scenes, whose floor is z = 0). SimulatorError outside free space."""
        z = self._camera_z(float(x_m), float(y_m))
        if not math.isfinite(z):
            raise SimulatorError(f"x_m, y_m: ({x_m:.3f}, {y_m:.3f}) m is not in free space, so it has no floor height")
        return z

    def _camera_z(self, x: float, y: float) -> float:
        """The scene's floor (the moved variant's where moved furniture freed the cell) plus the camera
        height; NaN off both free spaces."""
        from ..placement.floor import camera_z

        z = camera_z(self.scene.free, x, y, self.camera_height_m)
        if not math.isfinite(z) and self._free is not self.scene.free:
            z = camera_z(self._free, x, y, self.camera_height_m)
        return z

    def set_pose(self, i: int, pose: Pose) -> None:
        """Put robot ``i`` at ``pose``; refused (SimulatorError) outside free space or overlapping another
        robot or an occluder. ``pose.z_m`` must be the camera height above the floor there
        (:meth:`camera_z`, within 0.1 mm); the pose is kept exactly as given."""
        i = self._index(i)
        self._check_pose(i, pose)
        self._poses[i] = pose

    def set_poses(self, poses: Sequence[Pose]) -> None:
        """Put every robot at once (one pose per robot, robot 0 first), checked as :meth:`set_pose` does
        against the new poses of the others; nothing changes when one is refused."""
        poses = list(poses)
        _check(len(poses) == self.num_robots, "poses", f"one pose per robot ({self.num_robots})", len(poses))
        old = self._poses
        self._poses = poses
        try:
            for i, p in enumerate(poses):
                self._check_pose(i, p)
        except SimulatorError:
            self._poses = old
            raise

    def _check_pose(self, i: int, pose: Pose) -> None:
        where = f"robots[{i}].pose"
        if not isinstance(pose, Pose):
            raise SimulatorError(f"{where}: expected a covpr_sim.records.Pose, got {type(pose).__name__}")
        if abs(pose.pitch_rad) > MAX_PITCH_RAD + 1e-12:
            raise SimulatorError(f"{where}.pitch_rad: expected radians in -pi/3..pi/3, got {pose.pitch_rad:g}")
        _, what = first_blocked(self._free, np.array([[pose.x_m, pose.y_m]]), self._discs(i))
        if what is not None:
            raise SimulatorError(f"{where}: ({pose.x_m:.3f}, {pose.y_m:.3f}) m is not free: {_explain(what, self)}")
        z = self._camera_z(pose.x_m, pose.y_m)
        if not abs(pose.z_m - z) <= (1e-6 if self._free.floor_z_m is None else 1e-4):
            floor = z - self.camera_height_m
            raise SimulatorError(f"{where}.z_m: a robot's camera stands camera_height_m = {self.camera_height_m:g} m "
                                 f"above the floor under it (z = {floor:.4g} m at ({pose.x_m:.3f}, {pose.y_m:.3f})), "
                                 f"so z_m = {z:.4g}, got {pose.z_m:g} (Simulator.camera_z(x, y) gives it)")

    def place_random(self, i: int, rng: np.random.Generator) -> Pose:
        """Move robot ``i`` to a uniformly random free cell (clear of the others by 5 cm) with a uniform
        yaw, drawn from ``rng`` only; returns the new pose."""
        i = self._index(i)
        if not isinstance(rng, np.random.Generator):
            raise SimulatorError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        self._poses[i] = self._random_pose(i, rng)
        return self._poses[i]

    # -- motion ---------------------------------------------------------------------------------------
    def step(self, i: int, action: str, amount: float | None = None) -> StepResult:
        """Apply one action to robot ``i``.

        action : "forward" / "backward" drive ``amount`` metres (default 0.25) along / against the heading,
                 stopping at the first obstacle (free-space edge, another robot, an occluder);
                 "turn_left" / "turn_right" turn ``amount`` radians (default 10 degrees) on the spot.
        """
        i = self._index(i)
        if action not in ACTIONS:
            raise SimulatorError(f"action: expected one of {', '.join(ACTIONS)}, got {action!r}")
        turn = action.startswith("turn")
        if amount is None:
            amount = TURN_STEP_RAD if turn else FORWARD_STEP_M
        _check(_finite(amount) and amount >= 0, "amount", "a finite number >= 0 (metres for drives, radians for "
               "turns)", amount)
        p = self._poses[i]
        if turn:
            signed = float(amount) if action == "turn_left" else -float(amount)
            new = dataclasses.replace(p, yaw_rad=math.remainder(p.yaw_rad + signed, 2 * math.pi))
            self._poses[i] = new
            return StepResult(new, 0.0, signed, False, None)
        heading = p.yaw_rad if action == "forward" else p.yaw_rad + math.pi
        end, travelled, what = move(self._free, np.array([p.x_m, p.y_m]), heading, float(amount), self._discs(i))
        if travelled > 0:  # the camera follows the floor (steps, ramps, a raised level)
            z = self._camera_z(float(end[0]), float(end[1]))
            new = dataclasses.replace(p, x_m=float(end[0]), y_m=float(end[1]), z_m=z if math.isfinite(z) else p.z_m)
        else:
            new = p
        self._poses[i] = new
        return StepResult(new, travelled, 0.0, what is not None, what)

    def path(self, a_xy, b_xy) -> np.ndarray:
        """(K, 2) float64 waypoints (metres) of a geodesic path through free space from ``a_xy`` to
        ``b_xy`` (both included, both must be free); consecutive waypoints are joined by free straight
        segments. Other robots and occluders are not avoided."""
        a, b = self._xy("a_xy", a_xy), self._xy("b_xy", b_xy)
        for name, p in (("a_xy", a), ("b_xy", b)):
            if not self._free.is_free(p[None])[0]:
                raise SimulatorError(f"{name}: ({p[0]:.3f}, {p[1]:.3f}) m is not in free space")
        pts = geodesic_path(self._free, a, b)
        if pts is None:
            raise SimulatorError(f"b_xy: ({b[0]:.3f}, {b[1]:.3f}) m cannot be reached from a_xy through free space")
        return pts

    def follow(self, i: int, path, step_m: float = FORWARD_STEP_M) -> Iterator[Observation]:
        """Drive robot ``i`` through the waypoints ``path`` (K, 2) in order, from where it stands: turn to
        face the next waypoint, drive at most ``step_m``, yield robot i's observation; repeat. Stops early
        (after yielding the observation where it stopped) when another robot or an occluder blocks it."""
        i = self._index(i)
        _check(_finite(step_m) and step_m > 0, "step_m", "a positive length in metres", step_m)
        pts = np.asarray(path, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
            raise SimulatorError(f"path: expected (K, 2) finite waypoints in metres, got shape {pts.shape}")
        for w in pts:
            while True:
                p = self._poses[i]
                d = w - (p.x_m, p.y_m)
                dist = float(np.hypot(*d))
                if dist < 1e-9:
                    break
                n = math.ceil(dist / step_m - 1e-9)
                turn = math.remainder(math.atan2(d[1], d[0]) - p.yaw_rad, 2 * math.pi)
                self.step(i, "turn_left" if turn >= 0 else "turn_right", abs(turn))
                res = self.step(i, "forward", dist / n)
                yield self.observe(i)
                if res.collided:
                    return
                if n == 1:  # landed on the waypoint up to rounding: snap the remainder away
                    break

    # -- appearance -----------------------------------------------------------------------------------
    def set_appearance(self, *, light_scale: float = 1.0, tint: Sequence[float] = (1.0, 1.0, 1.0),
                       moved: bool = False, occluders: Sequence[Sequence[float]] = ()) -> None:
        """Set what every later view shows (each call sets all four; omitted knobs return to defaults).

        light_scale : factor on every light (the spec's ``appearance.light_scale``).
        tint        : (R, G, B) factor on the light colour (the spec draws 1 +- ``appearance.light_tint``).
        moved       : show the scene with furniture (scans: separable objects) moved, the spec's
                      ``appearance.move_*``. Free space follows the moved furniture while it is shown.
        occluders   : up to 8 person-sized occluders, (x_m, y_m) or (x_m, y_m, yaw_rad) each, standing in
                      free space (on the local floor: ``appearance.occluders`` then holds (x_m, y_m,
                      yaw_rad, floor_z_m) on scans); robots collide with them. :meth:`in_front` gives the
                      spec's placement.
        """
        from ..render.view import Appearance

        self._check_open()  # the moved variant is uploaded to the GL context
        occ = []
        for k, o in enumerate(occluders):
            o = tuple(float(v) for v in o)
            _check(len(o) in (2, 3) and all(map(math.isfinite, o)), f"occluders[{k}]",
                   "(x_m, y_m) or (x_m, y_m, yaw_rad)", o)
            occ.append(o if len(o) == 3 else (*o, 0.0))
        _check(len(occ) <= MAX_OCCLUDERS, "occluders", f"at most {MAX_OCCLUDERS}", len(occ))
        try:
            look = Appearance(light_scale, tuple(tint), bool(moved), tuple(occ))
        except (TypeError, ValueError) as e:
            raise SimulatorError(str(e)) from None
        if self.instance and (look.moved or look.occluders):
            raise SimulatorError("moved / occluders: instance ids show the unchanged scene only; build the "
                                 "Simulator with instance=False to use them")
        grid = self._moved_grid() if look.moved else self.scene.free
        for i, p in enumerate(self._poses):
            if not grid.is_free(np.array([[p.x_m, p.y_m]]))[0]:
                scene = "moved" if look.moved else "unmoved"
                raise SimulatorError(f"moved: robot {i} at ({p.x_m:.3f}, {p.y_m:.3f}) m is not in the free space of "
                                     f"the {scene} scene (furniture stands there); move the robot first")
        for k, (x, y, _) in enumerate(look.occluders):
            if not grid.is_free(np.array([[x, y]]))[0]:
                raise SimulatorError(f"occluders[{k}]: ({x:.3f}, {y:.3f}) m is not in free space")
            for i, p in enumerate(self._poses):
                if math.hypot(x - p.x_m, y - p.y_m) < self.robot_radius_m + self._person_radius_m:
                    raise SimulatorError(f"occluders[{k}]: ({x:.3f}, {y:.3f}) m overlaps robot {i}")
        if grid.floor_z_m is not None and look.occluders:  # a scan: each person stands on the floor there
            floor = grid.floor_at(np.array([o[:2] for o in look.occluders]))
            look = dataclasses.replace(look, occluders=tuple((*o, float(f)) for o, f in zip(look.occluders, floor,
                                                                                          strict=True)))
        self._appearance, self._free = look, grid

    def in_front(self, i: int, distance_m: float, offset_m: float = 0.0) -> tuple[float, float]:
        """Floor point ``distance_m`` ahead of robot i's camera and ``offset_m`` to its left: where the
        spec's ``appearance.occluder_distance_m`` stands an occluder."""
        from ..appearance import occluder_xy

        p = self._poses[self._index(i)]
        return occluder_xy(p.x_m, p.y_m, p.yaw_rad, float(distance_m), float(offset_m))

    # -- seeing ---------------------------------------------------------------------------------------
    def observe(self, i: int) -> Observation:
        """Render robot i's view (the other robots' bodies drawn, the appearance applied) and who it sees."""
        from ..placement.visibility import sees_row
        from ..render.view import render_view

        i = self._index(i)
        self._check_open()
        res = render_view(self.renderer, self._poses, i, self._appearance, bodies=self.bodies, depth=True,
                          ids=self.instance)
        row = sees_row(i, self._poses, res.depth_m, self._body_points, self.camera, self.camera_height_m)
        arrays = [a for a in (res.rgb, res.depth_m, res.instance_id) if a is not None]
        for a in arrays:
            a.setflags(write=False)
        return Observation(i, self._poses[i], res.rgb, res.depth_m, tuple(j for j, s in enumerate(row) if s),
                           res.instance_id)

    def observe_all(self) -> tuple[Observation, ...]:
        """Every robot's observation, robot 0 first (equal to ``observe(i)`` for each i)."""
        return tuple(self.observe(i) for i in range(self.num_robots))

    # -- lifetime -------------------------------------------------------------------------------------
    def close(self) -> None:
        """Release the GL context (idempotent)."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- helpers --------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self.renderer is None:
            raise SimulatorError("simulator: closed (its GL context was released); build a new Simulator")

    def _index(self, i) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < len(self.robots):
            raise SimulatorError(f"robot: expected an index in 0..{len(self.robots) - 1}, got {i!r}")
        return int(i)

    def _xy(self, name: str, xy) -> np.ndarray:
        p = np.asarray(xy, dtype=np.float64).reshape(-1)
        if p.shape != (2,) or not np.isfinite(p).all():
            raise SimulatorError(f"{name}: expected (x_m, y_m), got {xy!r}")
        return p

    def _discs(self, i: int) -> list[Disc]:
        """Obstacles for robot i besides the scene: the other robots and the occluders."""
        two_r = 2 * self.robot_radius_m
        out = [Disc(p.x_m, p.y_m, two_r, f"robot {j}") for j, p in enumerate(self._poses) if j != i]
        rr = self.robot_radius_m + self._person_radius_m
        out += [Disc(o[0], o[1], rr, f"occluder {k}") for k, o in enumerate(self._appearance.occluders)]
        return out

    def _random_pose(self, i: int, rng: np.random.Generator) -> Pose:
        if self._free_xy is None or self._free_xy[0] is not self._free:
            self._free_xy = (self._free, self._free.free_xy())
        xy = self._free_xy[1]
        ok = np.ones(len(xy), dtype=bool)
        for d in self._discs(i):
            ok &= np.hypot(xy[:, 0] - d.x_m, xy[:, 1] - d.y_m) >= d.radius_m + CLEARANCE_M
        cand = np.flatnonzero(ok)
        if len(cand) == 0:
            raise SimulatorError(f"robots: no free position left for robot {i} (scene too small for "
                                 f"{len(self.robots)} robots of radius {self.robot_radius_m:g} m)")
        x, y = xy[cand[rng.integers(len(cand))]]
        yaw = float(rng.uniform(-math.pi, math.pi))
        return Pose(float(x), float(y), self._camera_z(float(x), float(y)), yaw, self.pitch_rad)

    def _moved_grid(self):
        if self._moved_free is None:
            from scenes import SpecError

            from ..render.view import MOVED_VARIANT
            from ..scene_asset import moved_variant

            try:
                mv = moved_variant(self.scene, self._move_spec)
            except SpecError as e:  # a scan with nothing separable to move
                raise SimulatorError(f"moved: {e}") from None
            self.renderer.add_variant(MOVED_VARIANT, mv[0])
            self._moved_free = mv[1]
        return self._moved_free


def _finite(v) -> bool:
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and math.isfinite(v)


def _check(ok: bool, name: str, allowed: str, value) -> None:
    if not ok:
        raise SimulatorError(f"{name}: expected {allowed}, got {value!r}")


def _explain(what: str, sim: Simulator) -> str:
    if what == "scene":
        return (f"outside free space (a wall, furniture or off the floor, for robot_radius_m = "
                f"{sim.robot_radius_m:g})")
    return f"overlaps {what}"
