"""The cube map's pre-filtered pyramid (roughness): box levels, seams, trilinear lookup, GGX reference."""

from __future__ import annotations

import drjit as dr
import numpy as np
import pytest

from polgs import backend
from polgs.envmap import (EnvironmentCubemap, mip_child_tables, mip_resolutions, roughness_to_level,
                          texel_directions)


@pytest.fixture(autouse=True)
def _llvm():
    backend.set_backend("llvm")


def _vec(a):
    m = backend.ad()
    a = np.asarray(a, np.float64)
    return m.Array3f(*[m.Float(a[:, i]) for i in range(3)])


def _np(v):
    return np.stack([np.asarray(v[i]) for i in range(3)], -1).astype(np.float64)


def _dirs(n, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_mip_resolutions_and_children():
    assert mip_resolutions(64) == [64, 32, 16, 8, 4, 2, 1]
    assert mip_resolutions(12) == [12, 6, 3]
    ch = mip_child_tables(4)  # every texel of the size-4 level is the child of exactly one coarse texel
    assert ch.shape == (4, 6 * 2 * 2)
    assert sorted(ch.ravel().tolist()) == list(range(6 * 4 * 4))
    with pytest.raises(ValueError):
        mip_child_tables(3)


def test_pyramid_levels_are_box_means_of_the_activated_texels():
    R = 8
    raw = np.random.default_rng(1).uniform(-2, 0, size=(6, R, R, 3))
    e = EnvironmentCubemap(R, activation="exp", texels=raw)
    pyr = np.asarray(e.pyramid()).reshape(-1, 3)
    level = np.exp(raw)
    off = 0
    for k, Rk in enumerate(mip_resolutions(R)):
        P = Rk + 2
        got = pyr[off:off + 6 * P * P].reshape(6, P, P, 3)[:, 1:-1, 1:-1]  # drop the seam border
        np.testing.assert_allclose(got, level, rtol=2e-6, err_msg=f"level {k}")
        off += 6 * P * P
        if Rk > 1:
            level = level.reshape(6, Rk // 2, 2, Rk // 2, 2, 3).mean((2, 4))
    assert off == len(pyr)


def test_level_zero_is_bilinear_on_radiance():
    R = 8
    raw = np.random.default_rng(2).uniform(-2, 0.5, size=(6, R, R, 3))
    e = EnvironmentCubemap(R, activation="exp", texels=raw)
    ref = EnvironmentCubemap(R, activation="none", texels=np.exp(raw))  # same bilinear, no activation
    D = _vec(_dirs(2000))
    m = backend.ad()
    np.testing.assert_allclose(_np(e.lookup_level(D, m.Float(np.zeros(2000)))), _np(ref.lookup(D)), rtol=1e-5)


def test_constant_map_is_constant_at_every_level():
    R = 16
    e = EnvironmentCubemap(R, activation="exp", texels=np.full((6, R, R, 3), np.log(0.7)))
    m = backend.ad()
    lv = np.random.default_rng(3).uniform(0, e.n_levels - 1, 3000)
    got = _np(e.lookup_level(_vec(_dirs(3000, 3)), m.Float(lv)))
    np.testing.assert_allclose(got, 0.7, rtol=1e-5)


@pytest.mark.parametrize("level", [0.0, 1.5, 2.0, 3.7])
def test_every_level_is_seamless(level):
    """Directions just either side of every cube edge and corner give the same filtered radiance."""
    R = 16
    e = EnvironmentCubemap(R, activation="exp", seed=4)
    m = backend.ad()
    rng = np.random.default_rng(5)
    base = []
    for _ in range(400):  # points on cube edges: two coordinates at +-1, one free
        p = rng.uniform(-1, 1, 3)
        i, j = rng.choice(3, 2, replace=False)
        p[i], p[j] = rng.choice([-1, 1]), rng.choice([-1, 1])
        base.append(p)
    base = np.array(base)
    eps = 1e-6  # a seam jump would be ~0.1; the map's slope over 1e-6 is ~1e-5
    a = base + eps * rng.normal(size=base.shape)
    b = base + eps * rng.normal(size=base.shape)
    va = _np(e.lookup_level(_vec(a), m.Float(np.full(len(a), level))))
    vb = _np(e.lookup_level(_vec(b), m.Float(np.full(len(b), level))))
    scale = np.abs(va).max()
    assert np.abs(va - vb).max() < 1e-3 * scale


def test_lookup_level_gradients_match_finite_differences():
    R = 8
    e = EnvironmentCubemap(R, activation="exp", seed=6)
    m = backend.ad()
    d = _dirs(64, 7)
    lv0 = np.random.default_rng(8).uniform(0.2, 2.8, 64)
    lv0 = np.where(np.abs(lv0 - np.round(lv0)) < 0.05, lv0 + 0.1, lv0)  # away from the level kinks
    lv = m.Float(lv0)
    dr.enable_grad(lv)
    w = np.random.default_rng(9).normal(size=(64, 3))
    out = e.lookup_level(_vec(d), lv)
    dr.backward(dr.sum(dr.sum(out * _vec(w))))
    g = np.asarray(dr.grad(lv))
    h = 1e-3

    def f(x):
        return (_np(e.lookup_level(_vec(d), m.Float(x))) * w).sum(1)

    fd = (f(lv0 + h) - f(lv0 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=2e-2, atol=2e-3)
    # and w.r.t. the texels (one random texel)
    e.texels = m.Float(e.texels.numpy())
    dr.enable_grad(e.texels)
    out = e.lookup_level(_vec(d), m.Float(lv0))
    dr.backward(dr.sum(dr.sum(out * _vec(w))))
    gt = np.asarray(dr.grad(e.texels))
    raw = e.texels.numpy().astype(np.float64)
    k = int(np.argmax(np.abs(gt)))

    def ft(delta):
        r = raw.copy()
        r[k] += delta
        e2 = EnvironmentCubemap(R, activation="exp", texels=r.reshape(6, R, R, 3))
        return float((_np(e2.lookup_level(_vec(d), m.Float(lv0))) * w).sum())

    np.testing.assert_allclose(gt[k], (ft(1e-2) - ft(-1e-2)) / 2e-2, rtol=2e-2)


def test_roughness_to_level():
    a = np.linspace(0, 1, 50)
    lv = roughness_to_level(a, 64, 7)
    assert lv[0] == 0 and np.all(np.diff(lv) >= 0) and lv.max() == 6
    assert roughness_to_level(0.05, 64, 7) == pytest.approx(np.log2(1 + 2 * 0.05 * 64))


def _ggx_prefiltered(env_fn, r, alpha, rng, n=100_000):
    """Monte-Carlo GGX pre-filtered radiance along r (split-sum, n = v = r): an independent reference."""
    a = np.array([1.0, 0, 0]) if abs(r[0]) < 0.9 else np.array([0, 1.0, 0])
    t = np.cross(r, a)
    t /= np.linalg.norm(t)
    b = np.cross(r, t)
    xi1, xi2 = rng.random(n), rng.random(n)
    th = np.arctan(alpha * np.sqrt(xi1 / (1 - xi1)))  # GGX half-vector sampling, D cos(theta_h) pdf
    ph = 2 * np.pi * xi2
    h = (np.sin(th) * np.cos(ph))[:, None] * t + (np.sin(th) * np.sin(ph))[:, None] * b + np.cos(th)[:, None] * r
    w = 2 * (h @ r)[:, None] * h - r
    wt = np.maximum(w @ r, 0)
    return (env_fn(w) * wt).sum() / wt.sum()


def test_rough_lookup_matches_a_ggx_prefiltered_reference():
    """A bright 0.25-rad lobe in a dim sky, seen at GGX roughness 0.05-0.2: the pyramid's trilinear lookup
    follows the Monte-Carlo GGX reference within 15 % rms, and far better than the sharp map does."""
    R = 64
    c = np.array([0.3, 0.2, 0.93])
    c /= np.linalg.norm(c)

    def env_fn(w):
        return 0.2 + 5.0 * np.exp(-(np.arccos(np.clip(w @ c, -1, 1)) / 0.25) ** 2)

    vals = env_fn(texel_directions(R).reshape(-1, 3)).reshape(6, R, R, 1).repeat(3, -1)
    e = EnvironmentCubemap(R, activation="exp", texels=np.log(vals))
    m = backend.ad()
    t = np.cross(c, [1.0, 0, 0])
    t /= np.linalg.norm(t)
    dirs = np.array([np.cos(x) * c + np.sin(x) * t for x in (0.0, 0.15, 0.3, 0.45)])
    rng = np.random.default_rng(0)
    for alpha in (0.05, 0.1, 0.2):
        ref = np.array([_ggx_prefiltered(env_fn, d, alpha, rng) for d in dirs])
        got = _np(e.specular(_vec(-dirs), _vec(dirs), m.Float(np.full(4, alpha))))[:, 0]  # reflect(-r, r) = r
        sharp = _np(e.specular(_vec(-dirs), _vec(dirs)))[:, 0]
        err = np.sqrt(np.mean(((got - ref) / ref) ** 2))
        err_sharp = np.sqrt(np.mean(((sharp - ref) / ref) ** 2))
        assert err < 0.15, (alpha, got, ref)
        assert err < 0.5 * err_sharp, (alpha, err, err_sharp)
