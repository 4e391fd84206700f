"""Rasterizer benchmark: forward / backward / full step (ms) of polgs.raster.render vs the torch
tiled reference, and kernel compiles per step. A script, not a test:

    python bench/raster.py                    # 20k and 100k surfels at 256^2 and 512^2
    python bench/raster.py --quick            # 20k at 256^2 only
    python bench/raster.py --torch-steps 1    # fewer torch repetitions
    python bench/raster.py --layout 8/1/16/16,default --torch-steps 0   # tile layouts (docs/raster.md), one run
    python bench/raster.py --gathers vector,scalar --torch-steps 0      # LLVM gather lowering (polgs.llvm_target)

Timing waits for the asynchronous Dr.Jit launches with dr.sync_thread().
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))  # the torch twin is a test tool

import drjit as dr  # noqa: E402

from polgs import backend as B  # noqa: E402
from polgs import llvm_target as LT  # noqa: E402
from polgs.api import machine  # noqa: E402
from polgs.camera import Camera, intrinsics_from_fov, look_at  # noqa: E402
from polgs.raster import _project, render  # noqa: E402
from polgs.summary import machine_text  # noqa: E402


def parse_layout(text: str):
    """'T/G/KF/KB' (tile, group, pixels per lane forward / backward) or 'default' (the backend's)."""
    try:
        return _project.layout_named(text)
    except ValueError as e:
        sys.exit(f"bench/raster.py: --layout {e}")


def sphere_scene(n: int, res: int, seed: int = 0, c: int = 3):
    """n surfels tangent to a unit sphere (a trained object's shell) plus 10% loose ones, seen from
    distance 3.2 with a 50 degree field of view; surfel size chosen so the shell is covered ~2x."""
    rng = np.random.default_rng(seed)
    n_shell = int(n * 0.9)
    d = rng.normal(size=(n_shell, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    loose = rng.uniform(-0.9, 0.9, (n - n_shell, 3))
    means = np.concatenate([d, loose])
    normals = np.concatenate([d, rng.normal(size=(n - n_shell, 3))])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # quaternion rotating +z onto the normal
    z = np.array([0, 0, 1.0])
    axis = np.cross(z, normals)
    s = np.linalg.norm(axis, axis=1, keepdims=True)
    cosang = normals @ z
    ang = np.arctan2(s[:, 0], cosang)
    axis = axis / np.maximum(s, 1e-9)
    quats = np.concatenate([np.cos(ang / 2)[:, None], axis * np.sin(ang / 2)[:, None]], 1)
    spacing = np.sqrt(4 * np.pi / n_shell)
    scales = rng.uniform(0.5, 1.0, (n, 2)) * spacing
    opac = rng.uniform(0.3, 0.95, n)
    feats = rng.uniform(0, 1, (n, c))
    K = intrinsics_from_fov(res, res, 50.0)
    cam = Camera(K, look_at(np.array([0.4, -3.0, 1.0]), np.zeros(3)), res, res)
    return cam, means, quats, scales, opac, feats


def to_dr(means, quats, scales, opac, feats):
    """numpy -> Dr.Jit-owned (aligned) arrays with gradients enabled, as a trainer would hold them."""
    m = B.ad()
    one = dr.opaque(m.Float, 1.0)

    def own(a):
        x = m.Float(np.ascontiguousarray(a, np.float32)) * one
        dr.eval(x)
        return x

    xs = [m.Array3f(*[own(means[:, k]) for k in range(3)]), m.Array4f(*[own(quats[:, k]) for k in range(4)]),
          m.Array2f(*[own(scales[:, k]) for k in range(2)]), own(opac),
          m.TensorXf(own(feats.reshape(-1)), feats.shape)]
    for x in xs:
        dr.enable_grad(x)
    return xs


def compiles(hist) -> int:
    """Kernels in a history that missed Dr.Jit's in-memory kernel cache (compiled or loaded)."""
    return sum(1 for k in hist if k["type"] == dr.KernelType.JIT and not k.get("cache_hit", 0))


def drjit_step(cam, xs, cots, layout, gathers: str | None = None):
    """One timed forward + backward with `layout` as the backend's tile layout and (LLVM, not None) the
    gather lowering `gathers`: (fwd s, bwd s, cpu s, compiles, entries)."""
    _project.LAYOUTS[B.backend()] = layout
    if gathers is not None:
        LT.configure(gathers)
    for x in xs:
        dr.clear_grad(x)
    dr.kernel_history()  # clears the history
    dr.sync_thread()
    with LT.gathers():  # as Trainer.step runs it
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = render(cam, *xs)
        dr.eval(out.features, out.alpha, out.depth, out.normal)
        dr.sync_thread()
        t1 = time.perf_counter()
        loss = (dr.sum(out.features * cots[0], axis=None) + dr.sum(out.alpha * cots[1], axis=None) +
                dr.sum(out.depth * cots[2], axis=None) + dr.sum(out.normal * cots[3], axis=None))
        dr.backward(loss)
        g = [dr.grad(x) for x in xs]
        dr.eval(*g)
        dr.sync_thread()
        t2 = time.perf_counter()
        c2 = time.process_time()
    return t1 - t0, t2 - t1, c2 - c0, compiles(dr.kernel_history()), out.meta.n_entries


def bench_drjit(cam, xs, cots, steps: int, variants):
    """Per variant (label, tile layout, gather lowering): medians of `steps` steps after 2 warm-up steps; the
    variants alternate step by step (round robin), so a change of the machine's load hits all of them
    alike."""
    rec = {v[0]: [] for v in variants}
    for it in range(steps + 2):
        for c, lay, gat in variants:
            r = drjit_step(cam, xs, cots, lay, gat)
            if it >= 2:  # warm-up: first step compiles, second may hit the disk cache
                rec[c].append(r)
    res = {}
    for c, rs in rec.items():
        f, b, cpu, comp, ent = (np.array(v) for v in zip(*rs))
        res[c] = (np.median(f) * 1e3, np.median(b) * 1e3, np.median(f + b) * 1e3, np.min(f + b) * 1e3,
                  np.median(cpu) * 1e3, int(comp.max()), int(ent[-1]))
    return res


def bench_torch(cam, arrays, cots_np, steps: int):
    import torch

    from raster_reference import render_reference_tiled

    torch.set_num_threads(2)
    fwd, full = [], []
    for _ in range(steps):
        ts = [torch.tensor(a, dtype=torch.float32, requires_grad=True) for a in arrays]
        t0 = time.perf_counter()
        f, a, d, n = render_reference_tiled(cam, *ts)
        t1 = time.perf_counter()
        loss = sum((torch.tensor(c, dtype=torch.float32) * o).sum() for c, o in zip(cots_np, (f, a, d, n)))
        loss.backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        full.append(t2 - t0)
    return np.median(fwd) * 1e3, (np.median(full) - np.median(fwd)) * 1e3, np.median(full) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="only 20k surfels at 256^2")
    ap.add_argument("--steps", type=int, default=5, help="timed Dr.Jit steps per configuration")
    ap.add_argument("--torch-steps", type=int, default=2, help="timed torch steps (0 = skip torch)")
    ap.add_argument("--torch-max-n", type=int, default=20000, help="skip the torch baseline above this N")
    ap.add_argument("--threads", type=int, default=0, help="Dr.Jit worker threads (0 = one per core)")
    ap.add_argument("--layout", default="default", help="comma-separated tile layouts T/G/KF/KB or 'default', "
                    "timed round robin (e.g. 8/1/16/16,default: the former 8x8 tiles vs now)")
    ap.add_argument("--gathers", default=None, help="comma-separated LLVM gather lowerings (vector, scalar, auto), "
                    "timed round robin with the other variants (default: the process's, POLGS_LLVM_GATHERS)")
    ap.add_argument("--sizes", default=None, help="comma-separated N:res configurations (e.g. 20000:256,100000:512)")
    args = ap.parse_args()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    m = B.ad()
    if args.threads:
        dr.set_thread_count(args.threads)
    configs = [(20000, 256)] if args.quick else [(20000, 256), (20000, 512), (100000, 256), (100000, 512)]
    if args.sizes:
        configs = [tuple(int(v) for v in c.split(":")) for c in args.sizes.split(",")]
    layouts = [(t, parse_layout(t)) for t in args.layout.split(",")]
    gathers = [None] if args.gathers is None else args.gathers.split(",")
    bad = [g for g in gathers if g not in (None, *LT.MODES)]
    if bad or (args.gathers is not None and B.backend() != "llvm"):
        sys.exit(f"bench/raster.py: --gathers {args.gathers!r}: expected a comma-separated list of "
                 f"{', '.join(LT.MODES)}, on the LLVM backend")

    def label(t, g):  # the parts that vary between variants
        return "@".join(([t] if len(layouts) > 1 else []) + ([g] if len(gathers) > 1 else [])) or "default"

    variants = tuple((label(t, g), lay, g) for t, lay in layouts for g in gathers)
    LT.configure()  # the gather lowering (its probe) before the machine line names it
    print(f"machine: {machine_text(machine())}; drjit={dr.__version__} "
          f"load_avg={os.getloadavg()[0]:.2f}  (medians over {args.steps} steps; torch float32, 2 threads)")
    w = max(7, *(len(c[0]) for c in variants))
    print(f"{'N':>7} {'res':>5} {'variant':>{w}} {'entries':>8} | {'fwd ms':>8} {'bwd ms':>8} {'step ms':>8} {'min step':>8} {'cpu ms':>8} {'compiles/step':>13}"
          f" | {'torch fwd':>9} {'torch bwd':>9} {'torch step':>10} {'speed-up':>8}")
    for n, res in configs:
        cam, *arrs = sphere_scene(n, res)
        xs = to_dr(*arrs)
        rng = np.random.default_rng(1)
        C = arrs[-1].shape[1]
        cots_np = [rng.normal(size=(res, res, C)), rng.normal(size=(res, res)), rng.normal(size=(res, res)),
                   rng.normal(size=(res, res, 3))]
        cots = [m.TensorXf(c.astype(np.float32)) for c in cots_np]
        results = bench_drjit(cam, xs, cots, args.steps, variants)
        torch_t = None
        if args.torch_steps > 0 and n <= args.torch_max_n:
            torch_t = bench_torch(cam, arrs, cots_np, args.torch_steps)
        for c, (f, b, s, smin, cpu, comp, ent) in results.items():
            line = f"{n:>7} {res:>5} {c:>{w}} {ent:>8} | {f:8.1f} {b:8.1f} {s:8.1f} {smin:8.1f} {cpu:8.1f} {comp:>13}"
            if torch_t is not None:
                tf, tb, ts = torch_t
                line += f" | {tf:9.0f} {tb:9.0f} {ts:10.0f} {ts / s:7.1f}x"
            print(line, flush=True)
        if len(variants) > 1:
            base = results[variants[0][0]]
            print("        ratios to " + variants[0][0] + ": " + ", ".join(
                f"{c}: entries {r[6] / base[6]:.2f} fwd {r[0] / base[0]:.2f} bwd {r[1] / base[1]:.2f} "
                f"step {r[2] / base[2]:.2f} cpu {r[4] / base[4]:.2f}" for c, r in results.items() if c != variants[0][0]),
                flush=True)
    print(f"load_avg at end={os.getloadavg()[0]:.2f}. step = forward + backward wall time (median), min step =\n"
          "fastest step, cpu ms = process CPU time per step summed over threads (robust to other load),\n"
          "compiles/step = kernels that missed Dr.Jit's kernel cache after two warm-up steps.")


if __name__ == "__main__":
    main()
