"""Query groups: an ego robot and its collaborators, placed and rendered together.

Placement honours the spec exactly or fails loudly:
- every camera stands in free space for the robot radius (in the moved variant too, when it is used),
  ``camera.height_m`` above the floor under it (:mod:`.floor`: scans with levels raise it);
- robots keep 2 x radius + 5 cm between their centres (bodies never overlap);
- each collaborator's distance to the ego (Euclidean or geodesic) lies in the group's range;
- ``visible`` / ``occluded``: the ego sees all / none of the collaborators' bodies in the final images;
- the ego has a database image within the positive radius;
- ``min_view_depth_m``: the ego view's median depth is at least this (front views, not a blank wall).
Every group's condition also records ``ego_view_depth_m`` (that median), ``same_room`` (every collaborator
stands in the ego's room; procedural scenes only, absent where a robot stands in a doorway or on a scan) and,
with heading bins, ``heading_bin_deg``.
After ``queries.max_tries`` failed attempts a :class:`PlacementError` names the scene and the request.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..appearance import AppearanceDraw, degrade_ego, draw_appearance, occluder_xy
from ..geometry import forward_vector, yaw_towards
from ..records import Pose
from ..spec import DatasetSpec
from .floor import camera_z
from .visibility import MIN_VISIBLE_POINTS, overlap_fraction, sees_matrix, visible_points

CLEARANCE_M = 0.05
PERSON_RADIUS_M = 0.22
GEODESIC_MARGIN_M = 1.0  # path-distance search beyond the group's range, metres (values within it are exact)


class PlacementError(ValueError):
    """The scene cannot host the requested query group (message names scene, keys and values)."""


def free_extent_m(grid) -> float:
    """Diagonal of the free space's bounding box, metres: no two free points are farther apart."""
    xy = grid.free_xy()
    return float(np.hypot(*np.ptp(xy, axis=0))) if len(xy) else 0.0


def check_distance_feasible(spec: DatasetSpec, scene_id: str, extent_m: float, group: int | None = None) -> None:
    """Fail fast when a straight-line distance range cannot fit in the scene at all (for one group, or for
    every distance the spec asks for). Geodesic distances can exceed the extent, so they are not checked."""
    qs = spec.queries
    if qs.measure != "euclidean" or max(spec.robots.team_size) < 2:
        return
    groups = [group] if group is not None else range(max(len(qs.distance_bins_m), 1))
    for g in groups:
        (lo, hi), _ = qs.distance_range(g)
        if lo > extent_m:
            key = "queries.distance_bins_m" if qs.distance_bins_m else "queries.distance_m"
            bigger = ("a larger scan" if spec.scenes.family == "mesh"
                      else "a larger scene family, e.g. office,")  # a scan has no family to switch to
            raise PlacementError(
                f"{key}: scene {scene_id} cannot host robots {lo:g} to {hi:g} m apart: its free space spans "
                f"only {extent_m:.1f} m (choose {bigger} or a smaller distance)")


@dataclass(frozen=True)
class RenderedGroup:
    """A placed and rendered query group (images in memory until the writer streams them out).

    poses : agent poses, ego first. rgb / depth : per agent (H, W, 3) uint8 / (H, W) float32 metres.
    """

    poses: tuple[Pose, ...]
    distance_m: tuple[float, ...]
    geodesic_m: tuple[float, ...]
    sees: tuple[tuple[bool, ...], ...]
    overlap: tuple[float, ...]
    condition: dict
    rgb: tuple[np.ndarray, ...]
    depth: tuple[np.ndarray, ...]


class GroupPlacer:
    """Places and renders the query groups of one scene.

    grid       : free space for the robot radius (``scenes.OccupancyGrid``); moved_grid likewise for the
                 moved variant (or None).
    db_xy      : (M, 2) database positions of the scene, metres.
    renderer   : a covpr_sim Renderer of the scene (variant "moved" present when moved_grid is not None).
    """

    def __init__(self, spec: DatasetSpec, scene_id: str, grid, moved_grid, db_xy: np.ndarray, renderer,
                 layout=None) -> None:
        from scipy.spatial import cKDTree

        self.spec, self.scene_id, self.grid, self.moved_grid = spec, scene_id, grid, moved_grid
        self.layout = layout
        self.renderer = renderer
        self.intr = spec.camera.intrinsics
        self.body_points = _body_points(renderer)
        cells = np.argwhere(grid.free)
        xy = grid.cell_to_world(cells)
        if len(db_xy) == 0:
            raise PlacementError(f"scene {scene_id}: no database poses, so no query has a positive")
        near = cKDTree(db_xy).query(xy, k=1, distance_upper_bound=spec.queries.positive_radius_m)[0]
        ok = np.isfinite(near)
        self.cells, self.cell_xy = cells, xy
        self.ego_ok = ok & (self._free_in(moved_grid, xy) if moved_grid is not None else True)
        if not self.ego_ok.any():
            raise PlacementError(f"scene {scene_id}: no free position within queries.positive_radius_m = "
                                 f"{spec.queries.positive_radius_m} m of a database image")
        self.max_extent_m = free_extent_m(grid)

    @staticmethod
    def _free_in(grid, xy: np.ndarray) -> np.ndarray:
        return grid.is_free(xy) if grid is not None else np.ones(len(xy), dtype=bool)

    # ------------------------------------------------------------------------------------------------------
    def place(self, q: int, rng: np.random.Generator) -> RenderedGroup:
        """Place and render query group ``q`` of this scene, using only ``rng``."""
        spec, qs = self.spec, self.spec.queries
        team = spec.robots.team_size[q % len(spec.robots.team_size)]
        (lo, hi), bin_m = qs.distance_range(q)
        heading_bin = qs.heading_bin(q)
        if team > 1:
            check_distance_feasible(spec, self.scene_id, self.max_extent_m, q)
        app = draw_appearance(spec.appearance, rng, team, can_move=self.moved_grid is not None)
        grid_q = self.moved_grid if app.moved else self.grid
        variant = "moved" if app.moved else "default"
        pitch = math.radians(spec.camera.pitch_deg)
        ego_idx = np.flatnonzero(self.ego_ok)
        for _ in range(qs.max_tries):
            exy = self.cell_xy[ego_idx[rng.integers(len(ego_idx))]]
            ex, ey = round(float(exy[0]), 4), round(float(exy[1]), 4)
            ego = Pose(ex, ey, camera_z(self.grid, ex, ey, spec.camera.height_m),
                       round(float(rng.uniform(-math.pi, math.pi)), 6), pitch)
            # the distance range needs short paths only; a collaborator farther by path is looked up in full below
            geo = self.grid.geodesic_from(exy[None], limit_m=hi + GEODESIC_MARGIN_M) if team > 1 else None
            poses = [ego] if team == 1 else self._collaborators(ego, team - 1, lo, hi, geo, grid_q, variant, rng,
                                                                 heading_bin)
            if poses is None:
                continue
            group = self._render(poses, app, variant, grid_q, rng)
            if group is None:
                continue
            view_depth = median_view_depth(group[1][0])
            if view_depth < qs.min_view_depth_m:
                continue
            if team > 1 and min(group[4]) < qs.min_overlap:
                continue
            dist = tuple(round(math.hypot(p.x_m - ego.x_m, p.y_m - ego.y_m), 6) for p in poses[1:])
            geod = tuple(self._geodesic_at(geo, p) for p in poses[1:])
            if any(math.isinf(v) for v in geod):
                geod = tuple(self._geodesic_at(self.grid.geodesic_from(exy[None]), p) for p in poses[1:])
            cond = {"team_size": team, "light_scale": app.light_scale, "light_changed": app.light_changed,
                    "moved": app.moved, "occluders": group[2], "occluder": group[2] > 0}
            if bin_m is not None:
                cond["distance_bin_m"] = bin_m
            if heading_bin is not None:
                cond["heading_bin_deg"] = heading_bin
            cond["ego_view_depth_m"] = round(view_depth, 3)
            same_room = self._same_room(poses)
            if same_room is not None:
                cond["same_room"] = same_room
            rgb, depth, _, sees, overlap = group
            if spec.appearance.ego_degrade != "none":  # drawn only then: other datasets keep their bytes
                degraded = bool(rng.random() < spec.appearance.ego_degrade_prob)
                cond["ego_degraded"] = degraded
                if degraded:
                    rgb = (degrade_ego(rgb[0], spec.appearance), *rgb[1:])
            return RenderedGroup(tuple(poses), dist, geod, sees, overlap, cond, rgb, depth)
        raise PlacementError(
            f"scene {self.scene_id} cannot host query group {q}: no placement with queries.distance_m "
            f"[{lo:g}, {hi:g}] m ({qs.measure}), visibility {qs.visibility!r}, team size {team}"
            + (f" and queries.min_view_depth_m = {qs.min_view_depth_m:g}" if qs.min_view_depth_m else "")
            + (f" and queries.min_overlap = {qs.min_overlap:g}" if qs.min_overlap else "") + " after "
            f"queries.max_tries = {qs.max_tries} attempts")

    def _same_room(self, poses: list[Pose]) -> bool | None:
        """Every collaborator in the ego's room (None: no layout, a single robot, or a robot in a doorway)."""
        if self.layout is None or len(poses) < 2:
            return None
        rooms = self.layout.rooms_at(np.array([[p.x_m, p.y_m] for p in poses]))
        if (rooms < 0).any():
            return None
        return bool((rooms[1:] == rooms[0]).all())

    def _geodesic_at(self, geo, p: Pose) -> float:
        rc = self.grid.world_to_cell(np.array([[p.x_m, p.y_m]]))[0]
        v = float(geo[rc[0], rc[1]])
        return round(v, 6) if math.isfinite(v) else math.inf

    def _collaborators(self, ego: Pose, n: int, lo: float, hi: float, geo, grid_q, variant: str, rng,
                       heading_bin: float | None = None):
        """Collaborator poses satisfying distance, clearance and the visibility requirement, or None."""
        spec, qs = self.spec, self.spec.queries
        exy = np.array([ego.x_m, ego.y_m])
        d = geo[self.cells[:, 0], self.cells[:, 1]] if qs.measure == "geodesic" else np.hypot(
            *(self.cell_xy - exy).T)
        cand = np.flatnonzero((d >= lo) & (d <= hi) & self._free_in(grid_q, self.cell_xy))
        if len(cand) == 0:
            return None
        ego_depth = None
        if qs.visibility != "any" or qs.heading == "shared":
            ego_depth = self.renderer.render_depth(ego, variant=variant)
        target = None
        if qs.heading == "shared":
            c = ego_depth[self.intr.height // 2, self.intr.width // 2]
            target = np.array(ego.position) + forward_vector(ego) * (float(c) if c > 0 else 3.0)
        min_sep = 2 * spec.robots.radius_m + CLEARANCE_M
        jitter = math.radians(qs.heading_jitter_deg)
        poses = [ego]
        for _ in range(n):
            placed = None
            for idx in rng.permutation(cand)[:50]:
                xy = self.cell_xy[idx]
                if any(math.hypot(xy[0] - p.x_m, xy[1] - p.y_m) < min_sep for p in poses):
                    continue
                if heading_bin is not None:
                    side = 1.0 if rng.random() < 0.5 else -1.0
                    half = math.radians(qs.heading_bin_halfwidth_deg)
                    yaw = ego.yaw_rad + side * math.radians(heading_bin) + rng.uniform(-half, half)
                elif qs.heading == "same":
                    yaw = ego.yaw_rad + rng.uniform(-jitter, jitter)
                elif qs.heading == "random":
                    yaw = rng.uniform(-math.pi, math.pi)
                else:
                    yaw = yaw_towards(xy, target[:2]) + rng.uniform(-jitter, jitter)
                px, py = round(float(xy[0]), 4), round(float(xy[1]), 4)
                p = Pose(px, py, camera_z(self.grid, px, py, spec.camera.height_m),
                         round(math.remainder(float(yaw), 2 * math.pi), 6), ego.pitch_rad)
                if qs.visibility != "any":
                    seen = self._ego_sees(ego, ego_depth, p)
                    if seen != (qs.visibility == "visible"):
                        continue
                placed = p
                break
            if placed is None:
                return None
            poses.append(placed)
        return poses

    def _ego_sees(self, ego: Pose, ego_depth: np.ndarray, other: Pose) -> bool:
        from ..render.renderer import body_pose

        m = body_pose(other, self.spec.camera.height_m)
        pts = self.body_points @ m[:3, :3].T + m[:3, 3]
        return int(visible_points(pts, ego, ego_depth, self.intr).sum()) >= MIN_VISIBLE_POINTS

    def _render(self, poses: list[Pose], app: AppearanceDraw, variant: str, grid_q, rng):
        """Render every agent; None if the final images break the visibility requirement."""
        spec = self.spec
        occluders = []
        min_sep = spec.robots.radius_m + PERSON_RADIUS_M + CLEARANCE_M
        for p, dist, off in zip(poses, app.occluder_m, app.occluder_offset_m, strict=True):
            if dist is None:
                continue
            xy = occluder_xy(p.x_m, p.y_m, p.yaw_rad, dist, off)
            if not grid_q.is_free(np.array([xy]))[0]:
                continue  # would stand inside a wall or furniture
            if any(math.hypot(xy[0] - o.x_m, xy[1] - o.y_m) < min_sep for o in poses):
                continue
            occ = (round(xy[0], 4), round(xy[1], 4), round(float(rng.uniform(-math.pi, math.pi)), 6))
            if grid_q.floor_z_m is not None:  # a scan: the person stands on the floor there
                occ += (float(grid_q.floor_at(np.array([xy]))[0]),)
            occluders.append(occ)
        from ..render.view import Appearance, render_view

        look = Appearance(app.light_scale, app.light_tint, variant == "moved", tuple(occluders))
        rgbs, depths = [], []
        for k in range(len(poses)):
            res = render_view(self.renderer, poses, k, look, bodies=spec.robots.bodies)
            rgbs.append(res.rgb)
            depths.append(res.depth_m)
        sees = sees_matrix(poses, depths, self.body_points, self.intr, spec.camera.height_m)
        vis = spec.queries.visibility
        if vis != "any" and len(poses) > 1:
            ego_row = sees[0][1:]
            if (vis == "visible" and not all(ego_row)) or (vis == "occluded" and any(ego_row)):
                return None
        overlap = tuple(overlap_fraction(poses[0], depths[0], poses[n], depths[n], self.intr)
                        for n in range(1, len(poses)))
        return tuple(rgbs), tuple(depths), len(occluders), sees, overlap


def median_view_depth(depth_m: np.ndarray) -> float:
    """Median depth, metres, over the pixels of a (H, W) depth image that hit a surface (0 if none)."""
    hit = depth_m[depth_m > 0]
    return float(np.median(hit)) if hit.size else 0.0


def _body_points(renderer) -> np.ndarray:
    from ..render.renderer import RobotBody, body_sample_points

    mesh = renderer.robot_mesh if renderer.robot_mesh is not None else RobotBody().mesh(1.0)
    return body_sample_points(mesh)
