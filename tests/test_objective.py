"""The training objective (polgs.objective.objective): named weighted terms, their sum, the log."""

from __future__ import annotations

import json

import drjit as dr
import pytest

import loss_reference as ref_losses
from polgs import objective as Lo
from fit_settings import settings
from polgs.densify import DensifyConfig
from polgs.fit import Trainer


def _cfg(**kw):
    base = dict(iterations=8, n_init=500, hull_grid=32, warmup=2, env_resolution=8, log_every=1,
                checkpoint_every=100, mesh="none", threads=1,
                lambda_opacity=0.01,  # the official opacity regularizer (off by default): every term on here
                densify=DensifyConfig(start=2, stop=8, interval=1, grad_threshold=0.0, opacity_reset_every=6,
                                         budget_per_pixel=0.0))
    base.update(kw)
    return settings(**base)


def _f(x):
    return float(x.array[0]) if hasattr(x, "array") else float(x[0])


def test_terms_sum_to_the_total_and_follow_the_schedule(sphere, tmp_path, restore_threads):
    tr = Trainer(sphere, tmp_path / "run", *_cfg(), progress=False)
    dv = tr.dev[0]
    with dr.suspend_grad():
        before, t0 = Lo.objective(tr.cfg, 0, tr.render_view(dv, 0), dv, tr.aop_targets[0])
        r = tr.render_view(dv, 5)
        total, terms = Lo.objective(tr.cfg, 5, r, dv, tr.aop_targets[0])
    assert set(t0) == {"rgb", "depth_normal", "curvature", "mask", "opacity"}  # warm-up: no pol, no AoP
    assert set(terms) == set(t0) | {"pol", "aop"}
    assert _f(total) == pytest.approx(sum(_f(v) for v in terms.values()), rel=1e-6)
    # the official mask term, its dilation precomputed per view, equals the reference mask_loss
    m = type(r.raster.alpha)
    H, W = r.raster.alpha.shape
    ref = ref_losses.mask_loss(m(r.raster.alpha.array, shape=(H, W, 1)), m(dv.mask.array, shape=(H, W, 1)))
    assert _f(terms["mask"]) == pytest.approx(tr.cfg.objective.lambda_mask * _f(ref), rel=1e-5, abs=1e-9)
    # weights: a term scales with its weight, and weight 0 leaves it out
    cfg2, _ = _cfg(lambda_pol=2 * tr.cfg.objective.lambda_pol, lambda_curv=0.0)
    with dr.suspend_grad():
        _, t2 = Lo.objective(cfg2, 5, r, dv, tr.aop_targets[0])
    assert "curvature" not in t2
    assert _f(t2["pol"]) == pytest.approx(2 * _f(terms["pol"]), rel=1e-5)


def test_the_log_has_every_term_and_the_density_counts(sphere, tmp_path, restore_threads):
    Trainer(sphere, tmp_path / "run", *_cfg(), progress=False).run()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 8
    last = log[-1]
    for k in ("l_rgb", "l_depth_normal", "l_curvature", "l_mask", "l_opacity", "l_pol", "l_aop"):
        assert k in last, k
    terms = sum(v for k, v in last.items() if k.startswith("l_"))
    assert last["loss"] == pytest.approx(terms, rel=1e-5)
    assert "l_pol" not in log[0]  # before the warm-up
    assert sum(r["cloned"] + r["split"] for r in log) > 0  # densification happened and was logged
    assert sum(r["opacity_resets"] for r in log) == 1  # the reset at iteration 6


@pytest.fixture(scope="module")
def small_sphere(tmp_path_factory):
    """The analytic sphere small in its images (2 views of 128² at a 70° field of view): its loss crop is
    ~56 % of the image, so a --render-crop view really is a window."""
    from analytic_scene import make_sphere_dataset
    from polgs.dataset import load_dataset

    root = tmp_path_factory.mktemp("small_sphere") / "ds"
    make_sphere_dataset(root, n_views=2, size=128, fov=70)
    return load_dataset(root)


@pytest.mark.parametrize("pol_loss", ["normalized", "l1"])
def test_render_crop_is_the_full_objective_inside_the_crop(small_sphere, tmp_path, restore_threads, pol_loss):
    """--render-crop (objective.render_crop) trains on each view's loss-crop window: where the full render
    has no alpha outside the crop, the window's render is the full one's inside it, and every term and
    every parameter's gradient is the full image's (the means over pixels rescaled by DeviceView.area;
    mask_bce less its floor -log(1 - eps) on the pixels outside), and so are density control's statistics
    (the screen-space gradient in the whole image's NDC units, the radii). Mask-normalized terms (the
    normalized L_pol, the AoP term) are not rescaled; a wrong rescaling of either kind fails here."""
    import numpy as np

    from polgs.views import loss_crop

    cfg, run = settings(iterations=20, n_init=3000, threads=1, render_crop=True, pol_loss=pol_loss,
                        lambda_mask_bce=0.1, lambda_distortion=0.1, lambda_opacity=0.01)
    tr = Trainer(small_sphere, tmp_path / "run", cfg, run, progress=False)
    it = cfg.objective.warmup + 1  # every term on
    dv_full, dv_crop = tr.dev[0], tr.train_views(it)[0][0]
    y0, y1, x0, x1 = loss_crop(tr.views[0].mask)
    H, W = tr.views[0].mask.shape
    assert (dv_crop.camera.height, dv_crop.camera.width) == (y1 - y0, x1 - x0) and dv_full.camera.width == W
    assert dv_crop.area == pytest.approx((y1 - y0) * (x1 - x0) / (H * W)) and dv_crop.area < 0.7

    def run_view(dv, aop):
        for p in tr.params.values():
            dr.clear_grad(p)
        r = tr.render_view(dv, it)
        total, terms = Lo.objective(tr.cfg, it, r, dv, aop, tr.band_prior(dv))
        dr.backward(total)
        _, grad2d, radii = tr.read_loss(it, total, r.raster, dv)  # density control's statistics
        grads = {k: np.array(dr.grad(p)) for k, p in tr.params.items()}
        return r, {k: _f(v) for k, v in terms.items()}, {**grads, "grad2d": grad2d, "radii": radii}

    rf, tf, gf = run_view(dv_full, tr.aop_targets[0])
    rc, tc, gc = run_view(dv_crop, tr.train_views(it)[1][0])
    alpha = np.array(rf.raster.alpha.array).reshape(H, W)
    inside = np.zeros((H, W), bool)
    inside[y0:y1, x0:x1] = True
    assert alpha[inside].max() > 0.5 and alpha[~inside].max() == 0  # the identity's premise, not vacuous
    for name in ("s0", "s1", "s2"):
        np.testing.assert_allclose(np.array(getattr(rc, name)), np.array(getattr(rf, name))[y0:y1, x0:x1],
                                   atol=1e-5)
    assert set(tc) == set(tf) >= {"rgb", "depth_normal", "curvature", "pol", "aop", "band", "mask", "mask_bce",
                                  "distortion", "opacity"}
    eps = 1e-4  # polgs.losses.alpha_bce's clamp: an empty pixel still costs -log(1 - eps)
    floor = tr.cfg.objective.lambda_mask_bce * (~inside).sum() / (H * W) * -np.log1p(-eps)
    for k in tf:
        want = tf[k] - (floor if k == "mask_bce" else 0.0)
        assert tc[k] == pytest.approx(want, rel=2e-4, abs=1e-9), k
    for k in gf:
        np.testing.assert_allclose(gc[k], gf[k], rtol=1e-3, atol=1e-4 * np.abs(gf[k]).max() + 1e-12, err_msg=k)


def test_render_crop_fits_and_writes_full_images(small_sphere, tmp_path, restore_threads):
    """A --render-crop fit (polgs.api.fit) runs through its schedule on the windows and writes full-size renders."""
    import numpy as np

    from polgs.api import fit
    from polgs.outputs import read_render

    fit(small_sphere, tmp_path / "run", *_cfg(render_crop=True))
    assert json.loads((tmp_path / "run" / "config.json").read_text())["objective"]["render_crop"] is True
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 8 and all(np.isfinite(r["loss"]) for r in log) and "l_pol" in log[-1]
    for v in small_sphere.views:
        r = read_render(tmp_path / "run", v.name)
        assert r["alpha"].shape == (v.camera.height, v.camera.width) == r["s"].shape[1:3]
        assert r["alpha"].max() > 0.05  # the sphere is there (eight iterations, an opacity reset at the sixth)


def test_render_crop_cuts_every_coarse_level_to_its_own_crop(tmp_path, restore_threads):
    """--render-crop with --coarse-to-fine: a coarse level's views are the binned views' own loss-crop
    windows (camera, area, AoP weights), and the full level is the trainer's cropped views."""
    import numpy as np

    from analytic_scene import make_sphere_dataset
    from polgs.azimuth import make_target
    from polgs.coarse import bin_view
    from polgs.dataset import load_dataset
    from polgs.views import loss_crop

    make_sphere_dataset(tmp_path / "ds", n_views=2, size=256, fov=70)
    cfg, run = settings(iterations=20, n_init=500, hull_grid=32, threads=1, render_crop=True, coarse_to_fine=(10,))
    tr = Trainer(load_dataset(tmp_path / "ds"), tmp_path / "run", cfg, run, progress=False)
    dev, aops = tr.train_views(0)
    b = bin_view(tr.views[0], 2)
    y0, y1, x0, x1 = loss_crop(b.mask)
    want = b.camera.window(y0, y1, x0, x1)
    assert (dev[0].camera.width, dev[0].camera.height) == (want.width, want.height) == (x1 - x0, y1 - y0)
    np.testing.assert_allclose(dev[0].camera.K, want.K)
    assert dev[0].area == pytest.approx((y1 - y0) * (x1 - x0) / b.mask.size) and dev[0].area < 0.7
    assert aops[0].weight_sum == pytest.approx(make_target(b, cfg.objective.aop_dop_min).weight_sum, rel=1e-6)
    full, _ = tr.train_views(10)
    assert full is tr.train_dev and full[0].area < 0.7


def test_the_step_gradient_is_the_sum_of_its_terms(small_sphere, tmp_path, restore_threads):
    """dr.backward of the total objective gives every parameter the sum of the gradients that each term
    alone gives: the rasterizer's normal image feeds the pBRDF and the AoP and band terms (unraveled per
    pixel) and the depth-normal and curvature terms (sliced); with Dr.Jit 1.5's dr.unravel the sliced
    terms' normal gradients were overwritten (tests/test_unravel.py), and this fails."""
    import numpy as np

    cfg, run = settings(iterations=20, n_init=3000, threads=1)
    tr = Trainer(small_sphere, tmp_path / "run", cfg, run, progress=False)
    it = cfg.objective.warmup + 1  # every term on
    dev, aops = tr.train_views(it)

    def grads(pick):
        for p in tr.params.values():
            dr.clear_grad(p)
        r = tr.render_view(dev[0], it)
        total, terms = Lo.objective(tr.cfg, it, r, dev[0], aops[0], tr.band_prior(dev[0]))
        dr.backward(pick(total, terms))
        return {k: np.array(dr.grad(p)) for k, p in tr.params.items()}, sorted(terms)

    total, names = grads(lambda t, _: t)
    assert {"depth_normal", "curvature", "aop", "band", "pol", "rgb"} <= set(names)
    parts = [grads(lambda _, terms, k=k: terms[k])[0] for k in names]
    for k in ("means", "quats", "log_scales", "opacity_logit"):
        want = sum(p[k] for p in parts)
        assert np.abs(total[k] - want).max() <= 1e-4 * np.abs(want).max(), k
    curv = parts[names.index("curvature")]["quats"]
    assert np.abs(curv).max() > 0  # the curvature term alone moves the rotations (not vacuous)


def test_the_parameter_leaves_plain_scatter_gives_the_additive_gradients(small_sphere, tmp_path, monkeypatch,
                                                                           restore_threads):
    """A training step's parameter gradients with the leaves' unravels as plain-scatter permutations
    (polgs.model.SOLE_READER, the default) are those of the additive unravel, bit for bit: nothing else on
    the AD graph reads a parameter leaf (polgs._xp.unravel's sole_reader)."""
    import numpy as np

    from polgs import model as M

    cfg, run = settings(iterations=20, n_init=3000, threads=1)
    tr = Trainer(small_sphere, tmp_path / "run", cfg, run, progress=False)
    it = cfg.objective.warmup + 1  # every term on
    dev, aops = tr.train_views(it)

    def grads(sole: bool):
        monkeypatch.setattr(M, "SOLE_READER", sole)
        for p in tr.params.values():
            dr.clear_grad(p)
        r = tr.render_view(dev[0], it)
        total, _ = Lo.objective(tr.cfg, it, r, dev[0], aops[0], tr.band_prior(dev[0]))
        dr.backward(total)
        return {k: np.array(dr.grad(p)) for k, p in tr.params.items()}

    ref, fast = grads(False), grads(True)
    for k in M.GROUPS:
        assert np.abs(ref[k]).max() > 0, k  # every group is trained by this step (not vacuous)
        np.testing.assert_array_equal(fast[k], ref[k], err_msg=k)
