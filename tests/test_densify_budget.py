"""Density control that follows the data: the surfel budget (surfels per observed mask pixel over
all views) holds at 64², 128² and 256², and the gradient threshold scales with the image size."""

import numpy as np
import pytest

from analytic_scene import make_sphere_dataset
from fit_settings import settings
from polgs.dataset import load_dataset
from polgs.densify import DensifyConfig, Densifier, scaled_grad_threshold, surfel_budget
from polgs.fit import Trainer


def _greedy(**kw):
    """Densify every 10 iterations, everything observed counts as hot: without a cap the model doubles."""
    base = dict(start=10, stop=1000, interval=10, grad_threshold=1e-12, grad_threshold_res=0,
                opacity_reset_every=0, budget_per_pixel=0.2)
    base.update(kw)
    return DensifyConfig(**base)


def _fit(ds_dir, out, dens, iterations=60):
    cfg, run = settings(iterations=iterations, n_init=100, hull_grid=32, env_resolution=8, warmup=1000,
                        lambda_dssim=0.0, lambda_dn=0.0, lambda_curv=0.0, densify=dens, checkpoint_every=10**6)
    tr = Trainer(load_dataset(ds_dir), out, cfg, run, progress=False)
    # the data-aware strategy, as the trainer builds it when it passes its views
    tr.densifier = Densifier(cfg.densify, tr.extent, tr.model.n, seed=cfg.seed, views=tr.views)
    counts = [tr.model.n]
    for it in range(iterations):
        counts.append(tr.step(it).n)
    return tr, counts


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    root = tmp_path_factory.mktemp("budget")
    out = {}
    for size in (64, 128, 256):
        make_sphere_dataset(root / f"s{size}", n_views=3, size=size)
        out[size] = root / f"s{size}"
    return out


@pytest.mark.parametrize("size", [64, 128, 256])
def test_count_stays_within_budget(spheres, tmp_path, size):
    tr, counts = _fit(spheres[size], tmp_path / "run", _greedy())
    budget = tr.densifier.budget
    masks = [v.mask for v in tr.views]
    assert budget == round(0.2 * sum(int(m.sum()) for m in masks))
    assert max(counts) <= budget, f"{size}²: {max(counts)} surfels, budget {budget}"
    assert max(counts) > 100, "nothing grew: the test would not exercise densification"
    d = Densifier(DensifyConfig(), tr.extent, 1, views=tr.views)  # defaults: threshold scaled to the size
    assert d.grad_threshold == pytest.approx(1e-4 * 256 / size)


def test_budget_binds_where_data_is_small(spheres, tmp_path):
    """At 64² the greedy schedule outgrows the budget without it (control) and stops at it with it."""
    _, free = _fit(spheres[64], tmp_path / "free", _greedy(budget_per_pixel=0))
    tr, capped = _fit(spheres[64], tmp_path / "capped", _greedy())
    assert max(free) > 1.5 * tr.densifier.budget
    assert max(capped) <= tr.densifier.budget and max(capped) >= 0.8 * tr.densifier.budget


def test_budget_scales_with_observed_pixels():
    cfg = DensifyConfig(budget_per_pixel=0.5, max_surfels=10**9)
    m64 = np.zeros((64, 64), bool)
    m64[16:48, 16:48] = True
    m256 = np.kron(m64, np.ones((4, 4), bool))
    assert surfel_budget(cfg, [m64] * 8) == 0.5 * 32 * 32 * 8
    assert surfel_budget(cfg, [m256] * 8) == 16 * surfel_budget(cfg, [m64] * 8)
    assert surfel_budget(cfg, [m64] * 16) == 2 * surfel_budget(cfg, [m64] * 8)
    assert surfel_budget(DensifyConfig(budget_per_pixel=0.5, max_surfels=1000), [m256] * 8) == 1000
    assert surfel_budget(DensifyConfig(budget_per_pixel=0), [m64]) == DensifyConfig().max_surfels


def test_gradient_threshold_scales_with_resolution():
    cfg = DensifyConfig(grad_threshold=1e-4, grad_threshold_res=256)
    assert scaled_grad_threshold(cfg, 256, 256) == pytest.approx(1e-4)
    assert scaled_grad_threshold(cfg, 64, 64) == pytest.approx(4e-4)
    assert scaled_grad_threshold(cfg, 512, 128) == pytest.approx(1e-4)
    assert scaled_grad_threshold(DensifyConfig(grad_threshold=1e-4, grad_threshold_res=0), 64, 64) == 1e-4


def test_observe_accumulates_visible_surfels_only():
    """Densifier.observe (in-place np.add/where) equals the plain boolean-indexed accumulation."""
    from polgs.densify import DensifyConfig, Densifier

    rng = np.random.default_rng(0)
    n = 1000
    d = Densifier(DensifyConfig(), extent=1.0, n=n)
    acc, cnt, mr = np.zeros(n), np.zeros(n), np.zeros(n)
    for _ in range(3):
        g = rng.uniform(size=n)
        r = np.where(rng.uniform(size=n) < 0.6, rng.uniform(1, 5, n), 0.0)
        d.observe(g, r)
        vis = r > 0
        acc[vis] += g[vis]
        cnt[vis] += 1
        mr = np.maximum(mr, r)
    np.testing.assert_array_equal(d.state.grad_accum, acc)
    np.testing.assert_array_equal(d.state.count, cnt)
    np.testing.assert_array_equal(d.state.max_radius, mr)
    assert set(np.unique(cnt)) == {0, 1, 2, 3}  # surfels hidden in none, some and all of the views
