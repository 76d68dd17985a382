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
    python benchmarks/generate_throughput.py --env "BENCH_GIL_SWITCH_S=0.005;BENCH_GIL_SWITCH_S=0.0002" [--rounds 3]

``--stages`` times each stage in wall and CPU seconds, and the bare renderer on the same frames.
``--env`` runs the generator (fresh processes, ``--workers``' first count) under each environment in turn
(``;`` between variants, spaces between ``KEY=VALUE`` settings), round after round, and reports each one's
rate against the first, with a 95 % bootstrap interval over rounds, and whether the trees are
byte-identical. ``BENCH_GIL_SWITCH_S`` sets the run's GIL switch interval (a serial run has the encoder
and lookahead threads beside the rendering one); ``LP_NUM_THREADS`` is Mesa's.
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    add_result_args,
    machine_info,
    markdown_table,
    rate_ratio,
    with_interval,
    write_results_json,
)

REPO = Path(__file__).resolve().parents[1]


def run_generate(spec: str, out: Path, workers: int, overrides: list[str], src: Path = REPO,
                 env: dict[str, str] | None = None) -> tuple[float, float]:
    """(wall seconds, peak RSS MiB of the largest process) of one generate run in a fresh process, with the
    code of the source tree ``src`` and ``env`` added to the environment (``BENCH_GIL_SWITCH_S``: the
    child's ``sys.setswitchinterval``, seconds)."""
    cmd = [sys.executable, "-c", _CHILD, spec, str(out), str(workers), *overrides]
    env = {**os.environ, "PYTHONPATH": str(src), **(env or {})}
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=src, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(proc.stderr)
    return wall, float(proc.stdout.strip().splitlines()[-1])


# The child reports the largest RSS of itself and its (waited-for) workers.
_CHILD = """
import os, resource, sys
if "BENCH_GIL_SWITCH_S" in os.environ:
    sys.setswitchinterval(float(os.environ["BENCH_GIL_SWITCH_S"]))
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


def bare_rate(root: Path, cpu: list[float] | None = None) -> tuple[int, float]:
    """(frames, frames per second) rendering every pose of the dataset with bare Renderers (the generator's
    renderer settings, portal culling included; also used by generate_ray_throughput.py). ``cpu``: a list
    the loop's CPU seconds (this thread) are appended to."""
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
                t, c = time.perf_counter(), time.thread_time()
                for p in poses:
                    r.render(p, depth=spec.depth)
                seconds += time.perf_counter() - t
                if cpu is not None:
                    cpu.append(time.thread_time() - c)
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
    ("covpr_sim.generate", "_encode_and_write", "PNG encoding + file writes (encoder thread)"),
]


def stage_times(spec_path: str, sets: list[str]) -> tuple[float, float, list[tuple[str, float, float, int]]]:
    """(wall s, process CPU s, [(stage, wall s, CPU s, calls)]) of one serial generation in this process,
    with timers wrapped around the STAGES functions. CPU is the calling thread's (``time.thread_time``), so
    a stage on the lookahead or encoder thread counts where it runs, and other tenants of a shared machine
    do not inflate it."""
    import functools
    import importlib

    from covpr_sim.generate import generate
    from covpr_sim.spec import load_spec

    def owner_of(mod_name: str, path: str) -> tuple[object, str]:
        owner = importlib.import_module(mod_name)
        *outer, attr = path.split(".")
        for name in outer:
            owner = getattr(owner, name)
        return owner, attr

    spent: dict[str, list[float]] = {}
    originals = []
    for mod_name, path, label in STAGES:
        owner, attr = owner_of(mod_name, path)
        fn = getattr(owner, attr)
        originals.append((owner, attr, fn))
        cell = spent.setdefault(label, [0.0, 0.0, 0])

        @functools.wraps(fn)
        def timed(*a, _fn=fn, _cell=cell, **kw):
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                return _fn(*a, **kw)
            finally:
                _cell[0] += time.perf_counter() - t0
                _cell[1] += time.thread_time() - c0
                _cell[2] += 1
        setattr(owner, attr, timed)
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        generate(load_spec(spec_path, sets), Path(tmp) / "d", workers=1, progress=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        for owner, attr, fn in originals:  # the bare frames are rendered untimed
            setattr(owner, attr, fn)
        bare_cpu: list[float] = []
        frames, fps = bare_rate(Path(tmp) / "d", bare_cpu)
    stages = [(label, *spent[label][:2], int(spent[label][2])) for _, _, label in STAGES]
    return wall, cpu, stages + [("bare renderer, same frames (not part of the run)", frames / fps, sum(bare_cpu),
                                 frames)]


def env_rounds(spec: str, sets: list[str], workers: int, variants: list[str], rounds: int) -> tuple:
    """Run the generator once per variant (``KEY=VALUE KEY=VALUE`` environment settings) in each of
    ``rounds`` rounds, fresh processes; print each variant's rate against the first's with a 95 % bootstrap
    interval over rounds. Returns (rates, ratios, trees byte-identical)."""
    from covpr_sim.records import read_manifest

    envs = {v: dict(kv.split("=", 1) for kv in v.split()) for v in variants}
    runs: dict[str, list[tuple[int, float]]] = {v: [] for v in variants}
    digests = set()
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for k, v in enumerate(variants):
                out = Path(tmp) / f"r{r}_v{k}"
                wall, _ = run_generate(spec, out, workers, sets, env=envs[v])
                runs[v].append((sum(c["images"] for c in read_manifest(out).counts.values()), wall))
                digests.add(tree_sha(out))
                shutil.rmtree(out)
    t = {v: np.array(rows, dtype=np.float64) for v, rows in runs.items()}
    rates = {f"images_s[{v}]": float(t[v][:, 0].sum() / t[v][:, 1].sum()) for v in variants}
    ratios, rows = {}, []
    for v in variants:
        est = rate_ratio(t[v], t[variants[0]])
        if v != variants[0]:
            name = f"[{v}]_vs_[{variants[0]}]"
            ratios[name], ratios[f"{name}_lo"], ratios[f"{name}_hi"] = est
        rows.append([v, workers, " / ".join(f"{w:.1f}" for _, w in runs[v]), rates[f"images_s[{v}]"], with_interval(est)])
    print(f"spec: {spec} {' '.join(sets)}; machine: {machine_info()}; load average {os.getloadavg()[0]:.1f}; "
          f"{rounds} rounds, the variants in turn in each round")
    print(markdown_table(["environment", "workers", "wall s per round", "images/s",
                          "rate vs the first [95 % interval over rounds]"], rows))
    print(f"all generated trees byte-identical: {len(digests) == 1}")
    return rates, ratios, len(digests) == 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default=str(REPO / "datasets" / "gibson_like.toml"))
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="spec override (repeatable)")
    ap.add_argument("--half", action="store_true", help="also run half the queries, to show memory does not grow")
    ap.add_argument("--compare-src", default=None, metavar="DIR", help="also time this source tree's generator")
    ap.add_argument("--stages", action="store_true", help="only: where a serial run's time goes, by stage")
    ap.add_argument("--env", default=None, metavar="K=V ...;K=V ...",
                    help="only: compare the generator under these environments, the first is the reference")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of --env")
    add_result_args(ap)
    args = ap.parse_args()
    sets = list(args.set)
    if args.quick:
        sets = ["scenes.train=1", "scenes.val=0", "scenes.test=1", "queries.train=20", "queries.test=20", *sets]
    if args.stages:
        wall, cpu, stages = stage_times(args.spec, sets)
        print(f"spec: {args.spec} {' '.join(sets)}; machine: {machine_info()}; load average "
              f"{os.getloadavg()[0]:.1f}; one worker, in-process, {wall:.1f} s wall, {cpu:.1f} s CPU (all threads)")
        print(markdown_table(["stage", "wall s", "CPU s", "calls", "% of wall", "% of CPU"],
                             [[label, sec, c, n, f"{100 * sec / wall:.0f}%", f"{100 * c / cpu:.0f}%"]
                              for label, sec, c, n in stages]))
        write_results_json(args.json, "generate_stages",
                           {"wall_s": wall, "cpu_s": cpu, **{f"{label.strip()}_s": sec for label, sec, _, _ in stages},
                            **{f"{label.strip()}_cpu_s": c for label, _, c, _ in stages}}, {})
        return
    if args.env:
        variants = [v.strip() for v in args.env.split(";")]
        bad = [kv for v in variants for kv in v.split() if "=" not in kv]
        if bad or not all(variants):
            ap.error(f"--env: expected 'KEY=VALUE ...' variants separated by ';', got {args.env!r}")
        workers = int(args.workers.split(",")[0])
        rates, ratios, same = env_rounds(args.spec, sets, workers, variants, args.rounds)
        write_results_json(args.json, "generate_env", rates, ratios, spec=args.spec, overrides=sets,
                           workers=workers, rounds=args.rounds, trees_identical=same)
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
