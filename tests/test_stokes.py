"""Stokes algebra against closed forms: polarizer identities, frame rotation, LSQ vs four-angle."""

import numpy as np

from polgs.stokes import (
    angle_diff,
    aop,
    dop,
    polarizer_images_to_stokes,
    polarizer_intensity,
    rotate_stokes,
    stokes_from_polarizer_lsq,
    stokes_to_polarizer_images,
)

rng = np.random.default_rng(1)


def _random_stokes(n=100):
    s0 = rng.uniform(0.1, 2.0, n)
    p = rng.uniform(0, 1, n)
    a = rng.uniform(-np.pi / 2, np.pi / 2, n)
    return s0, s0 * p * np.cos(2 * a), s0 * p * np.sin(2 * a), p, a


def test_four_angle_roundtrip():
    s0, s1, s2, p, a = _random_stokes()
    r0, r1, r2 = polarizer_images_to_stokes(*stokes_to_polarizer_images(s0, s1, s2))
    np.testing.assert_allclose([r0, r1, r2], [s0, s1, s2], rtol=1e-12)
    np.testing.assert_allclose(dop(s0, s1, s2), p, atol=1e-12)
    np.testing.assert_allclose(angle_diff(aop(s1, s2), a), 0, atol=1e-12)


def test_malus_law():
    # Fully polarized light at angle a behind a polarizer at b: I = s0 cos²(a - b).
    s0, s1, s2, _, a = _random_stokes()
    s1, s2 = s0 * np.cos(2 * a), s0 * np.sin(2 * a)
    b = 0.3
    i = stokes_to_polarizer_images(s0, s1, s2, [np.degrees(b)])[0]
    np.testing.assert_allclose(i, s0 * np.cos(a - b) ** 2, rtol=1e-12, atol=1e-14)


def test_lsq_matches_four_angle_and_handles_other_angles():
    s0, s1, s2, _, _ = _random_stokes()
    ims = stokes_to_polarizer_images(s0, s1, s2)
    np.testing.assert_allclose(stokes_from_polarizer_lsq(ims, [0, 45, 90, 135]), [s0, s1, s2], rtol=1e-10)
    angles = [10, 70, 130]
    ims = stokes_to_polarizer_images(s0, s1, s2, angles)
    np.testing.assert_allclose(stokes_from_polarizer_lsq(ims, angles), [s0, s1, s2], rtol=1e-9)


def test_rotation_shifts_aop_and_keeps_dop():
    s0, s1, s2, p, a = _random_stokes()
    theta = 0.4
    r1, r2 = rotate_stokes(s1, s2, theta)
    np.testing.assert_allclose(angle_diff(aop(r1, r2), a - theta), 0, atol=1e-12)
    np.testing.assert_allclose(dop(s0, r1, r2), p, atol=1e-12)
    b1, b2 = rotate_stokes(r1, r2, -theta)
    np.testing.assert_allclose([b1, b2], [s1, s2], atol=1e-12)


def test_polarizer_identities():
    """Four polarizer images give back s0, s1, s2; AoP and DoP of a known linear polarization; Malus's law."""
    r = np.random.default_rng(1)
    s0 = r.uniform(0.5, 2, 100)
    lin = r.uniform(0, 1, 100) * s0
    ang = r.uniform(-np.pi / 2, np.pi / 2, 100)
    s1, s2 = lin * np.cos(2 * ang), lin * np.sin(2 * ang)
    I = [polarizer_intensity(s0, s1, s2, np.radians(a)) for a in (0, 45, 90, 135)]
    assert np.allclose((I[0] + I[1] + I[2] + I[3]) / 2, s0)
    assert np.allclose(I[0] - I[2], s1) and np.allclose(I[1] - I[3], s2)
    assert np.allclose(aop(s1, s2), ang) and np.allclose(dop(s0, s1, s2), lin / s0)
    # Malus: the maximum over the polarizer angle is at the AoP and equals (s0 + |s_lin|)/2
    a = np.linspace(-np.pi / 2, np.pi / 2, 3601)[:, None]
    Ia = polarizer_intensity(s0, s1, s2, a)
    assert np.allclose(Ia.max(0), (s0 + lin) / 2, atol=1e-6)
    assert np.all(np.abs(((a[Ia.argmax(0), 0] - ang + np.pi / 2) % np.pi) - np.pi / 2) < 2e-3)
