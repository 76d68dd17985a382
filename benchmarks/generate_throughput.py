"""Dataset generation throughput: wall time, images per second and peak memory of ``covpr-sim generate``
with 1 and 2 workers, against the bare renderer on the same scenes and poses in the same run.

The bare rate renders every pose of the finished dataset (database frames, then every agent of every
query group) with one Renderer per scene and nothing else: no placement, no appearance change, no PNG
encoding, no checksums. "generator / bare" is the fraction of the bare rate the whole generator keeps.
Peak memory is the largest resident set of any one process (the main process or a worker).

``--compare-src DIR`` also runs the generator from another source tree (for example ``git archive main``
unpacked into DIR) in the same run, and checks that both trees are byte-identical. ``--quick``: 2 scenes,
40 query groups, 1 and 2 workers.

    python benchmarks/generate_throughput.py [--spec datasets/gibson_like.toml] [--workers 1,2] [--set k=v]
        [--quick] [--json PATH] [--compare-src DIR]
    python benchmarks/generate_throughput.py --stages   # where one serial run's time goes, by stage
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_result_args, machine_info, markdown_table, write_results_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def run_generate(spec: str, out: Path, workers: int, overrides: list[str], src: Path = REPO) -> tuple[float, float]:
    """(wall seconds, peak RSS MiB of the largest process) of one generate run in a fresh process, with the
    code of the source tree ``src``."""
    cmd = [sys.executable, "-c", _CHILD, spec, str(out), str(workers), *overrides]
    env = {**os.environ, "PYTHONPATH": str(src)}
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=src, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(proc.stderr)
    return wall, float(proc.stdout.strip().splitlines()[-1])


# The child reports the largest RSS of itself and its (waited-for) workers.
_CHILD = """
import resource, sys
from covpr_sim.generate import generate
from covpr_sim.spec import load_spec
spec, out, workers, *sets = sys.argv[1:]
generate(load_spec(spec, sets), out, workers=int(workers), progress=False)
rss = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
print(rss / 1024.0)
"""


def tree_sha(root: Path) -> str:
    """One sha256 over every file's relative path and bytes (byte-identity of two dataset trees)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def bare_rate(root: Path) -> tuple[int, float]:
    """(frames, frames per second) rendering every pose of the dataset with bare Renderers (the generator's
    renderer settings, portal culling included; also used by generate_ray_throughput.py)."""
    from covpr_sim.generate import _robot_body
    from covpr_sim.records import read_manifest, read_split
    from covpr_sim.render.renderer import Renderer, point_lights
    from covpr_sim.scene_asset import build_scene_asset
    from covpr_sim.spec import spec_from_data

    m = read_manifest(root)
    spec = spec_from_data(dict(m.spec))
    frames, seconds, index = 0, 0.0, 0
    for split, scene_ids in m.splits.items():
        db, qs = read_split(root, split)
        for sid in scene_ids:
            asset = build_scene_asset(spec, sid, index)
            index += 1
            poses = [f.pose for f in db if f.scene_id == sid] + [a.pose for g in qs if g.scene_id == sid for a in g.agents]
            lights = point_lights(asset.lights)
            with Renderer(asset.mesh, spec.camera.intrinsics, lights=lights, robot_body=_robot_body(spec),
                          camera_height_m=spec.camera.height_m, double_sided=asset.double_sided,
                          cells=asset.cells) as r:
                r.render(poses[0])
                t = time.perf_counter()
                for p in poses:
                    r.render(p, depth=spec.depth)
                seconds += time.perf_counter() - t
            frames += len(poses)
    return frames, frames / seconds


# (module, attribute path, label): the stages timed by --stages; nested ones are shares of their parent
STAGES = [
    ("covpr_sim.generate", "run_scene_unit", "scene units (build, write scene files, database poses)"),
    ("covpr_sim.scene_asset", "build_scene_asset", "  build layout + mesh + free space"),
    ("covpr_sim.scene_asset", "moved_variant", "  build the moved-furniture variant"),
    ("covpr_sim.scene_asset", "write_scene_files", "  write scene.json / scene.glb / free_space.npz"),
    ("covpr_sim.generate", "run_render_unit", "render units"),
    ("covpr_sim.generate", "_scene_runtime", "  renderer + GL upload + placer (per unit, cached)"),
    ("covpr_sim.render.renderer", "Renderer.render", "  Renderer.render (every frame)"),
    ("covpr_sim.placement.queries", "GroupPlacer.place", "  query placement, renders included"),
    ("scenes.free_space", "OccupancyGrid.geodesic_from", "    path distances"),
    ("covpr_sim.generate", "_ImageFiles.drain", "  waiting for the PNG encoder thread"),
]


def stage_times(spec_path: str, sets: list[str]) -> tuple[float, list[tuple[str, float, int]]]:
    """(wall s, [(stage, seconds, calls)]) of one serial generation in this process, with timers wrapped
    around the STAGES functions (wall time, so a stage on the lookahead thread counts where it runs)."""
    import functools
    import importlib

    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    spent: dict[str, list[float]] = {}
    for mod_name, path, label in STAGES:
        owner = importlib.import_module(mod_name)
        *outer, attr = path.split(".")
        for name in outer:
            owner = getattr(owner, name)
        fn = getattr(owner, attr)
        cell = spent.setdefault(label, [0.0, 0])

        @functools.wraps(fn)
        def timed(*a, _fn=fn, _cell=cell, **kw):
            t0 = time.perf_counter()
            try:
                return _fn(*a, **kw)
            finally:
                _cell[0] += time.perf_counter() - t0
                _cell[1] += 1
        setattr(owner, attr, timed)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate(load_spec(spec_path, sets), Path(tmp) / "d", workers=1, progress=False)
        wall = time.perf_counter() - t0
    return wall, [(label, spent[label][0], int(spent[label][1])) for _, _, label in STAGES]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default=str(REPO / "datasets" / "gibson_like.toml"))
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="spec override (repeatable)")
    ap.add_argument("--half", action="store_true", help="also run half the queries, to show memory does not grow")
    ap.add_argument("--compare-src", default=None, metavar="DIR", help="also time this source tree's generator")
    ap.add_argument("--stages", action="store_true", help="only: where a serial run's time goes, by stage")
    add_result_args(ap)
    args = ap.parse_args()
    sets = list(args.set)
    if args.quick:
        sets = ["scenes.train=1", "scenes.val=0", "scenes.test=1", "queries.train=20", "queries.test=20", *sets]
    if args.stages:
        wall, stages = stage_times(args.spec, sets)
        print(f"spec: {args.spec} {' '.join(sets)}; machine: {machine_info()}; one worker, in-process, {wall:.1f} s")
        print(markdown_table(["stage", "seconds", "calls", "% of wall"],
                             [[label, sec, n, f"{100 * sec / wall:.0f}%"] for label, sec, n in stages]))
        write_results_json(args.json, "generate_stages", {"wall_s": wall, **{f"{label.strip()}_s": sec
                                                                              for label, sec, _ in stages}}, {})
        return
    sources = [("this tree", REPO)] + ([("compare", Path(args.compare_src).resolve())] if args.compare_src else [])
    rows, rates, digests = [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        bare = None
        sizes = [("full", [])]
        if args.half:
            from covpr_sim.spec import load_spec

            s = load_spec(args.spec, sets)
            sizes.append(("half", [f"queries.train={s.queries.train // 2}", f"queries.test={s.queries.test // 2}"]))
        for label, extra in sizes:
            for w in [int(x) for x in args.workers.split(",")]:
                for name, src in sources:  # the two trees back to back, for a fair comparison
                    out = Path(tmp) / f"{label}_w{w}_{name.replace(' ', '_')}"
                    wall, rss = run_generate(args.spec, out, w, sets + extra, src)
                    from covpr_sim.records import read_manifest

                    images = sum(c["images"] for c in read_manifest(out).counts.values())
                    if bare is None:
                        bare = bare_rate(out)
                    digests[(label, w, name)] = tree_sha(out)
                    rows.append([label, name, w, images, wall, images / wall, rss])
                    if label == "full":
                        key = "" if name == "this tree" else "_compare"
                        rates[f"generate_wall_s_{w}w{key}"], rates[f"generate_images_s_{w}w{key}"] = wall, images / wall
                    shutil.rmtree(out)
    frames, fps = bare
    rates["bare_render_fps"] = fps
    print(f"\nspec: {args.spec} {' '.join(sets)}; machine: {machine_info()}; load average {os.getloadavg()[0]:.1f} "
          "(shared machine: compare rows of this run only)")
    print(f"bare renderer on the same scenes and poses: {frames} frames at {fps:.1f} frames/s (one process)\n")
    print(markdown_table(["size", "code", "workers", "images", "wall s", "images/s", "peak RSS MiB"], rows))
    ratios = {}
    if "generate_images_s_1w" in rates:
        ratios["generator_vs_bare"] = rates["generate_images_s_1w"] / fps
    for w in [int(x) for x in args.workers.split(",")]:
        if f"generate_wall_s_{w}w_compare" in rates:
            ratios[f"speedup_vs_compare_{w}w"] = rates[f"generate_wall_s_{w}w_compare"] / rates[f"generate_wall_s_{w}w"]
    identical = len(set(digests.values())) == 1
    print("\n" + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    print(f"all generated trees byte-identical: {identical}")
    write_results_json(args.json, "generate_throughput", rates, ratios, spec=args.spec, overrides=sets,
                       trees_identical=identical)


if __name__ == "__main__":
    main()
