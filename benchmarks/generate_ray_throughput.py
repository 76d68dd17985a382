"""Scale-out measurement of docs/scale.md (``--ray``: ``--executor ray`` against ``--workers N``), kept apart
from generate_throughput.py. Dataset generation throughput: wall time, images per second and peak memory of ``covpr-sim generate``
with 1 and 2 workers, against the bare renderer on the same scenes and poses in the same run.

The bare rate renders every pose of the finished dataset (database frames, then every agent of every
query group) with one Renderer per scene and nothing else: no placement, no appearance change, no PNG
encoding, no checksums. "generator / bare" is the fraction of the bare rate the whole generator keeps.
Peak memory is the largest resident set of any one process (the main process or a worker).
``--ray`` adds ``--executor ray`` on a local Ray cluster of as many CPUs as the largest ``--workers`` (its
peak memory is the driver's only; the cluster start-up time is reported apart and excluded in "images/s").

    python benchmarks/generate_ray_throughput.py [--spec datasets/gibson_like.toml] [--workers 1,2] [--ray] [--set k=v]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, markdown_table  # noqa: E402
from generate_throughput import bare_rate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def run_generate(spec: str, out: Path, workers: int, overrides: list[str], executor: str = "local"
                 ) -> tuple[float, float, float]:
    """(wall seconds, peak RSS MiB of the largest process, Ray start-up seconds) of one generate run in a
    fresh process."""
    cmd = [sys.executable, "-c", _CHILD, spec, str(out), str(workers), executor, *overrides]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(proc.stderr)
    startup, rss = proc.stdout.strip().splitlines()[-1].split()
    return wall, float(rss), float(startup)


# The child reports the Ray start-up time and the largest RSS of itself and its (waited-for) workers.
_CHILD = """
import resource, sys, time
from covpr_sim.generate import generate
from covpr_sim.spec import load_spec
spec, out, workers, executor, *sets = sys.argv[1:]
t = time.perf_counter()
if executor == "ray":
    from covpr_sim.executors import start_ray
    start_ray(num_cpus=int(workers))  # generate joins this cluster
startup = time.perf_counter() - t
generate(load_spec(spec, sets), out, workers=int(workers), progress=False, executor=executor)
rss = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
print(startup, rss / 1024.0)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default=str(REPO / "datasets" / "gibson_like.toml"))
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="spec override (repeatable)")
    ap.add_argument("--half", action="store_true", help="also run half the queries, to show memory does not grow")
    ap.add_argument("--ray", action="store_true", help="also --executor ray with the largest --workers count")
    ap.add_argument("--rounds", type=int, default=1, help="alternate the runs this many times; median wall time")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        bare = None
        sizes = [("full", [])]
        if args.half:
            from covpr_sim.spec import load_spec

            s = load_spec(args.spec, args.set)
            sizes.append(("half", [f"queries.train={s.queries.train // 2}", f"queries.test={s.queries.test // 2}"]))
        widths = [int(x) for x in args.workers.split(",")]
        runs = [("local", w) for w in widths] + ([("ray", max(widths))] if args.ray else [])
        for label, extra in sizes:
            got: dict[tuple[str, int], list[tuple[float, float, float]]] = {run: [] for run in runs}
            for r in range(args.rounds):
                for executor, w in runs:
                    out = Path(tmp) / f"{label}_{executor}{w}_{r}"
                    got[(executor, w)].append(run_generate(args.spec, out, w, args.set + extra, executor))
                    from covpr_sim.records import read_manifest

                    images = sum(c["images"] for c in read_manifest(out).counts.values())
                    if bare is None:
                        bare = bare_rate(out)
                    shutil.rmtree(out)
            for (executor, w), res in got.items():
                wall, rss, startup = (statistics.median(x[i] for x in res) for i in range(3))
                rows.append([label, w if executor == "local" else f"ray ({w} CPUs)", images, wall - startup,
                             images / (wall - startup), rss, startup])
    frames, fps = bare
    print(f"\nspec: {args.spec} {' '.join(args.set)}; machine: {machine_info()}; median of {args.rounds} "
          "alternating round(s)")
    print(f"bare renderer on the same scenes and poses: {frames} frames at {fps:.1f} frames/s (one process)\n")
    print(markdown_table(["size", "workers", "images", "wall s", "images/s", "peak RSS MiB", "Ray start s"],
                         [r[:6] + [r[6] if isinstance(r[1], str) else "-"] for r in rows]))
    w1 = [r for r in rows if r[1] == 1 and r[0] == "full"]
    if w1:
        print(f"\ngenerator (1 worker) / bare renderer: {w1[0][4] / fps:.2f}")
    for r in rows:
        if isinstance(r[1], str):
            same = [x for x in rows if x[0] == r[0] and x[1] == max(int(w) for w in args.workers.split(","))]
            if same:
                print(f"{r[0]}: {r[1]} / local --workers {same[0][1]}: {r[4] / same[0][4]:.2f} images/s "
                      f"(start-up excluded), {same[0][3] / (r[3] + r[6]):.2f} including the {r[6]:.1f} s start-up")


if __name__ == "__main__":
    main()
