"""The Simulator API on a scan built here (two rooms joined by a door) and on a procedural apartment:
poses, collisions, who sees whom, observe_all, paths, appearance, errors. 64 px images, few steps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from covpr_sim import Simulator, SimulatorError
from covpr_sim.records import CameraIntrinsics, Pose

pytestmark = pytest.mark.gl
CAM = CameraIntrinsics(64, 64, 90.0)
DOOR_Y = (0.8, 2.0)  # the gap in the dividing wall x = 0


def two_rooms(floor_z: float = 0.3) -> trimesh.Trimesh:
    """Z-up scan: an 8 x 4 m hall (x in [-4, 4], y in [-2, 2]) split by a wall at x = 0 that leaves a door
    at y in DOOR_Y; the floor at ``floor_z`` (a scan's floor is rarely at 0)."""
    def box(extents, centre, rgb):
        b = trimesh.creation.box(extents, trimesh.transformations.translation_matrix(centre))
        b.visual.face_colors = [*rgb, 255]
        return b

    h, z = 2.5, floor_z
    parts = [box([8.4, 4.4, 0.1], [0, 0, z - 0.05], (120, 100, 80))]
    parts += [box([0.1, 4.4, h], [sx * 4.05, 0, z + h / 2], (200, 60, 60)) for sx in (-1, 1)]
    parts += [box([8.4, 0.1, h], [0, sy * 2.05, z + h / 2], (60, 160, 60)) for sy in (-1, 1)]
    parts.append(box([0.1, DOOR_Y[0] + 2.0, h], [0, (DOOR_Y[0] - 2.0) / 2, z + h / 2], (70, 70, 200)))
    return trimesh.util.concatenate(parts)


@pytest.fixture(scope="module")
def scan_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("scan") / "two_rooms.glb"
    two_rooms().export(path)
    return path


@pytest.fixture(scope="module")
def sim(scan_path):
    with Simulator(scan_path, camera=CAM, robots=4, seed=3) as s:
        yield s


@pytest.fixture
def fresh(sim):
    """The module simulator with robots 0, 1 in the left room, 2 and 3 in far corners, appearance reset."""
    sim.set_appearance()
    sim.set_poses([Pose(x, y, 1.0, 0.0) for x, y in [(-3.0, -1.5), (-3.0, 1.5), (-3.5, 1.5), (3.5, 1.5)]])
    return sim


def test_scan_is_loaded_with_its_floor_at_zero_and_robots_start_in_free_space(sim):
    assert sim.num_robots == 4 and len(sim.robots) == 4
    xy = np.array([[p.x_m, p.y_m] for p in sim.poses])
    assert sim.free_space.is_free(xy).all()
    assert all(p.z_m == 1.0 for p in sim.poses)
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    assert (d[~np.eye(4, dtype=bool)] >= 0.5).all()  # no two bodies overlap
    # the floor was shifted to z = 0: looking straight down from 1 m sees the floor 1 m below
    with Simulator(sim.scene, camera=CAM, robots=1, pitch_deg=-60) as down:
        down.robots[0].pose = Pose(-2.0, -1.0, 1.0, 0.0, math.radians(-60))
        depth = down.observe(0).depth_m
    assert depth[32, 32] == pytest.approx(1.0 / math.sin(math.radians(60)), rel=0.03)


def test_a_pose_round_trips_exactly(fresh):
    p = Pose(-2.2345678, -0.87654321, 1.0, 4.0, math.radians(5))  # yaw outside (-pi, pi] is kept as given
    fresh.robots[0].pose = p
    assert fresh.robots[0].pose == p and fresh.poses[0] == p
    assert fresh.observe(0).pose == p


@pytest.mark.parametrize("xy, needle", [((0.0, -1.0), "outside free space"), ((-3.9, 0.0), "outside free space"),
                                        ((9.0, 9.0), "outside free space"), ((-3.0, 1.2), "overlaps robot 1")])
def test_a_pose_outside_free_space_is_refused(fresh, xy, needle):
    before = fresh.poses
    with pytest.raises(SimulatorError, match=needle) as e:
        fresh.robots[0].pose = Pose(*xy, 1.0, 0.0)
    assert str(e.value).startswith("robots[0].pose")
    assert fresh.poses == before


def test_a_pose_at_the_wrong_height_is_refused(fresh):
    with pytest.raises(SimulatorError, match=r"robots\[0\]\.pose\.z_m: .*camera_height_m = 1 m"):
        fresh.robots[0].pose = Pose(-2.0, -1.0, 1.5, 0.0)


def test_stepping_into_a_wall_stops_before_it(fresh):
    fresh.robots[0].pose = Pose(-2.0, -1.0, 1.0, 0.0)  # facing the dividing wall at x = 0
    res = fresh.step(0, "forward", 5.0)
    assert res.collided and res.obstacle == "scene" and 0 < res.distance_m < 2.0
    x = res.pose.x_m
    assert -0.05 - 0.25 - 0.1 < x < -0.05 - 0.25 + 1e-9  # at the free-space edge: radius from the wall face
    assert fresh.free_space.is_free(np.array([[x, res.pose.y_m]]))[0]
    again = fresh.step(0, "forward", 0.5)  # pressing on does not get through
    assert again.collided and again.distance_m < 0.02 and fresh.free_space.is_free(
        np.array([[again.pose.x_m, again.pose.y_m]]))[0]
    back = fresh.step(0, "backward", 1.0)
    assert not back.collided and back.distance_m == pytest.approx(1.0) and back.pose.x_m == pytest.approx(again.pose.x_m - 1.0)


def test_random_drives_never_end_inside_an_obstacle(fresh):
    rng = np.random.default_rng(0)
    for _ in range(40):
        fresh.step(0, "turn_left", float(rng.uniform(0, 2 * math.pi)))
        amount = float(rng.uniform(0.2, 3.0))
        res = fresh.step(0, "forward", amount)
        p = res.pose
        assert fresh.free_space.is_free(np.array([[p.x_m, p.y_m]]))[0]
        others = [q for q in fresh.poses[1:]]
        assert min(math.hypot(p.x_m - q.x_m, p.y_m - q.y_m) for q in others) >= 0.5
        assert res.collided == (res.distance_m < amount - 1e-9)


def test_robots_stop_at_each_other_and_turns_never_collide(fresh):
    fresh.robots[0].pose = Pose(-3.0, -1.0, 1.0, 0.0)
    fresh.robots[1].pose = Pose(-1.0, -1.0, 1.0, math.pi)
    res = fresh.step(0, "forward", 3.0)
    assert res.collided and res.obstacle == "robot 1"
    assert 0.5 <= math.hypot(res.pose.x_m + 1.0, res.pose.y_m + 1.0) < 0.52
    turn = fresh.step(0, "turn_right", math.pi / 2)
    assert not turn.collided and turn.turned_rad == -math.pi / 2
    assert turn.pose.yaw_rad == pytest.approx(-math.pi / 2)


def test_robots_facing_each_other_at_2m_see_each_other_but_not_through_a_wall(fresh):
    fresh.robots[0].pose = Pose(-3.0, -1.0, 1.0, 0.0)
    fresh.robots[1].pose = Pose(-1.0, -1.0, 1.0, math.pi)
    a, b = fresh.observe(0), fresh.observe(1)
    assert 1 in a.sees and 0 in b.sees
    bare = fresh.renderer.render(a.pose)
    assert not np.array_equal(bare.rgb, a.rgb)  # the other body is drawn
    assert 1.9 < a.depth_m[24:40, 24:40].min() < 2.15  # its mast, 2.05 m away
    # the dividing wall x = 0 between them
    fresh.set_poses([Pose(-1.0, -1.0, 1.0, 0.0), Pose(1.0, -1.0, 1.0, math.pi), *fresh.poses[2:]])
    a, b = fresh.observe(0), fresh.observe(1)
    assert 1 not in a.sees and 0 not in b.sees
    assert a.depth_m[32, 32] == pytest.approx(0.95, abs=0.03)  # the wall face


def test_observe_all_equals_separate_observe_calls_pixel_for_pixel(fresh):
    fresh.set_poses([Pose(-3.0, -1.0, 1.0, 0.0), Pose(-1.0, -1.0, 1.0, math.pi), Pose(-1.5, 1.2, 1.0, -1.5),
                     Pose(2.5, 1.0, 1.0, math.pi)])
    fresh.set_appearance(light_scale=0.7, tint=(1.0, 0.9, 0.8), occluders=[(-2.0, 0.6)])
    together = fresh.observe_all()
    apart = [fresh.observe(i) for i in (3, 1, 0, 2)]  # another order: no state leaks from view to view
    assert together[0].sees == (1,) and 0 in together[1].sees
    for o in apart:
        t = together[o.robot]
        assert t.pose == o.pose and t.sees == o.sees
        assert np.array_equal(t.rgb, o.rgb) and np.array_equal(t.depth_m, o.depth_m)
    assert not together[0].rgb.flags.writeable
    with pytest.raises(SimulatorError, match=r"robots\[0\]\.pose: .* overlaps robot 1"):
        fresh.set_poses([Pose(-3.0, -1.0, 1.0, 0.0), Pose(-3.0, -0.8, 1.0, 0.0), *fresh.poses[2:]])
    assert fresh.poses[1] == apart[1].pose  # refused as a whole


def test_path_goes_through_the_door_and_follow_arrives(fresh):
    a, b = (-2.0, -1.0), (2.0, -1.0)
    path = fresh.path(a, b)
    assert np.allclose(path[0], a) and np.allclose(path[-1], b)
    assert fresh.free_space.is_free(path).all()
    assert path[:, 1].max() > DOOR_Y[0]  # it detours through the door
    length = float(np.hypot(*np.diff(path, axis=0).T).sum())
    # the shortest way is a -> door corner -> b; the grid path may only be a little longer
    corner = np.array([0.0, DOOR_Y[0] + 0.25 + 0.05])
    best = np.linalg.norm(corner - a) + np.linalg.norm(corner - b)
    assert best - 0.1 <= length <= best * 1.1
    fresh.robots[0].pose = Pose(*a, 1.0, 0.0)
    fresh.robots[1].pose = Pose(-3.5, -1.5, 1.0, 0.0)
    seen = list(fresh.follow(0, path, step_m=0.5))
    assert len(seen) >= math.ceil(length / 0.5)
    assert all(o.robot == 0 and fresh.free_space.is_free(np.array([[o.pose.x_m, o.pose.y_m]]))[0] for o in seen)
    end = fresh.robots[0].pose
    assert math.hypot(end.x_m - b[0], end.y_m - b[1]) < 1e-6


def test_path_refuses_points_outside_free_space(fresh):
    with pytest.raises(SimulatorError, match=r"b_xy: \(0\.000, -1\.000\) m is not in free space"):
        fresh.path((-2.0, -1.0), (0.0, -1.0))


def test_appearance_light_and_occluders(fresh):
    fresh.robots[0].pose = Pose(-3.0, -1.0, 1.0, 0.0)
    base = fresh.observe(0).rgb.astype(float).mean()
    fresh.set_appearance(light_scale=0.5)
    assert fresh.observe(0).rgb.astype(float).mean() < 0.8 * base
    fresh.set_appearance(occluders=[fresh.in_front(0, 1.5)])
    o = fresh.observe(0)
    assert o.depth_m[32, 32] == pytest.approx(1.5 - 0.22, abs=0.08)  # the person's body faces us
    res = fresh.step(0, "forward", 2.0)
    assert res.collided and res.obstacle == "occluder 0"
    with pytest.raises(SimulatorError, match="occluders"):
        fresh.set_appearance(occluders=[(0.0, -1.0)])  # inside the wall
    with pytest.raises(SimulatorError, match="moved"):
        fresh.set_appearance(moved=True)  # a scan has no furniture layout to move
    fresh.set_appearance()
    assert fresh.appearance.occluders == ()


def test_instance_ids_number_robots_by_their_index(scan_path):
    with Simulator(scan_path, camera=CAM, robots=3, seed=0, instance=True) as s:
        from covpr_sim.render.renderer import ROBOT_INSTANCE_BASE

        s.robots[0].pose = Pose(-3.0, -1.0, 1.0, 0.0)
        s.robots[2].pose = Pose(-1.0, -1.0, 1.0, math.pi)
        s.robots[1].pose = Pose(3.0, 1.0, 1.0, 0.0)
        ids0, ids2 = s.observe(0).instance_id, s.observe(2).instance_id
    assert (ids0 == ROBOT_INSTANCE_BASE + 2).any() and not (ids0 == ROBOT_INSTANCE_BASE + 1).any()
    assert (ids2 == ROBOT_INSTANCE_BASE + 0).any()


@pytest.mark.parametrize("call, needle", [
    (lambda s: s.step(0, "jump"), "action: expected one of forward, backward, turn_left, turn_right"),
    (lambda s: s.step(0, "forward", -1.0), "amount: expected a finite number >= 0"),
    (lambda s: s.observe(7), r"robot: expected an index in 0\.\.3, got 7"),
    (lambda s: s.place_random(0, 3), "rng: expected a numpy.random.Generator"),
    (lambda s: s.set_appearance(light_scale=0), "light_scale: expected a positive factor"),
    (lambda s: s.follow(0, [[1.0, 2.0, 3.0]]).__next__(), r"path: expected \(K, 2\)"),
])
def test_bad_requests_name_the_argument(fresh, call, needle):
    with pytest.raises(SimulatorError, match=needle):
        call(fresh)


def test_bad_scene_and_closed_simulator(scan_path):
    with pytest.raises(SimulatorError, match="scene: 'nowhere.glb' is neither a procedural family"):
        Simulator("nowhere.glb", camera=CAM)
    with pytest.raises(SimulatorError, match="scene: expected FAMILY:SEED"):
        Simulator("office:x", camera=CAM)
    s = Simulator(scan_path, camera=CAM, robots=1)
    s.close()
    s.close()  # idempotent
    with pytest.raises(SimulatorError, match="closed"):
        s.observe(0)


def test_procedural_scene_by_name(tmp_path):
    import scenes

    with Simulator("apartment:1", camera=CAM, robots=2, seed=0) as s:
        want = scenes.generate_layout(scenes.load_preset("apartment"), np.random.default_rng(1))
        assert s.scene.layout.to_json() == want.to_json()  # the building of `covpr-sim scene --seed 1`
        obs = s.observe_all()
        assert obs[0].rgb.shape == (64, 64, 3) and obs[0].depth_m.shape == (64, 64)
        a, b = s.poses
        path = s.path((a.x_m, a.y_m), (b.x_m, b.y_m))
        assert s.free_space.is_free(path).all()
        before = s.observe(0).rgb
        s.set_appearance(moved=True)
        assert s.free_space is not s.scene.free  # the moved furniture's free space is in force
        moved = [s.observe(i) for i in range(2)]
        s.set_appearance()
        assert np.array_equal(s.observe(0).rgb, before)
        assert all(m.rgb.shape == (64, 64, 3) for m in moved)


def test_scan_as_a_folder_of_parts_or_a_list_of_files_with_its_table_moved(tmp_path):
    from scan_meshes import parts_folder

    from covpr_sim.spec import AppearanceSpec

    folder = parts_folder(tmp_path / "living")  # Y-up OBJ parts: floor (textured), walls, a table
    moves = AppearanceSpec(move_shift_m=0.5)
    with Simulator(folder, camera=CAM, robots=2, seed=1, up_axis="y", appearance=moves) as a:
        files = sorted(str(p) for p in folder.glob("*.obj"))
        with Simulator(files, camera=CAM, robots=2, seed=1) as b:  # up axis found by "auto"
            assert np.array_equal(a.free_space.free, b.free_space.free)  # the same scene, whichever form
        a.set_poses([Pose(-2.0, -1.0, 1.0, math.atan2(1.5, 3.2)), Pose(-2.0, 1.2, 1.0, 0.0)])
        still = a.observe(0).rgb
        a.set_appearance(moved=True)  # the table (a separable object) moves; the free space follows it
        assert a.free_space is not a.scene.free
        assert not np.array_equal(a.observe(0).rgb, still)


def test_leaving_out_bodies_outside_the_view_changes_no_pixel(fresh):
    """render_view passes the renderer only the bodies that may be in view; all bodies drawn give the
    same pixels, at the frustum's edges (a robot swept from 30 to 90 degrees, hfov/2 = 45) and at random."""
    from covpr_sim.render.view import bodies_in_view, render_view

    def same(poses, k):
        full = fresh.renderer.render(poses[k], robots=[p for j, p in enumerate(poses) if j != k])
        cut = render_view(fresh.renderer, poses, k)
        return np.array_equal(full.rgb, cut.rgb) and np.array_equal(full.depth_m, cut.depth_m)

    ego, far = Pose(-2.5, -1.0, 1.0, 0.0), list(fresh.poses[2:])
    left_out = 0
    for deg in np.arange(30.0, 90.1, 2.5):
        t = math.radians(deg)
        other = Pose(-2.5 + 1.2 * math.cos(t), -1.0 + 1.2 * math.sin(t), 1.0, 0.0)
        poses = [ego, other, *far]
        assert same(poses, 0), deg
        left_out += 1 not in bodies_in_view(fresh.renderer, poses, 0)
    assert left_out > 0  # the sweep does leave bodies out
    rng = np.random.default_rng(11)
    for _ in range(8):
        for i in range(4):
            fresh.place_random(i, rng)
        assert all(same(fresh.poses, k) for k in range(4))
