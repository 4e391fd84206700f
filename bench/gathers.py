"""Vector gathers against scalar loads on the LLVM backend: the real training step, both ways in one run.

    python bench/gathers.py DATASET                                  # 20k surfels, 30 steps per mode
    python bench/gathers.py DATASET --checkpoint RUN/checkpoint.npz  # a fit's trained surfels
    python bench/gathers.py DATASET --probe-only                     # the auto mode's probe only

Prints the auto mode's probe (one kernel gathering 1M random values, each way: polgs.llvm_target.probe)
and then ``Trainer.step`` with POLGS_LLVM_GATHERS=vector and =scalar alternating step by step in one
process (the machine's drift cancels; both modes' kernels stay in Dr.Jit's cache), after warm-up steps
that compile every view in both modes: medians per mode, the ratio of medians and the median of the
per-pair ratios. Same trainer construction as bench/step.py (density control off, past the warm-up).
docs/raster.md "Gathers on the CPU" holds the figures.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))  # bench/step.py builds the trainer

import drjit as dr  # noqa: E402

from polgs import backend as B  # noqa: E402
from polgs import llvm_target as LT  # noqa: E402
from polgs.api import machine  # noqa: E402
from polgs.summary import machine_text  # noqa: E402

import step as bench_step  # noqa: E402


def alternate(tr, it0: int, steps: int, warmup: int) -> dict[str, np.ndarray]:
    """{"vector": ms [steps], "scalar": ms [steps]}: Trainer.step with the modes alternating."""
    res = {"vector": [], "scalar": []}
    for k in range(2 * (warmup + steps)):
        mode = ("vector", "scalar")[k % 2]
        dr.sync_thread()
        LT.configure(mode)
        t0 = time.perf_counter()
        tr.step(it0 + k // 2)
        dr.sync_thread()
        if k >= 2 * warmup:
            res[mode].append((time.perf_counter() - t0) * 1e3)
    return {k: np.array(v) for k, v in res.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="a polgs dataset directory (e.g. from `polsynth render`)")
    ap.add_argument("--surfels", type=int, default=20000, help="surfel count without --checkpoint")
    ap.add_argument("--steps", type=int, default=30, help="timed steps per mode")
    ap.add_argument("--threads", type=int, default=0, help="Dr.Jit worker threads (0 = one per core)")
    ap.add_argument("--out", default="/tmp/polgs-bench-gathers", help="scratch run directory")
    ap.add_argument("--checkpoint", default=None, help="a fit's checkpoint.npz of this dataset (default config)")
    ap.add_argument("--probe-only", action="store_true", help="print the probe and stop")
    args = ap.parse_args()
    if not os.path.isdir(args.dataset):
        sys.exit(f"bench/gathers.py: no dataset directory at {args.dataset}")
    if args.checkpoint is not None and not os.path.isfile(args.checkpoint):
        sys.exit(f"bench/gathers.py: no checkpoint file at {args.checkpoint}")
    if args.steps < 1 or args.surfels < 1:
        sys.exit("bench/gathers.py: --steps and --surfels must be positive")
    B.set_backend("llvm")
    if args.threads:
        dr.set_thread_count(args.threads)
    if not LT.available():
        sys.exit("bench/gathers.py: this Dr.Jit / CPU has no switchable LLVM gather lowering (polgs.llvm_target)")
    LT.configure()  # the process's own lowering (POLGS_LLVM_GATHERS), for the machine line; the steps set both
    tv, ts = LT.probe_times() or LT.probe()  # auto (the default) has just probed: not twice
    print(f"machine: {machine_text(machine())}; drjit={dr.__version__} load_avg={os.getloadavg()[0]:.2f}")
    print(f"probe (1M random 32-bit gathers, best of 5): vector {tv * 1e3:.2f} ms, scalar {ts * 1e3:.2f} ms, "
          f"ratio {ts / tv:.2f} -> auto picks {LT.choose(tv, ts)}")
    if args.probe_only:
        return
    tr = bench_step.make_trainer(args.dataset, args.surfels, args.out)
    warmup = 2 * len(tr.dev)
    it0 = bench_step.start_iteration(tr, args.steps, warmup, args.checkpoint)
    r = alternate(tr, it0, args.steps, warmup)
    a, b = r["vector"], r["scalar"]
    v = tr.views[0].camera
    print(f"N={tr.model.n} surfels, {len(tr.views)} views of {v.width}x{v.height}, {args.steps} steps per mode")
    print(f"Trainer.step median: vector {np.median(a):.1f} ms, scalar {np.median(b):.1f} ms, ratio of medians "
          f"{np.median(b) / np.median(a):.3f}, median paired ratio {np.median(b / a):.3f} "
          f"(load_avg at end {os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    main()
