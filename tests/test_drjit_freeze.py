"""@dr.freeze on this Dr.Jit (issue 9, item 2: record the training step once). Each case runs in a
subprocess, so a crash inside Dr.Jit fails the test instead of killing pytest.

Found with Dr.Jit 1.5.0 (LLVM):
* gradients do not cross a frozen function's boundary: dr.backward outside a frozen forward leaves
  the inputs' gradients at zero, silently, for plain arithmetic and for a dr.CustomOp alike;
* the rasterizer's forward AND backward frozen as one function (dr.backward inside) give the
  unfrozen gradients, across new N, new bins and new cameras.
The segfault reported earlier ("@dr.freeze around the raster passes") did not reproduce here.
To try a later Dr.Jit: remove the xfail line below (strict, so a fixed Dr.Jit shows up as XPASS).
"""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


GRAD_ACROSS_BOUNDARY = """
    import drjit as dr
    from drjit.llvm.ad import Float

    class Sq(dr.CustomOp):
        def eval(self, x):
            self.x = x
            return x * x

        def backward(self):
            self.set_grad_in("x", 2 * self.x * self.grad_out())

    bad = []
    for name, f in (("plain", lambda x: x * x), ("custom", lambda x: dr.custom(Sq, x))):
        fz = dr.freeze(f)
        for n in (4, 5, 6):  # the first call records, the later ones replay
            x = dr.arange(Float, n) + 1.0
            dr.enable_grad(x)
            dr.backward(dr.sum(fz(x)))
            got, want = dr.grad(x).numpy(), 2 * (dr.arange(Float, n) + 1.0).numpy()
            if abs(got - want).max() > 1e-6:
                bad.append(f"{name} n={n}: {got.tolist()} != {want.tolist()}")
    print("\\n".join(bad) or "ok")
    raise SystemExit(1 if bad else 0)
"""


@pytest.mark.xfail(strict=True, reason="Dr.Jit 1.5.0: dr.backward outside a @dr.freeze function gives zero "
                                       "gradients for its inputs (silently)")
def test_gradients_cross_a_frozen_boundary():
    r = _run(GRAD_ACROSS_BOUNDARY)
    assert r.returncode == 0, f"rc={r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"


FROZEN_RASTER_STEP = """
    import sys
    import numpy as np
    import drjit as dr
    sys.path.insert(0, "tests")
    from raster_scenes import random_scene, to_drjit
    from polgs.raster import bin_tiles, camera_params, project, rasterize

    def make(seed, n, w, h):
        cam, *arrs = random_scene(seed, n=n, width=w, height=h)
        xs = to_drjit(*arrs, grad=True)
        cp = camera_params(cam)
        p = project(cp, *xs[:4])
        dr.eval(p.xy, p.conic, p.opacity, p.plane, p.qmin, p.normal, p.depth, p.radius, p.visible)
        return cp, xs, bin_tiles(p, cp)  # binning reads the entry count on the host: outside

    def step(cp, means, quats, scales, opac, feats, bins):
        p = project(cp, means, quats, scales, opac)
        f, a, d, n = rasterize(p, bins, cp, feats)
        dr.backward(dr.sum(f, axis=None) + dr.sum(a, axis=None) + dr.sum(d, axis=None) + dr.sum(n, axis=None))
        return [dr.grad(x) for x in (means, quats, scales, opac, feats)]

    fz = dr.freeze(step)
    worst = 0.0
    for i, n in enumerate([40, 40, 55, 70, 40]):
        cp, xs, bins = make(i, n, 32, 24)
        ref = [np.asarray(g.numpy()) for g in step(cp, *xs, bins)]
        for x in xs:
            dr.clear_grad(x)
        got = [np.asarray(g.numpy()) for g in fz(cp, *xs, bins)]
        for a, b in zip(got, ref):
            assert np.abs(b).max() > 0
            worst = max(worst, float(np.abs(a - b).max() / np.abs(b).max()))
    print("worst relative difference", worst)
    raise SystemExit(0 if worst < 1e-5 else 1)
"""


def test_frozen_raster_forward_and_backward_match():
    r = _run(FROZEN_RASTER_STEP)
    assert r.returncode == 0, f"rc={r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
