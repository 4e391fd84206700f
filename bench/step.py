"""Training-step profiler: K steps of a real polgs.fit.Trainer on a dataset, timed stage by stage.

    python bench/step.py DATASET                         # 20k and 100k surfels, 20 timed steps each
    python bench/step.py DATASET --surfels 20000 --steps 10 --threads 1
    python bench/step.py DATASET --checkpoint RUN/checkpoint.npz   # a fit's trained surfels instead
    python bench/step.py DATASET --occlusion [hit]        # each count without and with --occlusion, paired
    python bench/step.py DATASET --layout 4/4/16/16,4/4/4/4  # each count under these tile layouts, paired
    python bench/step.py DATASET --render-crop            # each count on full images and on the loss crops, paired
    python bench/step.py DATASET --t-min 1e-4,1e-2        # each count with the rasterizer's transmittance stop at each
    python bench/step.py DATASET --observe                # each count without and with density control's statistics, paired
    python bench/step.py DATASET --check-finite           # each count without and with the renders' NaN test, paired
    python bench/step.py DATASET --balance                # each count with the raster's lanes in tile order and balanced, paired
    python bench/step.py DATASET --sole-reader            # each count with the parameter leaves' unravels additive and plain, paired

For each surfel count a Trainer is built on DATASET with n_init = N and density control off (so N
stays fixed), and the iteration index is put past the warm-up (L_pol and the specular lobe on). With density
control off the steps are those of a fit after densification stops: no statistics are read
(`Densifier.observing`); `--observe` pairs them with steps that read and accumulate them, as a fit does
before the stop; training renders leave out the rasterizer's NaN test of the inputs (`Trainer.render_checks`),
and `--check-finite` pairs them with renders that make it.
Two measurements per step, alternating, after warm-up steps that compile:

* real: ``Trainer.step(it)`` as `polgs fit` runs it (wall time, kernel launches, kernel time);
* staged: the same ``Trainer.step(it)`` with its timing hook set (polgs.fit.STAGES: render, shade,
  objective, backward, read, optimizer, density): the trainer evaluates each stage's results and waits
  for the device at its end, and the hook records per stage wall ms, kernel ms (the sum of Dr.Jit's
  per-kernel ``execution_time`` from ``dr.kernel_history()`` with ``JitFlag.KernelHistory``), the rest
  (Python, tracing, scheduling, host syncs: wall - kernel), kernel launches and compiles (kernel-cache
  misses).

After each table, the rasterizer alone on the same trainer's surfels (`raster_alone`: the render stage's
call and the backward of its outputs, the same views' distribution) and what the real step spends outside
it (issue 21's "rest of the step").

The staged step is the trainer's own code, but it evaluates more often: its total is an upper bound of
the real step, and the difference is what fusing the stages into fewer kernels saves. Timing is wall
time of the whole machine: run it niced alongside other work only for ratios within one run, and report
the load average it prints.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import drjit as dr  # noqa: E402

from polgs import backend as B  # noqa: E402
from polgs import llvm_target as LT  # noqa: E402
from polgs.api import machine  # noqa: E402
from polgs.raster import tile_layout  # noqa: E402
from polgs.summary import machine_text  # noqa: E402


def _kernels(hist):
    """(launches, compiles, kernel ms) of a kernel history (JIT kernels only)."""
    jit = [k for k in hist if k["type"] == dr.KernelType.JIT]
    return (len(jit), sum(1 for k in jit if not k.get("cache_hit", 0)),
            float(sum(k.get("execution_time", 0.0) for k in jit)))


class StageTimer:
    """The Trainer's timing hook: per stage (wall ms, kernel ms, launches, compiles) of every timed step.

    The trainer calls it at the end of each stage, after waiting for the device, so the kernels Dr.Jit
    ran since the previous call (the history is cleared on each call and by `start`) are this stage's."""

    def __init__(self):
        self.rec = defaultdict(list)  # name -> [(wall ms, kernel ms, launches, compiles)]
        self.order: list[str] = []

    def start(self) -> None:
        """Call before a timed step: forget kernels of earlier work."""
        dr.sync_thread()
        dr.kernel_history()

    def __call__(self, name: str, seconds: float) -> None:
        n, c, kms = _kernels(dr.kernel_history())
        if name not in self.rec:
            self.order.append(name)
        self.rec[name].append((seconds * 1e3, kms, n, c))


def timed_step(tr, it: int, S: StageTimer) -> None:
    """Trainer.step(it) with S as its timing hook (the hook is unset again afterwards)."""
    S.start()
    tr.timing = S
    try:
        tr.step(it)
    finally:
        tr.timing = None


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
    from polgs.config import FitConfig, replace
    from polgs.dataset import load_dataset
    from polgs.densify import DensifyConfig
    from polgs.fit import Trainer

    cfg = replace(FitConfig(seed=seed), n_init=n, densify=DensifyConfig(stop=0), **cfg_kw)
    return Trainer(load_dataset(dataset_dir), out_dir, cfg, progress=False)


def start_iteration(tr, steps: int, warmup_steps: int, checkpoint=None) -> int:
    """The first iteration to run: past the warm-up (every loss term on); with a checkpoint, its trained
    state (surfels, environment, optimizer) is loaded and the warm-up and timed steps end at its iteration."""
    it0 = tr.cfg.objective.warmup + 1
    if checkpoint is not None:
        it0 = max(tr.load_checkpoint(checkpoint) - steps - warmup_steps, it0)
    return it0


@contextlib.contextmanager
def _layout_scope(layout):
    """A context in which the rasterizer uses `layout` (a polgs.raster TileLayout; None: the backend's own)."""
    from polgs.raster import _project

    own = tile_layout()
    _project.LAYOUTS[B.backend()] = layout or own
    try:
        yield
    finally:
        _project.LAYOUTS[B.backend()] = own


@contextlib.contextmanager
def _variant_scope(kw: dict):
    """A context for one variant's steps: its "layout" (`_layout_scope`) and its "t_min", the rasterizer's
    transmittance stop (polgs.raster._project.T_MIN, 1e-4 as in 3DGS: an experiment, not a setting: the
    kernels read it when they are traced, so each value compiles its own and both stay cached), and its
    "balance", whether the raster loops' lanes are balanced by work (polgs.raster._kernels.BALANCE, read the
    same way), and its "sole_reader", whether the parameter leaves' unravels are plain-scatter permutations
    (polgs.model.SOLE_READER, read the same way)."""
    from polgs import model
    from polgs.raster import _kernels

    own, own_balance, own_sole = _kernels.T_MIN, _kernels.BALANCE, model.SOLE_READER
    _kernels.T_MIN = kw.get("t_min", own)
    _kernels.BALANCE = kw.get("balance", own_balance)
    model.SOLE_READER = kw.get("sole_reader", own_sole)
    try:
        with _layout_scope(kw.get("layout")):
            yield
    finally:
        _kernels.T_MIN, _kernels.BALANCE, model.SOLE_READER = own, own_balance, own_sole


def profile(dataset_dir, n: int, steps: int, warmup_steps: int, out_dir, checkpoint=None, variants=({},)):
    """Per variant (config fields by flat name, polgs.config.replace, e.g. {"occlusion": True}; the keys
    "layout", a TileLayout, and "t_min", a transmittance stop, run that trainer's steps under them instead,
    "balance" the raster loops' lanes balanced or in tile order, "sole_reader" the parameter leaves'
    unravels plain or additive, "observe" true has its trainer read
    and accumulate density control's statistics every step, and "check_finite" true has its renders test the
    inputs for NaN/inf):
    (trainer, StageTimer of the timed steps, [steps, 4] real steps), Dr.Jit's kernel history on meanwhile.
    The variants' trainers are built side by side and their steps alternate (round robin), so a drift of
    the machine's speed hits each of them alike and their ratio is a paired one."""
    trs = [make_trainer(dataset_dir, n, Path(out_dir) / f"v{j}", **{k: v for k, v in kw.items() if k not in SCOPED})
           for j, kw in enumerate(variants)]
    for tr, kw in zip(trs, variants):
        if kw.get("observe"):  # the statistics read and accumulated each step, as before densification stops
            tr.densifier.observing = lambda it, iterations: True
        if kw.get("check_finite"):  # the rasterizer's NaN/inf test of the inputs in every render (a host sync)
            tr.render_checks = True
    warm = max(warmup_steps, 2 * max(len(tr.dev) for tr in trs))
    it0 = [start_iteration(tr, steps, warm, checkpoint) for tr in trs]
    S = [StageTimer() for _ in trs]
    real = [[] for _ in trs]
    history = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        # warm-up: every view once in each mode (crops differ per view, so shapes do)
        for k in range(warm):
            for tr, i0, kw in zip(trs, it0, variants):
                with _variant_scope(kw):
                    real_step(tr, i0 + k)
                    timed_step(tr, i0 + k, StageTimer())
        for k in range(warm, warm + steps):
            for j, (tr, i0, kw) in enumerate(zip(trs, it0, variants)):
                with _variant_scope(kw):
                    real[j].append(real_step(tr, i0 + k))
                    timed_step(tr, i0 + k, S[j])
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, history)
    return [(tr, s, np.array(r)) for tr, s, r in zip(trs, S, real)]


def raster_alone(tr, it: int, views, warmup: int = 2) -> np.ndarray:
    """Wall ms of the rasterizer alone on the trainer's current surfels, one per view index in `views` (after
    `warmup` untimed calls): the render stage's own call (``tr.rasterize_view``: activation, validation,
    projection, binning, the forward loops) and the backward of its four outputs, each weighted by fixed
    random numbers (evaluated arrays, as the objective's gradients are, not literals that would fold into
    the kernels), synchronized at both ends. So "the rest of the step" (issue 21) is a difference on the
    same surfels and views. The trainer's gradients are cleared afterwards: its next step is as without."""
    B_ = B.ad()
    rng = np.random.default_rng(0)
    weights = {}

    def weighted(t):
        a = t.array
        n = dr.width(a)
        if n not in weights:
            weights[n] = B_.Float(rng.random(n, dtype=np.float32)) + 0  # Dr.Jit-owned, evaluated
            dr.eval(weights[n])
        return dr.sum(a * weights[n])

    ms = []
    with LT.gathers():
        for k, idx in enumerate([*views[:1]] * warmup + list(views)):
            dr.sync_thread()
            t0 = time.perf_counter()
            _, out = tr.rasterize_view(tr.train_views(it)[0][idx], it)
            dr.backward(weighted(out.features) + weighted(out.alpha) + weighted(out.depth) + weighted(out.normal))
            dr.eval([dr.grad(p) for p in tr.params.values()])
            dr.sync_thread()
            if k >= warmup:
                ms.append((time.perf_counter() - t0) * 1e3)
    for p in tr.params.values():
        dr.clear_grad(p)
    return np.array(ms)


def paired(r0, r1) -> str:
    """'ratio paired (b / a ms, medians)' of two variants' real steps ([steps, 4] arrays, steps k back to back)."""
    return (f"{np.median(r1[:, 0] / r0[:, 0]):.3f} paired ({np.median(r1[:, 0]):.1f} / {np.median(r0[:, 0]):.1f} ms, "
            "medians)")


# the two-variant flags ({flag: False}, {flag: True}): the label of their paired ratio, and whether it is the
# first variant's steps over the second's
PAIRS = {"render_crop": ("--render-crop / full images", False),
         "observe": ("no statistics (after the stop) / statistics read (before it)", True),
         "check_finite": ("no NaN test (training) / the renders' NaN test", True),
         "balance": ("balanced lanes / tile order", False),
         "sole_reader": ("plain-scatter leaves / additive leaves", False)}
SCOPED = ("layout", "t_min", "observe", "check_finite", "balance", "sole_reader")  # variant keys that are not config fields (`_variant_scope`, `profile`)


def parse_t_min(text: str) -> list[float]:
    """--t-min's comma-separated stops, each in (0, 1); anything else is one line naming the option."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if not vals or not all(0 < v < 1 for v in vals):
        sys.exit(f"bench/step.py: --t-min {text!r}: comma-separated transmittances in (0, 1), e.g. 1e-4,1e-2")
    return vals


def parse_layout(text: str):
    """A --layout item: 'T/G/KF/KB' or 'default' (the backend's own layout)."""
    from polgs.raster import _project

    try:
        return _project.layout_named(text)
    except ValueError as e:
        sys.exit(f"bench/step.py: --layout {e}")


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
    ap.add_argument("--occlusion", nargs="?", const="learned", choices=("learned", "hit"), default=None,
                    help="profile each count twice, steps alternating: without and with --occlusion, "
                    "model.occlusion_indirect learned (the default) or hit (its grid is built in the first warm-up "
                    "step; the rebuild every model.occlusion_every iterations is timed on its own)")
    ap.add_argument("--render-crop", action="store_true", help="profile each count twice, steps alternating: on "
                    "the full images and with --render-crop (each view's loss crop only), with their paired ratio")
    ap.add_argument("--t-min", default=None, help="comma-separated transmittance stops of the rasterizer (its "
                    "default 1e-4): profile each count under each, steps alternating, with the paired ratio to the first")
    ap.add_argument("--observe", action="store_true", help="profile each count twice, steps alternating: as "
                    "after densification stops (no statistics read) and with density control's statistics read "
                    "and accumulated each step, with their paired ratio")
    ap.add_argument("--check-finite", action="store_true", help="profile each count twice, steps alternating: "
                    "as training renders (no NaN test of the inputs) and with the rasterizer's NaN/inf test (a host "
                    "sync per render), with their paired ratio")
    ap.add_argument("--balance", action="store_true", help="profile each count twice, steps alternating: with "
                    "the raster loops' lanes in tile order and balanced by work (docs/raster.md \"Balanced "
                    "lanes\"), with their paired ratio")
    ap.add_argument("--sole-reader", action="store_true", help="profile each count twice, steps alternating: "
                    "with the parameter leaves' unravels additive and as plain-scatter permutations "
                    "(polgs._xp.unravel's sole_reader), with their paired ratio")
    ap.add_argument("--layout", default=None, help="comma-separated tile layouts T/G/KF/KB (or 'default', the "
                    "backend's): profile each count under each, steps alternating, with the paired ratio to the first")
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
    compared = ("occlusion", "layout", "t_min", *PAIRS)
    if sum(bool(getattr(args, f)) for f in compared) > 1:
        sys.exit(f"bench/step.py: {', '.join('--' + f.replace('_', '-') for f in compared)} compare different "
                 "things; give one of them")
    pair = next((f for f in PAIRS if getattr(args, f)), None)
    variants = ([{"occlusion": False}, {"occlusion": True, "occlusion_indirect": args.occlusion}] if args.occlusion
                else [{"layout": parse_layout(t)} for t in args.layout.split(",")] if args.layout
                else [{pair: False}, {pair: True}] if pair
                else [{"t_min": v} for v in parse_t_min(args.t_min)] if args.t_min else [{}])
    LT.configure()  # the gather lowering (its probe) before the machine line names it
    print(f"machine: {machine_text(machine())}; drjit={dr.__version__} "
          f"load_avg={os.getloadavg()[0]:.2f} dataset={args.dataset}")
    for n in counts:
        runs = profile(args.dataset, n, args.steps, args.warmup_steps, args.out, args.checkpoint, variants)
        for kw, (tr, S, real) in zip(variants, runs):
            report(args, tr, S, real, kw)
        if args.layout or args.t_min:
            key = "layout" if args.layout else "t_min"
            r0 = runs[0][2]
            for kw, (_, _, r1) in zip(variants[1:], runs[1:]):
                print(f"\n{key.replace('_', '-')} {kw[key]} / {variants[0][key]}, real step: {paired(r0, r1)}")
        for flag, (label, first_over_second) in PAIRS.items():
            if getattr(args, flag):
                (_, _, r0), (_, _, r1) = runs
                print(f"\n{label}, real step: {paired(r1, r0) if first_over_second else paired(r0, r1)}")
        if args.occlusion:
            (_, _, r0), (tr, _, r1) = runs
            t0 = time.perf_counter()
            tr._build_tracer()
            print(f"\n--occlusion / no occlusion, real step: {paired(r0, r1)}; one grid rebuild "
                  f"{1e3 * (time.perf_counter() - t0):.1f} ms (every {tr.cfg.model.occlusion_every} iterations)")
    print(f"\nload_avg at end={os.getloadavg()[0]:.2f}. kernel ms = sum of Dr.Jit's per-kernel execution_time; "
          "other = wall - kernel\n(Python, tracing, scheduling, host syncs); compiles = kernel-cache misses "
          "after the warm-up (max over steps).")


def report(args, tr, S: StageTimer, real, cfg_kw: dict) -> None:
    """Print the table of one count and config variant (`profile`'s trainer, stage timer and real steps)."""
    v = tr.views[0].camera
    what = " ".join(f"{k}={v_}" for k, v_ in cfg_kw.items()) or "default config"
    print(f"\nN={tr.model.n} surfels, {len(tr.views)} views of {v.width}x{v.height}, {args.steps} steps, {what} "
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
    views = [int(i) for i in np.random.default_rng(1).integers(0, len(tr.dev), args.steps)]
    with _variant_scope(cfg_kw):
        ras = np.median(raster_alone(tr, max(tr.start_it, tr.cfg.objective.warmup + 1), views))
    print(f"rasterizer alone (the render stage's call + the backward of its outputs, the same surfels, {len(views)} "
          f"views): {ras:.2f} ms; the rest of the real step: {med[0] - ras:.2f} ms")


if __name__ == "__main__":
    main()
