"""The knobs of the depth-bias probes (docs/roundtrip.md, "Depth bias"): the rasterizer's low-pass
dilation reaches the projected covariance and the fit; the opacity-entropy term reaches the objective."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polgs import backend as B
from polgs.raster import LOWPASS, render


def _one_surfel(lowpass):
    from polgs.camera import Camera

    m = B.ad()
    cam = Camera(K=np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]), w2c=np.eye(4), width=32, height=32)
    one = lambda v: m.Float(np.array([v], np.float32))  # noqa: E731
    out = render(cam, m.Array3f(one(0.1), one(-0.05), one(2.0)), m.Array4f(one(0.9), one(0.3), one(0.1), one(0.0)),
                 m.Array2f(one(0.03), one(0.05)), one(0.8), m.TensorXf(np.zeros((1, 3), np.float32)), lowpass=lowpass)
    c = out.meta.projected.conic
    Q = np.array([[c.x[0], c.y[0]], [c.y[0], c.z[0]]], np.float64)
    return np.linalg.inv(Q), out


def test_lowpass_is_the_covariance_dilation():
    """Σ2D(a) - Σ2D(b) = (a - b) I: the argument is the px² on the projected covariance's diagonal, the
    default is 3DGS's 0.3, and a smaller one gives a smaller footprint (less alpha summed over the image)."""
    assert LOWPASS == 0.3
    s3, o3 = _one_surfel(0.3)
    s0, o0 = _one_surfel(0.05)
    np.testing.assert_allclose(s3 - s0, 0.25 * np.eye(2), atol=2e-4)
    assert float(np.asarray(o3.alpha.array).sum()) > float(np.asarray(o0.alpha.array).sum())


def test_fit_config_carries_the_lowpass_and_the_entropy_term():
    from polgs.config import FitConfig, replace, validate

    with pytest.raises(ValueError, match="raster_lowpass|raster-lowpass"):
        validate(replace(FitConfig(), raster_lowpass=0.0))
    with pytest.raises(ValueError, match="opacity_entropy|opacity-entropy"):
        validate(replace(FitConfig(), lambda_opacity_entropy=-1.0))
    validate(replace(FitConfig(), raster_lowpass=0.05, lambda_opacity_entropy=0.01))


def test_the_trainer_renders_with_the_configured_lowpass(sphere, tmp_path):
    """Trainer.render_view passes FitConfig.raster_lowpass to the rasterizer: the same initial surfels
    cover less of the image with a smaller dilation."""
    import drjit as dr

    from polgs.config import FitConfig, replace
    from polgs.fit import Trainer

    cover = []
    for lp in (0.3, 0.05):
        cfg = replace(FitConfig(iterations=1), n_init=300, hull_grid=32, env_resolution=8, raster_lowpass=lp)
        tr = Trainer(sphere, tmp_path / f"run{lp}", cfg, progress=False)
        with dr.suspend_grad():
            cover.append(float(np.asarray(tr.render_view(tr.dev[0], 0).raster.alpha.array).sum()))
    assert cover[0] > cover[1] > 0


def test_the_lowpass_schedule():
    """lowpass_at: constant without raster_lowpass_final; with it a step at T/2 by default, a geometric decay
    over [from, to] (its midpoint the geometric mean), the final value after training; from > to refused."""
    from polgs.config import FitConfig, replace, validate
    from polgs.fit import lowpass_at

    cfg = FitConfig(iterations=1000)
    assert {lowpass_at(cfg, it) for it in (0, 499, 500, 999, None)} == {cfg.model.raster_lowpass}
    step = replace(cfg, raster_lowpass=0.3, raster_lowpass_final=0.01)
    assert [lowpass_at(step, it) for it in (0, 499, 500, 999, None)] == [0.3, 0.3, 0.01, 0.01, 0.01]
    ramp = replace(cfg, raster_lowpass=0.4, raster_lowpass_final=0.01, raster_lowpass_from=0.2, raster_lowpass_to=0.6)
    assert lowpass_at(ramp, 199) == 0.4 and lowpass_at(ramp, 600) == 0.01
    assert lowpass_at(ramp, 400) == pytest.approx(math.sqrt(0.4 * 0.01), rel=1e-12)
    vals = [lowpass_at(ramp, it) for it in range(200, 601, 50)]
    assert all(a > b for a, b in zip(vals, vals[1:]))
    with pytest.raises(ValueError, match="raster_lowpass_from"):
        validate(replace(cfg, raster_lowpass_from=0.7, raster_lowpass_to=0.6))
    with pytest.raises(ValueError, match="raster_lowpass_final"):
        validate(replace(cfg, raster_lowpass_final=0.0))


def test_the_trainer_renders_with_the_scheduled_lowpass(sphere, tmp_path):
    """With a schedule the trainer's render at iteration it is the render of a constant dilation of
    lowpass_at(it) (before, inside and after the decay; None: the final value), to float precision."""
    import drjit as dr

    from polgs.config import FitConfig, replace
    from polgs.fit import Trainer, lowpass_at

    base = replace(FitConfig(iterations=100), n_init=300, hull_grid=32, env_resolution=8, raster_lowpass=0.3)
    sched = replace(base, raster_lowpass_final=0.02, raster_lowpass_from=0.2, raster_lowpass_to=0.6)
    tr = Trainer(sphere, tmp_path / "sched", sched, progress=False)
    for it in (0, 40, 60, None):
        lp = lowpass_at(sched, it)
        ref = Trainer(sphere, tmp_path / f"c{it}", replace(base, raster_lowpass=lp), progress=False)
        with dr.suspend_grad():
            got = np.asarray(tr.rasterize_view(tr.dev[0], it)[1].alpha.array)
            want = np.asarray(ref.rasterize_view(ref.dev[0])[1].alpha.array)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert lowpass_at(sched, 40) not in (0.3, 0.02)


@pytest.mark.parametrize("seed", [0, 1])
def test_depth2_matches_the_reference_forward_and_backward(seed):
    """render(..., depth2=True): sum w d² and its VJP (a random cotangent on depth2 and one on depth)
    against the float64 torch reference; the other outputs are the same with and without it."""
    import drjit as dr
    import torch

    from raster_reference import render_reference
    from raster_scenes import random_scene, to_drjit, to_torch

    m = B.ad()
    cam, *arrs = random_scene(seed, n=24)
    H, W = cam.height, cam.width
    tin = to_torch(*arrs, grad=True)
    ref = render_reference(cam, *tin)
    keep = (~ref.ambiguous.numpy()).astype(np.float64)
    rng = np.random.default_rng(seed)
    c2, c1 = rng.normal(size=(H, W)) * keep, rng.normal(size=(H, W)) * keep
    (torch.tensor(c2) * ref.depth2 + torch.tensor(c1) * ref.depth).sum().backward()
    xs = to_drjit(*arrs, grad=True)
    out = render(cam, *xs, depth2=True)
    plain = render(cam, *to_drjit(*arrs))
    np.testing.assert_array_equal(out.depth.numpy(), plain.depth.numpy())
    np.testing.assert_array_equal(out.features.numpy(), plain.features.numpy())
    ok = keep > 0
    d2 = ref.depth2.detach().numpy()
    assert np.abs(out.depth2.numpy() - d2)[ok].max() <= 1e-4 * (1 + np.abs(d2).max())
    assert d2[ok].max() > 1.0  # the scene covers pixels
    lf = dr.sum(m.TensorXf(c2.astype(np.float32)) * out.depth2, axis=None) + \
        dr.sum(m.TensorXf(c1.astype(np.float32)) * out.depth, axis=None)
    dr.backward(lf)
    for name, x, t in zip(("means", "quats", "scales", "opacities"), xs, tin):
        g = np.asarray(dr.grad(x).numpy(), np.float64)
        g = g.T if g.ndim == 2 else g
        gr = t.grad.numpy()
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= 2e-3, f"{name}: relative VJP error {rel:.3g}"


def test_depth_distortion_is_the_pairwise_spread_in_footprints():
    """Two weights per pixel at z and z + k footprints: alpha depth2 - depth² = w1 w2 (Δz)², so the loss
    reads w1 w2 k² (footprints²); one depth costs nothing; gradients are finite."""
    import drjit as dr

    from polgs import losses as L

    m = B.ad()
    f, z, k = 50.0, 2.0, 3.0
    w1, w2 = 0.6, 0.3
    dz = k * z / f
    alpha = m.Float(np.full(4, w1 + w2, np.float32))
    depth = m.Float(np.full(4, w1 * z + w2 * (z + dz), np.float32))
    depth2 = m.Float(np.full(4, w1 * z * z + w2 * (z + dz) ** 2, np.float32))
    zbar = (w1 * z + w2 * (z + dz)) / (w1 + w2)
    want = w1 * w2 * dz * dz * f * f / zbar ** 2
    got = float(L.depth_distortion_loss(alpha, depth, depth2, m.Float(f))[0])
    assert got == pytest.approx(want, rel=1e-3) and want == pytest.approx(w1 * w2 * k * k, rel=0.1)
    flat = L.depth_distortion_loss(alpha, m.Float(np.full(4, (w1 + w2) * z, np.float32)),
                                   m.Float(np.full(4, (w1 + w2) * z * z, np.float32)), m.Float(f))
    assert abs(float(flat[0])) < 1e-5
    dr.enable_grad(depth2)
    dr.backward(L.depth_distortion_loss(alpha, depth, depth2, m.Float(f)))
    g = dr.grad(depth2).numpy()
    assert np.isfinite(g).all() and (g > 0).all()


def test_the_trainer_steps_with_the_distortion_term(sphere, tmp_path):
    """lambda_distortion > 0: the step renders depth2 and logs the term (> 0 on the seeded hull)."""
    from polgs.config import FitConfig, replace
    from polgs.fit import Trainer

    cfg = replace(FitConfig(iterations=2), n_init=300, hull_grid=32, env_resolution=8, warmup=1,
                  lambda_distortion=0.01)
    tr = Trainer(sphere, tmp_path / "run", cfg, progress=False)
    st = tr.step(0)
    d = float(st.terms["distortion"].array[0]) if hasattr(st.terms["distortion"], "array") else float(st.terms["distortion"][0])
    assert np.isfinite(st.loss) and d > 0
    # distortion_start 0.5: off in the first half of the iterations, on from it
    late = replace(FitConfig(iterations=4), n_init=300, hull_grid=32, env_resolution=8, warmup=1,
                   lambda_distortion=0.01, distortion_start=0.5)
    tr = Trainer(sphere, tmp_path / "late", late, progress=False)
    assert "distortion" not in tr.step(0).terms and "distortion" not in tr.step(1).terms
    assert "distortion" in tr.step(2).terms


def test_antialiased_keeps_the_splat_integral():
    """model.raster_antialiased scales the opacity by sqrt(det Σ / det(Σ + lowpass I)) (Mip-Splatting's 2D
    filter): against closed form from the projected covariance, and then a splat whose peak alpha stays
    below the clamp integrates to the same total alpha, ∫ o G = o 2π sqrt(det Σ2D), for any dilation."""
    from polgs.camera import Camera
    from polgs.raster._project import ALPHA_MIN

    m = B.ad()
    cam = Camera(K=np.array([[40.0, 0, 32], [0, 40.0, 32], [0, 0, 1]]), w2c=np.eye(4), width=64, height=64)
    one = lambda v: m.Float(np.array([v], np.float32))  # noqa: E731
    tot = {}
    for lp in (0.3, 1.5):
        for aa in (False, True):
            out = render(cam, m.Array3f(one(0.02), one(-0.01), one(2.0)),
                         m.Array4f(one(0.9), one(0.3), one(0.1), one(0.0)), m.Array2f(one(0.06), one(0.04)),
                         one(0.3), m.TensorXf(np.zeros((1, 3), np.float32)), lowpass=lp, antialiased=aa)
            c = out.meta.projected.conic
            S = np.linalg.inv(np.array([[c.x[0], c.y[0]], [c.y[0], c.z[0]]], np.float64))
            o = float(out.meta.projected.opacity[0])
            if aa:
                S0 = S - lp * np.eye(2)
                np.testing.assert_allclose(o, 0.3 * np.sqrt(np.linalg.det(S0) / np.linalg.det(S)), rtol=1e-4)
            else:
                assert o == pytest.approx(0.3)
            alpha_sum = float(np.asarray(out.alpha.array, np.float64).sum())
            tot[lp, aa] = alpha_sum * o / (o - ALPHA_MIN)  # the mass without the cut tail
            # alpha < ALPHA_MIN is dropped: the tail G < ALPHA_MIN / o carries ALPHA_MIN / o of the mass
            np.testing.assert_allclose(alpha_sum, (o - ALPHA_MIN) * 2 * np.pi * np.sqrt(np.linalg.det(S)),
                                       rtol=0.005)
    assert tot[1.5, False] > 1.5 * tot[0.3, False]  # the plain dilation widens the splat's mass
    np.testing.assert_allclose(tot[1.5, True], tot[0.3, True], rtol=0.02)  # the antialiased one keeps it


def _projected_cov(scales, lowpass, dilation, quat=(0.9, 0.3, 0.1, 0.0)):
    """(Σ2D with its dilation, Σ2D without) of one surfel at 2 m in a 64² camera (f = 40 px); the one without
    is the "add" covariance less its 0.3 I (test_lowpass_is_the_covariance_dilation), as the inverse of an
    undilated edge-on conic is ill-conditioned in float32."""
    from polgs.camera import Camera

    m = B.ad()
    cam = Camera(K=np.array([[40.0, 0, 32], [0, 40.0, 32], [0, 0, 1]]), w2c=np.eye(4), width=64, height=64)
    one = lambda v: m.Float(np.array([v], np.float32))  # noqa: E731
    cov = []
    for lp, dil in ((lowpass, dilation), (LOWPASS, "add")):
        out = render(cam, m.Array3f(one(0.02), one(-0.01), one(2.0)), m.Array4f(*(one(q) for q in quat)),
                     m.Array2f(one(scales[0]), one(scales[1])), one(0.5), m.TensorXf(np.zeros((1, 3), np.float32)),
                     lowpass=lp, dilation=dil)
        c = out.meta.projected.conic
        cov.append(np.linalg.inv(np.array([[c.x[0], c.y[0]], [c.y[0], c.z[0]]], np.float64)))
    return cov[0], cov[1] - LOWPASS * np.eye(2)


@pytest.mark.parametrize("scales", [(0.002, 0.003), (0.2, 1e-5), (0.06, 0.04)],
                         ids=["sub-pixel", "edge-on line", "large"])
def test_area_dilation_lifts_only_small_splats_to_the_kernel_area(scales):
    """model.raster_dilation="area": Σ2D + d I with the least d >= 0 for which det >= lowpass². Against
    float64 closed form from the undilated covariance: a sub-pixel splat ends at det = lowpass² exactly
    (d solves the quadratic); an edge-on line (one axis ~0 px) also ends at det = lowpass², but its d is
    ~lowpass² / trace, far below lowpass, so it stays thin where "add" widens it by lowpass; a splat larger
    than the kernel keeps its own covariance (d = 0)."""
    lp = 0.3
    S, S0 = _projected_cov(scales, lp, "area")
    d = np.diag(S - S0)
    assert d[0] == pytest.approx(d[1], abs=1e-4) and abs((S - S0)[0, 1]) < 1e-4  # a multiple of I
    d = d.mean()
    det0, tr0 = np.linalg.det(S0), np.trace(S0)
    if det0 >= lp * lp:
        assert scales == (0.06, 0.04) and abs(d) < 1e-4
        return
    # closed form, independently: the positive root of d² + tr0 d + det0 - lp² = 0
    root = max(np.roots([1.0, tr0, det0 - lp * lp]).real)
    assert d == pytest.approx(root, rel=2e-3, abs=1e-6)
    assert np.linalg.det(S) == pytest.approx(lp * lp, rel=2e-3)
    if scales == (0.2, 1e-5):
        assert tr0 > 1.0 and d < 0.1 * lp  # the line gets a small fraction of the "add" dilation
        assert np.linalg.eigvalsh(S)[0] < 0.1 * np.linalg.eigvalsh(S0 + lp * np.eye(2))[0]  # width² far below "add"
    else:
        assert 0.5 * lp < d <= lp


def test_area_dilation_gradient_matches_finite_differences():
    """The closed form is differentiated by Dr.Jit's AD (the backward pass through `project`): its
    derivatives in trace and det against central differences in float64, on both sides of det = lowpass²."""
    import drjit as dr

    from polgs.raster._project import area_dilation

    m = B.ad()
    lp = 0.3
    tr = np.array([0.05, 0.2, 2.0, 5.0, 1.0])
    det = np.array([1e-4, 0.005, 0.01, 0.05, 0.2])  # the last one above lp² = 0.09: d = 0
    T, D = m.Float(tr.astype(np.float32)), m.Float(det.astype(np.float32))
    dr.enable_grad(T, D)
    d = area_dilation(T, D, lp)
    dr.backward(dr.sum(d))
    f = lambda t, q: np.where(lp * lp - q > 0, (-t + np.sqrt(t * t + 4 * (lp * lp - q))) / 2, 0.0)  # noqa: E731
    np.testing.assert_allclose(np.asarray(d, np.float64), f(tr, det), rtol=1e-5, atol=1e-7)
    h = 1e-6
    np.testing.assert_allclose(np.asarray(dr.grad(T), np.float64), (f(tr + h, det) - f(tr - h, det)) / (2 * h),
                               rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(np.asarray(dr.grad(D), np.float64), (f(tr, det + h) - f(tr, det - h)) / (2 * h),
                               rtol=1e-3, atol=1e-6)


def test_fit_renders_with_the_configured_dilation(render_calls, sphere, tmp_path):
    """model.raster_dilation reaches every render of a fit (training and the density control's weights)."""
    from polgs.config import FitConfig, replace
    from polgs.fit import Trainer

    cfg = replace(FitConfig(iterations=2), n_init=200, hull_grid=32, env_resolution=8, warmup=1,
                  raster_dilation="area")
    tr = Trainer(sphere, tmp_path / "area", cfg, progress=False)
    tr.step(0)
    tr.blending_weights(tr.model)
    assert len(render_calls) >= 2 and {k["dilation"] for k in render_calls} == {"area"}
    with pytest.raises(ValueError, match="dilation must be 'add' or 'area'"):
        _projected_cov((0.01, 0.01), 0.3, "widen")
