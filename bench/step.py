"""Training-step profiler: K steps of a real polgs.fit.Trainer on a dataset, the step cut into stages.

    python bench/step.py DATASET                         # 20k and 100k surfels, 20 timed steps each
    python bench/step.py DATASET --surfels 20000 --steps 10 --threads 1
    python bench/step.py DATASET --checkpoint RUN/checkpoint.npz   # a fit's trained surfels instead

For each surfel count a Trainer is built on DATASET with n_init = N and density control off (so N
stays fixed), and the iteration index is put past the warm-up (L_pol and the specular lobe on).
Two measurements per step, alternating, after warm-up steps that compile:

* real: ``Trainer.step(it)`` as `polgs fit` runs it (wall time, kernel launches, kernel time);
* staged: the same step recomputed stage by stage (:func:`staged_step`), with the AD graph cut into
  pieces at detached leaves (projection outputs, raster outputs, Stokes images), so every forward
  AND backward piece is evaluated on its own behind ``dr.eval`` + ``dr.sync_thread``. Per stage:
  wall ms, kernel ms (the sum of Dr.Jit's per-kernel ``execution_time`` from
  ``dr.kernel_history()`` with ``JitFlag.KernelHistory``), the rest (Python, tracing, scheduling,
  host syncs: wall - kernel), kernel launches and compiles (kernel-cache misses).

The staged step performs the same update as ``Trainer.step`` (tests/test_bench_step.py checks the
parameters after one step of each), but it evaluates more often: its total is an upper bound of
the real step, and the difference is what fusing the stages into fewer kernels already saves.
Cutting the graph adds one dot-product per cut (a few small kernels, listed under the backward
stage that follows the cut). Timing is wall time of the whole machine: run it niced alongside other
work only for ratios within one run, and report the load average it prints.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import drjit as dr  # noqa: E402

from polgs import backend as B  # noqa: E402
from polgs import llvm_target as LT  # noqa: E402


def _kernels(hist):
    """(launches, compiles, kernel ms) of a kernel history (JIT kernels only)."""
    jit = [k for k in hist if k["type"] == dr.KernelType.JIT]
    return (len(jit), sum(1 for k in jit if not k.get("cache_hit", 0)),
            float(sum(k.get("execution_time", 0.0) for k in jit)))


class StageTimer:
    """Runs one stage: trace `fn`, evaluate what it returns, wait; records wall/kernel/launches."""

    def __init__(self):
        self.rec = defaultdict(list)  # name -> [(wall ms, kernel ms, launches, compiles)]
        self.order: list[str] = []

    def __call__(self, name, fn, ev=lambda r: r):
        dr.sync_thread()
        dr.kernel_history()  # clear
        t0 = time.perf_counter()
        out = fn()
        todo = ev(out)
        if todo is not None:
            dr.eval(todo)
        dr.sync_thread()
        wall = (time.perf_counter() - t0) * 1e3
        n, c, kms = _kernels(dr.kernel_history())
        if name not in self.rec:
            self.order.append(name)
        self.rec[name].append((wall, kms, n, c))
        return out


def _leaf(x):
    """A detached copy with gradients enabled: the graph is cut here."""
    y = dr.detach(x)
    dr.enable_grad(y)
    return y


def _dot(pairs):
    """sum_k <x_k, g_k> over (x, g) pairs (TensorXf or Dr.Jit arrays): backward of it seeds x with g."""
    tot = 0
    for x, g in pairs:
        xa = x.array if hasattr(x, "array") else x
        ga = g.array if hasattr(g, "array") else g
        if dr.depth_v(xa) > 1:
            for i in range(len(xa)):
                tot = tot + dr.sum(xa[i] * ga[i])
        else:
            tot = tot + dr.sum(xa * ga)
    return tot


def staged_step(tr, it: int, S: StageTimer):
    """One Trainer.step(it), stage by stage (same update; see the module docstring)."""
    from polgs import fit
    from polgs import losses as Lo
    from polgs.raster import RenderMeta, Projected, bin_tiles, camera_params, project, rasterize
    from polgs.raster import _validate

    cfg = tr.cfg
    m = B.ad()
    T = m.TensorXf
    idx = tr._next_view()
    dv = tr.dev[idx]
    H, W = dv.camera.height, dv.camera.width

    # ---- forward
    def activate_project():
        act = tr.model.activated()
        cam = camera_params(dv.camera)
        return act, cam, project(cam, act.means, act.quats, act.scales, act.opacities)

    act, cam, proj = S("activate + project fwd", activate_project,
                       lambda r: [r[2].xy, r[2].conic, r[2].opacity, r[2].plane, r[2].qmin, r[2].normal,
                                  r[2].depth, r[2].radius, r[2].visible, r[0].colors])
    feats = fit.surfel_features(act, cfg.roughness)
    S("validate inputs (host sync)", lambda: _validate(act.means, act.quats, act.scales, act.opacities, feats),
      lambda r: None)
    P = Projected(xy=_leaf(proj.xy), conic=_leaf(proj.conic), opacity=_leaf(proj.opacity),
                  plane=_leaf(proj.plane), qmin=_leaf(proj.qmin), normal=_leaf(proj.normal),
                  depth=dr.detach(proj.depth), radius=proj.radius, visible=proj.visible)
    feats_l = _leaf(feats)
    bins = S("binning (host sync)", lambda: bin_tiles(P, cam), lambda b: [b.ids, b.start, b.end])
    meta = RenderMeta(radii=proj.radius, visible=proj.visible, width=cam.width, height=cam.height,
                      n_entries=bins.n_entries, projected=P, bins=bins)
    R = S("raster fwd", lambda: rasterize(P, bins, cam, feats_l, None, meta), lambda r: list(r))
    f_l, a_l, d_l, n_l = (_leaf(x) for x in R)

    spec_on = it >= cfg.warmup and cfg.lobe != "diffuse"
    spec_dom = []  # the AoP branch the model predicts (Trainer.render_view's specular_dominant)

    def shade():
        nrm = dr.unravel(m.Array3f, n_l.array)
        sh, _ = fit.shade_pixels(cfg, tr.env, tr.eta, dv, f_l.array, a_l.array, nrm, spec_on)
        pd = dr.detach(sh.polarized)
        spec_dom.append((pd[0] + pd[1] + pd[2]) < 0)
        return [T(dr.ravel(v), shape=(H, W, 3)) for v in (sh.s0, sh.s1, sh.s2)]

    Simg = S("pBRDF + environment fwd", shade)
    s0_l, s1_l, s2_l = (_leaf(x) for x in Simg)

    # ---- loss terms: the trainer's objective (polgs.losses.objective) on the leaves, then backward into
    # the leaves one term at a time
    op_l = _leaf(act.opacities)
    staged = SimpleNamespace(s0=s0_l, s1=s1_l, s2=s2_l, normal=Lo._split3(n_l),
                             raster=SimpleNamespace(normal=n_l, depth=d_l, alpha=a_l),
                             act=SimpleNamespace(opacities=op_l),
                             specular_dominant=spec_dom[-1] if spec_dom else None)
    aop = tr.aop_targets[idx] if tr.aop_targets is not None else None
    _, terms = S("loss: all terms fwd", lambda: Lo.objective(cfg, it, staged, dv, aop),
                 lambda r: list(r[1].values()))
    for name, v in terms.items():
        S(f"loss: {name} bwd", lambda v=v: dr.backward(v),
          lambda r: [dr.grad(x) for x in (s0_l, s1_l, s2_l, f_l, a_l, d_l, n_l, op_l)])

    # ---- backward through the cuts, last stage first
    def seed(outs, leaves):
        return _dot([(o, dr.detach(dr.grad(lf))) for o, lf in zip(outs, leaves)])

    S("pBRDF + environment bwd", lambda: dr.backward(seed(Simg, (s0_l, s1_l, s2_l))),
      lambda r: [dr.grad(x) for x in (f_l, a_l, n_l)] + [dr.grad(tr.env.texels)])
    S("raster bwd", lambda: dr.backward(seed(R, (f_l, a_l, d_l, n_l))),
      lambda r: [dr.grad(x) for x in (P.xy, P.conic, P.opacity, P.plane, P.qmin, P.normal, feats_l)])
    S("project + activate bwd", lambda: dr.backward(
        seed((proj.xy, proj.conic, proj.opacity, proj.plane, proj.qmin, proj.normal, feats, act.opacities),
             (P.xy, P.conic, P.opacity, P.plane, P.qmin, P.normal, feats_l, op_l))),
      lambda r: [dr.grad(p) for p in tr.opt.params.values()])

    # ---- host side, optimizer, density control (as Trainer.step)
    def host():
        values = list(terms.values())
        tot = values[0]
        for v in values[1:]:
            tot = tot + v
        lv = float(tot.array[0]) if hasattr(tot, "array") else float(tot[0])
        if not np.isfinite(lv):
            raise RuntimeError(f"bench/step.py: loss {lv} at iteration {it}")
        return lv, np.asarray(meta.mean2d_grad_norm(), np.float64), np.asarray(meta.radii, np.float64)

    lv, grad2d, radii = S("host: loss value + densify stats (syncs)", host, lambda r: None)

    def optimize():
        tr.opt.lrs["means"] = fit._lr_means(cfg, tr.extent, it)
        tr.opt.step()
        tr.model.params = tr.opt.params
        tr.env.texels = tr.opt.params["envmap"]

    S("optimizer (Adam, all groups)", optimize, lambda r: None)

    def density():
        tr.densifier.observe(grad2d, radii)
        if tr.densifier.step(it + 1, tr.model, tr.opt, len(tr.dev), cfg.iterations) is not None:
            tr.env.texels = tr.opt.params["envmap"]

    S("density control (host)", density, lambda r: None)
    return lv


def real_step(tr, it: int):
    """Trainer.step(it) as `polgs fit` runs it: (wall ms, kernel ms, launches, compiles)."""
    dr.sync_thread()
    dr.kernel_history()
    t0 = time.perf_counter()
    tr.step(it)
    dr.sync_thread()
    wall = (time.perf_counter() - t0) * 1e3
    n, c, kms = _kernels(dr.kernel_history())
    return wall, kms, n, c


def make_trainer(dataset_dir, n: int, out_dir, seed: int = 0, **cfg_kw):
    """A Trainer on `dataset_dir` with n surfels and density control off (the count stays n)."""
    from polgs.config import FitConfig
    from polgs.dataset import load_dataset
    from polgs.densify import DensifyConfig
    from polgs.fit import Trainer

    cfg = FitConfig(n_init=n, seed=seed, densify=DensifyConfig(stop=0), **cfg_kw)
    return Trainer(load_dataset(dataset_dir), out_dir, cfg, progress=False)


def start_iteration(tr, steps: int, warmup_steps: int, checkpoint=None) -> int:
    """The first iteration to run: past the warm-up (every loss term on); with a checkpoint, its trained
    state (surfels, environment, optimizer) is loaded and the warm-up and timed steps end at its iteration."""
    it0 = tr.cfg.warmup + 1
    if checkpoint is not None:
        it0 = max(tr.load_checkpoint(checkpoint) - steps - warmup_steps, it0)
    return it0


def profile(dataset_dir, n: int, steps: int, warmup_steps: int, out_dir, checkpoint=None):
    tr = make_trainer(dataset_dir, n, out_dir)
    it0 = start_iteration(tr, steps, max(warmup_steps, 2 * len(tr.dev)), checkpoint)
    S = StageTimer()
    real = []
    # warm-up: every view once in each mode (crops differ per view, so shapes do)
    for k in range(max(warmup_steps, 2 * len(tr.dev))):
        real_step(tr, it0 + k)
        with LT.gathers():  # the LLVM gather lowering Trainer.step compiles with
            staged_step(tr, it0 + k, StageTimer())
    for k in range(steps):
        real.append(real_step(tr, it0 + k))
        with LT.gathers():
            staged_step(tr, it0 + k, S)
    return tr, S, np.array(real)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="a polgs dataset directory (e.g. from `polsynth render`)")
    ap.add_argument("--surfels", default="20000,100000", help="comma-separated surfel counts")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per count (each: one real + one staged)")
    ap.add_argument("--warmup-steps", type=int, default=4, help="untimed steps first (at least 2 x views)")
    ap.add_argument("--threads", type=int, default=0, help="Dr.Jit worker threads (0 = one per core)")
    ap.add_argument("--out", default="/tmp/polgs-bench-step", help="scratch run directory")
    ap.add_argument("--checkpoint", default=None, help="a fit's checkpoint.npz of this dataset (default config): "
                    "profile its trained surfels instead of --surfels seeds")
    args = ap.parse_args()
    if not os.path.isdir(args.dataset):
        sys.exit(f"bench/step.py: no dataset directory at {args.dataset}")
    try:
        counts = [int(v) for v in args.surfels.split(",")]
    except ValueError:
        sys.exit(f"bench/step.py: --surfels must be comma-separated integers, got {args.surfels!r}")
    if args.checkpoint is not None:
        if not os.path.isfile(args.checkpoint):
            sys.exit(f"bench/step.py: no checkpoint file at {args.checkpoint}")
        counts = [1000]  # seeds for the Trainer; the checkpoint then replaces them with its own surfels
    if args.threads:
        dr.set_thread_count(args.threads)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    print(f"backend={B.backend()} cores={os.cpu_count()} drjit_threads={dr.thread_count()} drjit={dr.__version__} "
          f"gathers={LT.configure()} load_avg={os.getloadavg()[0]:.2f} dataset={args.dataset}")
    for n in counts:
        tr, S, real = profile(args.dataset, n, args.steps, args.warmup_steps, args.out, args.checkpoint)
        v = tr.views[0].camera
        print(f"\nN={tr.model.n} surfels, {len(tr.views)} views of {v.width}x{v.height}, {args.steps} steps "
              f"(medians; load_avg={os.getloadavg()[0]:.2f})")
        print(f"{'stage':<42} {'wall ms':>8} {'kernel ms':>9} {'other ms':>8} {'launches':>8} {'compiles':>8}")
        tot = np.zeros(4)
        for name in S.order:
            r = np.array(S.rec[name])
            med = np.median(r, 0)
            tot += r.mean(0)
            print(f"{name:<42} {med[0]:8.2f} {med[1]:9.2f} {med[0] - med[1]:8.2f} {med[2]:8.0f} {r[:, 3].max():8.0f}")
        print(f"{'staged total (sum of means)':<42} {tot[0]:8.2f} {tot[1]:9.2f} {tot[0] - tot[1]:8.2f} {tot[2]:8.0f}")
        med = np.median(real, 0)
        print(f"{'real Trainer.step (median)':<42} {med[0]:8.2f} {med[1]:9.2f} {med[0] - med[1]:8.2f} {med[2]:8.0f} "
              f"{real[:, 3].max():8.0f}")
    print(f"\nload_avg at end={os.getloadavg()[0]:.2f}. kernel ms = sum of Dr.Jit's per-kernel execution_time; "
          "other = wall - kernel\n(Python, tracing, scheduling, host syncs); compiles = kernel-cache misses "
          "after the warm-up (max over steps).")


if __name__ == "__main__":
    main()
