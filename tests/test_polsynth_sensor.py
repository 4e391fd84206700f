"""The polarization-camera model: noise statistics, quantization, saturation, the four-angle Stokes
estimate, and the raw mosaic layout."""

import numpy as np
import pytest

from polgs.interop.raw import demosaic, mosaic_pattern, raw_to_stokes
from polsynth.sensor import ANGLES, MOSAIC_LAYOUT, SensorModel, mosaic, simulate


def test_noise_statistics():
    m = SensorModel(full_well=20000, exposure=10000, read_noise=5.0, bits=12)
    rng = np.random.default_rng(0)
    I = 0.3  # -> 3000 electrons
    dn = m.capture(np.full(200_000, I), rng)
    g = m.dn_per_electron
    assert dn.mean() == pytest.approx(g * 3000, rel=2e-3)
    # shot (Poisson) + read noise in electrons, then gain; quantization adds 1/12 DN^2
    var_ref = g ** 2 * (3000 + 5.0 ** 2) + 1 / 12
    assert dn.var() == pytest.approx(var_ref, rel=0.03)
    # read noise alone at zero signal, before clipping at 0 hides half of it: use a pedestal-free check
    m0 = SensorModel(full_well=20000, exposure=10000, read_noise=0.0, bits=12)
    assert m0.capture(np.full(1000, 0.0), rng).max() == 0


def test_quantization_and_saturation():
    rng = np.random.default_rng(1)
    for bits in (8, 12):
        m = SensorModel(full_well=1000, exposure=1000, read_noise=1.0, bits=bits)
        dn = m.capture(np.linspace(0, 2, 5000), rng)
        assert np.all(dn == np.round(dn)) and dn.min() >= 0 and dn.max() == 2 ** bits - 1
        assert len(np.unique(dn)) <= 2 ** bits
        assert (dn[-100:] == 2 ** bits - 1).all()  # above the full well: saturated
    m8 = SensorModel(full_well=1000, exposure=1000, read_noise=0.0, bits=8)
    step = m8.to_radiance(1.0)
    assert step == pytest.approx(1 / 255)


def test_four_angle_stokes_estimate():
    """Noise-free limit: the four-angle formula recovers s0..s2 to the quantization step; with noise,
    the estimate is unbiased and its scatter matches the model."""
    rng = np.random.default_rng(2)
    H, W = 16, 20
    s0 = rng.uniform(0.2, 0.8, (H, W, 3))
    dop, aop = rng.uniform(0, 0.9, (H, W, 3)), rng.uniform(0, np.pi, (H, W, 3))
    s = np.stack([s0, s0 * dop * np.cos(2 * aop), s0 * dop * np.sin(2 * aop), np.zeros_like(s0)])
    fine = SensorModel(full_well=1e12, exposure=1e12, read_noise=0.0, bits=16)  # shot noise << 1 DN
    dn, est = simulate(s, fine, rng)
    assert set(dn) == set(ANGLES)
    q = fine.to_radiance(1.0)
    np.testing.assert_allclose(est[:3], s[:3], atol=3 * q + 1e-6)
    assert (est[3] == 0).all()
    noisy = SensorModel(full_well=10000, exposure=10000, read_noise=3.0, bits=12)
    ests = np.stack([simulate(s, noisy, rng)[1] for _ in range(40)])
    np.testing.assert_allclose(ests.mean(0)[:3].mean(), s[:3].mean(), atol=2e-4)
    # var(s1) = var(I0) + var(I90) ~ (I0 + I90) / exposure = s0 / exposure (shot-noise dominated)
    v = ests[:, 1].var(0).mean()
    assert v == pytest.approx((s0 / 10000).mean(), rel=0.15)


def test_mosaic_layout_round_trip():
    rng = np.random.default_rng(3)
    H, W = 8, 12
    imgs = {a: rng.integers(0, 4096, (H, W, 3)).astype(float) for a in ANGLES}
    raw = mosaic(imgs)
    ang, col = mosaic_pattern(height=H, width=W, channels=3)
    assert raw.shape == (H, W)
    for y in range(H):
        for x in range(W):
            assert raw[y, x] == imgs[ang[y, x]][y, x, col[y, x]]
    # every 2x2 superpixel holds all four angles; the colour filter is RGGB over 4x4 pixels
    assert ang[0, 0] == MOSAIC_LAYOUT[0][0] == 90 and ang[1, 1] == 0 and ang[0, 1] == 45 and ang[1, 0] == 135
    assert all(sorted(ang[y:y + 2, x:x + 2].ravel()) == sorted(ANGLES) for y in (0, 2) for x in (0, 4))
    assert col[0:2, 0:2].tolist() == [[0, 0], [0, 0]] and col[0, 2] == 1 and col[2, 0] == 1 and col[2, 2] == 2
    # the reader takes the colour mosaic apart again: binned RGGB Stokes = the Stokes of each 4x4 cell
    # (G the mean of its two green blocks)
    s = raw_to_stokes(raw / 4095, method="bin", color="rggb")
    blocks = {c: [(dy, dx) for dy in range(2) for dx in range(2) if col[2 * dy, 2 * dx] == c] for c in range(3)}
    for c in range(3):
        def cell(a):
            dy, dx = next((i, j) for i in range(2) for j in range(2) if MOSAIC_LAYOUT[i][j] == a)
            return np.mean([imgs[a][2 * by + dy::4, 2 * bx + dx::4, c] for by, bx in blocks[c]], 0) / 4095

        np.testing.assert_allclose(s[1, :, :, c], cell(0) - cell(90), atol=1e-6)
        np.testing.assert_allclose(s[2, :, :, c], cell(45) - cell(135), atol=1e-6)
    mono = mosaic({a: v[..., :1] for a, v in imgs.items()})
    bins, angles = demosaic(mono, method="bin")
    np.testing.assert_array_equal(bins[angles.index(0.0)], imgs[0][1::2, 1::2, 0])
