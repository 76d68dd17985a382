"""A custom query set built from Python and written in the dataset format, so every covpr tool reads it.

The rule here (change it to yours): a database robot tours the building along geodesic paths; each query
group is an ego robot near the tour and two collaborators 1 to 3 m from it, kept only when the ego sees
at least one of them. Files go through the dataset writer (``covpr_sim.writer``): scene files, images,
JSON-lines records, and the manifest last, so ``covpr-sim validate OUT`` accepts the result.

    python examples/custom_queries.py --out out/custom            # apartment seed 0, 128 px, 20 groups
    python examples/custom_queries.py --tiny --out /tmp/custom    # seconds: 48 px, 3 groups
    python examples/custom_queries.py --scene my_scan.glb --out out/custom_scan   # a scan (file or folder)

Bad input (an unknown scene, a scan that is no interior, a non-empty --out) is one line ``error: ...`` on
stderr and exit code 2, as with the project's commands.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

TEAM = 3
DISTANCE_M = (1.0, 3.0)
POSITIVE_RADIUS_M = 1.5


def tour(sim, rng: np.random.Generator, frames: int, step_m: float) -> list:
    """Robot 0's observations along geodesic paths between random free goals (the database)."""
    free = sim.free_space.free_xy()
    seen = []
    for _ in range(100 * frames):  # a leg can end early when another robot stands in the way
        if len(seen) == frames:
            break
        p = sim.robots[0].pose
        goal = free[rng.integers(len(free))]
        for obs in sim.follow(0, sim.path((p.x_m, p.y_m), goal), step_m=step_m):
            seen.append(obs)
            if len(seen) == frames:
                break
    return seen


def place_group(sim, rng: np.random.Generator, db_xy: np.ndarray, tries: int = 200):
    """Poses (ego first) meeting the rule, and the team's observations; None after ``tries`` attempts."""
    for _ in range(tries):
        ego = sim.place_random(0, rng)
        if np.hypot(*(db_xy - (ego.x_m, ego.y_m)).T).min() > POSITIVE_RADIUS_M:
            continue  # the ego needs a database image near it
        ok = True
        for i in range(1, TEAM):
            for _ in range(50):
                p = sim.place_random(i, rng)
                if DISTANCE_M[0] <= math.hypot(p.x_m - ego.x_m, p.y_m - ego.y_m) <= DISTANCE_M[1]:
                    break
            else:
                ok = False
        if not ok:
            continue
        obs = sim.observe_all()
        if obs[0].sees:  # the rule: the ego sees at least one collaborator
            return obs
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="apartment:0",
                    help="FAMILY:SEED (a procedural scene) or a scan: a mesh file or a folder of parts")
    ap.add_argument("--size", type=int, default=128, help="image side, pixels")
    ap.add_argument("--groups", type=int, default=20, help="query groups")
    ap.add_argument("--database", type=int, default=60, help="database frames along the tour")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tiny", action="store_true", help="48 px, 3 groups, 12 database frames")
    ap.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    args = ap.parse_args(argv)
    if args.tiny:
        args.size, args.groups, args.database = 48, 3, 12
    from covpr_sim.cli import INPUT_ERRORS, error_line  # SimulatorError is a UsageError

    try:
        return build(args)
    except INPUT_ERRORS as e:  # bad input: one line, exit 2, as the project's commands do
        print(f"error: {error_line(e)}", file=sys.stderr)
        return 2


def build(args: argparse.Namespace) -> int:
    from covpr_sim import Simulator, __version__
    from covpr_sim.imageio import encode_depth_png, encode_rgb_png
    from covpr_sim.placement.visibility import overlap_fraction
    from covpr_sim.records import (
        DATABASE_DEPTH,
        DATABASE_RGB,
        QUERY_DEPTH,
        QUERY_RGB,
        CameraIntrinsics,
        Frame,
        QueryGroup,
    )
    from covpr_sim.scene_asset import write_scene_files
    from covpr_sim.spec import CameraSpec, DatabaseSpec, DatasetSpec, QueriesSpec, RobotsSpec, ScenesSpec
    from covpr_sim.validate import validate
    from covpr_sim.writer import finish, prepare_output, write_bytes
    from scenes import FAMILIES

    family = args.scene.partition(":")[0]
    # The manifest records a spec: here it describes the format (camera, team, radii) that readers and
    # `validate` check; the data themselves come from this script, named in `name`. A scan is named by its
    # file or folder name only, so no machine path enters the manifest.
    scan = family not in FAMILIES
    scenes_spec = (ScenesSpec(family="mesh", train=0, test=1, meshes=(Path(args.scene).name,)) if scan
                   else ScenesSpec(family=family, train=0, test=1))
    spec = DatasetSpec(
        name="custom_queries", seed=args.seed, depth=True,
        scenes=scenes_spec,
        camera=CameraSpec(width=args.size, height=args.size, hfov_deg=90.0, height_m=1.0),
        robots=RobotsSpec(team_size=(TEAM,), radius_m=0.25),
        database=DatabaseSpec(mode="trajectory", spacing_m=0.5),
        queries=QueriesSpec(train=0, test=args.groups, distance_m=DISTANCE_M, positive_radius_m=POSITIVE_RADIUS_M,
                            visibility="any"),
    )
    out = Path(args.out)
    rng = np.random.default_rng(args.seed)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):  # before minutes of loading a scan
        prepare_output(out, spec.sha256(), resume=False)  # refuses it, naming --out
    sim = Simulator(args.scene, camera=CameraIntrinsics(args.size, args.size, 90.0), robots=TEAM,
                    seed=args.seed, camera_height_m=spec.camera.height_m, robot_radius_m=spec.robots.radius_m)
    files: dict[str, str] = {}
    sid = sim.scene.scene_id
    with sim:
        prepare_output(out, spec.sha256(), resume=False)  # the scene loaded: only now create the folder
        write_scene_files(sim.scene, out, files)
        frames = []
        for k, obs in enumerate(tour(sim, rng, args.database, spec.database.spacing_m)):
            fid = f"{sid}_d{k:05d}"
            rgb = DATABASE_RGB.format(split="test", scene_id=sid, frame_id=fid)
            depth = DATABASE_DEPTH.format(split="test", scene_id=sid, frame_id=fid)
            write_bytes(out, rgb, encode_rgb_png(obs.rgb), files)
            write_bytes(out, depth, encode_depth_png(obs.depth_m), files)
            frames.append(Frame(fid, sid, 0, obs.pose, rgb, depth))
        db_xy = np.array([[f.pose.x_m, f.pose.y_m] for f in frames])
        groups = []
        for q in range(args.groups):
            obs = place_group(sim, rng, db_xy)
            if obs is None:
                print(f"error: scene {sid} has no placement for group {q} under this rule", file=sys.stderr)
                return 1
            qid = f"{sid}_q{q:05d}"
            agents = []
            for k, o in enumerate(obs):
                rgb = QUERY_RGB.format(split="test", scene_id=sid, query_id=qid, agent=k)
                depth = QUERY_DEPTH.format(split="test", scene_id=sid, query_id=qid, agent=k)
                write_bytes(out, rgb, encode_rgb_png(o.rgb), files)
                write_bytes(out, depth, encode_depth_png(o.depth_m), files)
                agents.append(Frame(f"{qid}_a{k}", sid, k, o.pose, rgb, depth))
            ego = obs[0].pose
            groups.append(QueryGroup(
                qid, sid, tuple(agents),
                distance_m=tuple(round(math.hypot(o.pose.x_m - ego.x_m, o.pose.y_m - ego.y_m), 6) for o in obs[1:]),
                geodesic_m=tuple(round(sim.free_space.geodesic_between((ego.x_m, ego.y_m), (o.pose.x_m, o.pose.y_m)), 6)
                                 for o in obs[1:]),
                sees=tuple(tuple(j in o.sees for j in range(TEAM)) for o in obs),
                overlap=tuple(overlap_fraction(ego, obs[0].depth_m, o.pose, o.depth_m, sim.camera) for o in obs[1:]),
                condition={"team_size": TEAM, "rule": "ego sees a collaborator"}))
    finish(out, name=spec.name, code_version=__version__, spec=spec.to_data(), spec_sha=spec.sha256(), seed=args.seed,
           splits={"test": (sid,)}, database={"test": frames}, queries={"test": groups}, files=files)
    problems = validate(out)
    for p in problems:
        print(p, file=sys.stderr)
    print(f"wrote {out}: {len(frames)} database frames, {len(groups)} query groups of {TEAM} in {sid}; "
          f"validate: {'ok' if not problems else f'{len(problems)} problems'}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
