"""The world-z frame of the official PANDORA/NeRSP/PolGS renderers against ours, checked independently."""

import numpy as np
import pytest

from polgs.camera import Camera, intrinsics_from_fov, look_at, stokes_frame
from polgs.interop.frames import from_frame, rotation_to_frame, to_frame
from polgs.stokes import angle_diff, aop

from interop_data import cameras


def _frame_axes(kind, d, z=np.array([0.0, 0, 1]), cam=None):
    """First and second axis of a frame, built here from its definition (not from polgs.interop)."""
    o = -d
    if kind == "world_z":
        a = np.cross(z, o)
    else:
        a = cam.w2c[0, :3] - (o @ cam.w2c[0, :3])[..., None] * o
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    return a, np.cross(o, a)


@pytest.mark.parametrize("kind", ["world_z", "camera"])
@pytest.mark.parametrize("ci", range(4))
def test_aop_of_a_3d_polarization_direction(kind, ci):
    """A linear polarization along a 3D direction e ⊥ d has AoP atan2(e·y, e·x) in any frame (x, y):
    converting our Stokes must give the AoP measured in their frame, and keep the DoP."""
    cam = cameras()[ci]
    rng = np.random.default_rng(ci)
    _, d = cam.pixel_rays()
    x_m, y_m = stokes_frame(d, cam.up_world)
    e = rng.normal(size=d.shape)
    e -= np.sum(e * d, -1, keepdims=True) * d
    a, b = _frame_axes(kind, d, cam=cam)
    aop_ours = np.arctan2(np.sum(e * y_m, -1), np.sum(e * x_m, -1))
    aop_theirs = np.arctan2(np.sum(e * b, -1), np.sum(e * a, -1))
    dop = 0.7
    s = np.stack([np.ones_like(aop_ours), dop * np.cos(2 * aop_ours), dop * np.sin(2 * aop_ours), 0 * aop_ours])
    s = s[..., None]
    t = to_frame(s, cam, kind)
    assert np.abs(angle_diff(aop(t[1], t[2])[..., 0], aop_theirs)).max() < 1e-5
    np.testing.assert_allclose(np.hypot(t[1], t[2]), dop, atol=1e-6)
    np.testing.assert_allclose(from_frame(t, cam, kind), s, atol=1e-6)


def test_rotation_is_not_trivial_for_rolled_and_top_down():
    for ci in (2, 3):
        theta, bad = rotation_to_frame(cameras()[ci], "world_z")
        assert not bad.any()
        assert np.abs(np.sin(2 * theta)).max() > 0.3  # a sign or axis swap would go unnoticed otherwise


def test_level_camera_frames_coincide():
    """A horizontal, unrolled camera has u_c = world z: x_m = normalize(d × z) = normalize(z × o) at every
    pixel. (A pitched one does not: its up vector tilts away from z.)"""
    cam = Camera(intrinsics_from_fov(9, 7, 60.0), look_at([2.0, -3.0, 0.0], [0, 0, 0]), 9, 7)
    theta, _ = rotation_to_frame(cam, "world_z")
    np.testing.assert_allclose(np.sin(2 * theta), 0, atol=1e-9)
    np.testing.assert_allclose(np.cos(2 * theta), 1, atol=1e-9)


def test_diffuse_model_of_their_renderer_maps_to_ours():
    """Their diffuse pBRDF (stokes_fac_from_normal: x_o = normalize((-o_y, o_x, 0)), y_o = x_o × o,
    φ_o = atan2(-n_o·x_o, n_o·y_o), s = [1, ρ cos2φ_o, -ρ sin2φ_o], ρ = T⁻/T⁺ < 0) rewritten here from its
    formulas: in our frame it must be our diffuse AoP = φ = atan2(n·y_m, n·x_m) (mod π) (docs/conventions.md, pBRDF)."""
    cam = cameras()[2]  # rolled
    rng = np.random.default_rng(5)
    _, d = cam.pixel_rays()
    o = -d
    n = rng.normal(size=d.shape) + 2 * o
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n_o = n - np.sum(n * o, -1, keepdims=True) * o
    n_o /= np.linalg.norm(n_o, axis=-1, keepdims=True)
    x_o = np.stack([-o[..., 1], o[..., 0], 0 * o[..., 2]], -1)
    x_o /= np.linalg.norm(x_o, axis=-1, keepdims=True)
    y_o = np.cross(x_o, o)
    phi_o = np.arctan2(-np.sum(n_o * x_o, -1), np.sum(n_o * y_o, -1))
    rho = -0.2
    theirs = np.stack([np.ones_like(phi_o), rho * np.cos(2 * phi_o), -rho * np.sin(2 * phi_o), 0 * phi_o])[..., None]
    ours = from_frame(theirs, cam, "world_z")
    x_m, y_m = stokes_frame(d, cam.up_world)
    phi = np.arctan2(np.sum(n * y_m, -1), np.sum(n * x_m, -1))
    assert np.abs(angle_diff(aop(ours[1], ours[2])[..., 0], phi)).max() < 1e-5
    # and the specular term (R⁻/R⁺ > 0) is 90° from it
    theirs_s = np.stack([np.ones_like(phi_o), 0.3 * np.cos(2 * phi_o), -0.3 * np.sin(2 * phi_o), 0 * phi_o])[..., None]
    ours_s = from_frame(theirs_s, cam, "world_z")
    assert np.abs(angle_diff(aop(ours_s[1], ours_s[2])[..., 0], phi + np.pi / 2)).max() < 1e-5


def test_degenerate_pixels_are_flagged():
    """A camera looking straight down world z at its centre pixel: the world-z frame is undefined there."""
    cam = Camera(intrinsics_from_fov(5, 5, 40.0), look_at([0, 0, 3.0], [0, 0, 0], up=(0, 1.0, 0)), 5, 5)
    theta, bad = rotation_to_frame(cam, "world_z")
    assert bad[2, 2] and bad.sum() == 1 and theta[2, 2] == 0
