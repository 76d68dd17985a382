"""Three robots drive through an office along geodesic paths; each robot's views become an animated GIF
(or MP4) beside a top-down map with every robot's trace.

    python examples/team_drive.py --out out/team_drive            # office seed 3, 3 robots, 128 px
    python examples/team_drive.py --tiny --out /tmp/team_drive    # seconds: 48 px, a few steps

Writes ``robot<i>.gif`` (or ``.mp4``) per robot and ``trace.png`` (the map at the end). Uses only the
public API: ``Simulator``, ``path``, ``follow``, ``observe`` and the scene's free space. Bad input (an unknown
scene, a scan that is no interior) and a file that cannot be written are one line ``error: ...`` on stderr
and exit code 2, as with the project's commands.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from covpr_sim.errors import UsageError

ROBOT_COLOURS = ((230, 60, 40), (40, 120, 230), (30, 170, 60), (200, 150, 20), (150, 60, 200))  # RGB


def far_goal(sim, i: int, rng: np.random.Generator, min_m: float) -> tuple[float, float]:
    """A random free point at least ``min_m`` (path length) from robot i, or the farthest of 50 tries."""
    p = sim.robots[i].pose
    free = sim.free_space.free_xy()
    dist = sim.free_space.geodesic_from((p.x_m, p.y_m))
    best, best_d = None, -1.0
    for xy in free[rng.choice(len(free), size=min(50, len(free)), replace=False)]:
        rc = sim.free_space.world_to_cell(xy[None])[0]
        d = float(dist[rc[0], rc[1]])
        if np.isfinite(d) and d > best_d:
            best, best_d = xy, d
        if d >= min_m:
            break
    return float(best[0]), float(best[1])


def draw_map(base, td, traces, poses, me: int, height: int) -> np.ndarray:
    """The top-down map with every trace (robot ``me`` drawn thicker), scaled to ``height`` pixels."""
    img = base.copy()
    for k, (trace, pose) in enumerate(zip(traces, poses, strict=True)):
        col = ROBOT_COLOURS[k % len(ROBOT_COLOURS)]
        pts = np.round(td.world_to_px(np.array(trace))).astype(np.int32)
        cv2.polylines(img, [pts], False, col, 3 if k == me else 1, cv2.LINE_AA)
        u, v = pts[-1]
        cv2.circle(img, (int(u), int(v)), 6 if k == me else 4, col, -1, cv2.LINE_AA)
        tip = np.array([u + 12 * np.cos(pose.yaw_rad), v - 12 * np.sin(pose.yaw_rad)]).astype(int)
        cv2.line(img, (int(u), int(v)), tuple(int(t) for t in tip), col, 2, cv2.LINE_AA)
    scale = height / img.shape[0]
    return cv2.resize(img, (max(1, round(img.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)


def frame(view: np.ndarray, mapimg: np.ndarray, label: str) -> np.ndarray:
    out = np.concatenate([view, mapimg], axis=1)
    scale = view.shape[0] / 360
    cv2.putText(out, label, (3, 3 + int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """Animated GIF through OpenCV's animation writer, or MP4 (mp4v); frames are RGB."""
    bgr = [np.ascontiguousarray(f[..., ::-1]) for f in frames]
    if path.suffix == ".gif":
        if not hasattr(cv2, "imwriteanimation"):
            raise UsageError("--format gif needs OpenCV >= 4.11 (cv2.imwriteanimation); use --format mp4")
        anim = cv2.Animation()
        anim.frames, anim.durations = bgr, [int(1000 / fps)] * len(bgr)
        if not cv2.imwriteanimation(str(path), anim):
            raise UsageError(f"--out: could not write {path}")
        return
    h, w = bgr[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not out.isOpened():
        raise UsageError(f"--format mp4: OpenCV cannot write MP4 here ({path}); use --format gif")
    for f in bgr:
        out.write(f)
    out.release()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="office:3", help="what Simulator(scene) takes (FAMILY:SEED or a scan)")
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--size", type=int, default=128, help="image side, pixels")
    ap.add_argument("--steps", type=int, default=80, help="most steps per robot")
    ap.add_argument("--step-m", type=float, default=0.3, help="drive per step, metres")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--format", choices=("gif", "mp4"), default="gif")
    ap.add_argument("--tiny", action="store_true", help="48 px and at most 6 steps (for a quick check)")
    ap.add_argument("--out", required=True, help="output folder")
    args = ap.parse_args(argv)
    if args.tiny:
        args.size, args.steps = 48, min(args.steps, 6)
    from covpr_sim.cli import INPUT_ERRORS, error_line  # SimulatorError is a UsageError

    try:
        return drive(args)
    except INPUT_ERRORS as e:  # bad input: one line, exit 2, as the project's commands do
        print(f"error: {error_line(e)}", file=sys.stderr)
        return 2


def drive(args: argparse.Namespace) -> int:
    from covpr_sim import Simulator
    from covpr_sim.records import CameraIntrinsics
    from scenes import render_topdown

    out = Path(args.out)
    rng = np.random.default_rng(args.seed)
    sim = Simulator(args.scene, camera=CameraIntrinsics(args.size, args.size, 90.0), robots=args.robots,
                    seed=args.seed)
    out.mkdir(parents=True, exist_ok=True)
    with sim:
        td = render_topdown(sim.scene.layout, sim.free_space)
        # each robot follows a geodesic path to a far goal; all advance one step per tick
        walks = []
        for i in range(sim.num_robots):
            p = sim.robots[i].pose
            path = sim.path((p.x_m, p.y_m), far_goal(sim, i, rng, min_m=args.steps * args.step_m))
            walks.append(sim.follow(i, path, step_m=args.step_m))
        traces = [[(p.x_m, p.y_m)] for p in sim.poses]
        views: list[list] = [[] for _ in range(sim.num_robots)]
        frames: list[list[np.ndarray]] = [[] for _ in range(sim.num_robots)]
        for _ in range(args.steps):
            moved = False
            for i, walk in enumerate(walks):
                # a view is taken right after its robot's step; a robot that has arrived (or is blocked by
                # another) looks again, so the others still move in its view
                obs = next(walk, None)
                if obs is None:
                    obs = sim.observe(i)
                else:
                    traces[i].append((obs.pose.x_m, obs.pose.y_m))
                    moved = True
                views[i].append(obs)
            poses = sim.poses
            for i in range(sim.num_robots):
                o = views[i][-1]
                sees = ",".join(map(str, o.sees)) or "-"
                frames[i].append(frame(o.rgb, draw_map(td.image, td, traces, poses, i, args.size),
                                       f"robot {i} sees {sees}"))
            if not moved:
                break
        for i, fr in enumerate(frames):
            write_video(out / f"robot{i}.{args.format}", fr, fps=5)
        trace = draw_map(td.image, td, traces, sim.poses, -1, td.image.shape[0])
        if not cv2.imwrite(str(out / "trace.png"), np.ascontiguousarray(trace[..., ::-1])):
            raise UsageError(f"--out: could not write {out / 'trace.png'}")
        metres = [float(np.hypot(*np.diff(np.array(t), axis=0).T).sum()) for t in traces]
    print(f"wrote {out}: {len(frames)} robots x {len(frames[0])} frames ({args.format}), driven "
          + ", ".join(f"{m:.1f}" for m in metres) + " m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
