"""Views per second of `polsynth suite`: 1 vs 2 local workers, and the Ray executor vs local.

    nice -n 19 python bench/suite.py [--size 128] [--spp 64] [--views 8] [--entries 2] [--views-per-unit 4]
                                     [--repeat 1]

One suite (the blob family, seeds 0..entries-1, pplastic, the procedural sky, an orbit rig of --views)
is rendered from scratch into a new folder per row:
  local, 1 worker x 2 threads | local, 2 workers x 1 thread | ray (local cluster, 2 CPUs), object store |
  ray, --shared-fs.
The wall time of each row includes everything a user waits for (worker start-up, scene loading, kernel
compilation, the driver's writes and finalize); the Ray cluster's own start is timed once, outside the
rows. With --repeat N the four rows run N times in turn (ABCD ABCD ...) and the table shows the median
wall time of each, which evens out a load that drifts. Prints a Markdown table and the load average,
for docs/bench.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SUITE = """
name = "bench"
seed = 0
views_per_unit = {vpu}
[render]
width = {size}
height = {size}
spp = {spp}
[rig]
views = {views}
[[scenes]]
family = "blob"
seeds = {seeds}
[[materials]]
name = "plastic"
type = "pplastic"
alpha = 0.05
[[environments]]
procedural = "sky"
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--entries", type=int, default=2)
    ap.add_argument("--views-per-unit", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()

    from polsynth.suite import run_suite

    tmp = Path(tempfile.mkdtemp(prefix="polsynth-bench-"))
    suite = tmp / "suite.toml"
    suite.write_text(SUITE.format(vpu=args.views_per_unit, size=args.size, spp=args.spp, views=args.views,
                                  seeds=list(range(args.entries))))
    n_views = args.views * args.entries
    times: dict[str, list[float]] = {}
    loads: dict[str, list[float]] = {}

    def row(label, **kw):
        out = tmp / label.replace(" ", "_").replace(",", "")
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        assert run_suite(suite, out, progress=False, **kw) == 0
        dt = time.perf_counter() - t0
        times.setdefault(label, []).append(dt)
        loads.setdefault(label, []).append((load0 + os.getloadavg()[0]) / 2)
        shutil.rmtree(out)
        print(f"{label}: {dt:.1f} s", file=sys.stderr)

    import ray

    t0 = time.perf_counter()
    from polgs.executor import start_local_ray

    start_local_ray(ray, num_cpus=2, include_dashboard=False, log_to_driver=False,
                    runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    t_ray = time.perf_counter() - t0
    for _ in range(args.repeat):
        row("local, 1 worker x 2 threads", workers=1, threads=2)
        row("local, 2 workers x 1 thread", workers=2, threads=1)
        row("ray, 2 CPUs, object store", executor="ray", threads=1)
        row("ray, 2 CPUs, --shared-fs", executor="ray", threads=1, shared_fs=True)
    ray.shutdown()
    shutil.rmtree(tmp)
    import statistics

    rows = [(k, statistics.median(v), n_views / statistics.median(v), statistics.mean(loads[k]))
            for k, v in times.items()]
    base = rows[1][1]
    print(f"\nMachine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} CPUs; suite of "
          f"{args.entries} entries x {args.views} views, {args.size}^2 / {args.spp} spp, {args.views_per_unit} "
          f"views per unit; median of {args.repeat} run(s); Ray {ray.__version__} local cluster start "
          f"{t_ray:.1f} s (not in the rows)\n")
    print("| executor | wall s | views/s | vs local 2 workers | load avg (1 min) |")
    print("|---|---|---|---|---|")
    for label, dt, vps, load in rows:
        print(f"| {label} | {dt:.1f} | {vps:.3f} | {dt / base:.2f}x | {load:.1f} |")


if __name__ == "__main__":
    main()
