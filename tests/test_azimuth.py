"""The AoP azimuth loss (polgs/azimuth.py) against the closed-form AoP of the pBRDF on an analytic sphere.

The Stokes images are made by the float64 reference pBRDF (explicit atan2, pbrdf.render_stokes_reference),
so the targets are built from an independent computation of the AoP: for a purely specular surface
n·e(AoP) = 0, for a purely diffuse one n·e(AoP + 90°) = 0.
"""

import drjit as dr
import numpy as np
import pytest

from polgs import backend
from polgs.azimuth import azimuth_error, azimuth_loss, target_arrays, AopTarget
from polgs.camera import Camera, look_at, intrinsics_from_fov
from polgs.pbrdf import render_stokes_reference

from analytic_scene import RADIUS, ray_sphere


def _sphere(roll_deg=0.0, H=48, W=48):
    eye = np.array([0.4, -3.5, 1.2])
    w2c = look_at(eye, np.zeros(3))
    if roll_deg:
        a = np.radians(roll_deg)
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        w2c = np.vstack([np.hstack([Rz @ w2c[:3, :3], (Rz @ w2c[:3, 3])[:, None]]), [0, 0, 0, 1]])
    cam = Camera(K=intrinsics_from_fov(W, H, 40.0), w2c=w2c, width=W, height=H)
    hit, _, n, _, d = ray_sphere(cam, RADIUS)
    return cam, d, hit, n


@pytest.mark.parametrize("roll", [0.0, 30.0])
@pytest.mark.parametrize("lobe", ["specular", "diffuse"])
def test_targets_vanish_on_the_true_normals(lobe, roll):
    cam, d, mask, n = _sphere(roll)
    C = np.full(d.shape, 0.5 if lobe == "diffuse" else 0.0)
    L = np.full(d.shape, 0.5 if lobe == "specular" else 0.0)
    s = np.stack(render_stokes_reference(n, d, cam.up_world, C, L))
    e, ep, w = target_arrays(s, mask, d, cam.up_world)
    assert (w > 0).sum() > 150
    ndote, ndotp = np.sum(n * e, -1), np.sum(n * ep, -1)
    sel = w > 0
    # the branch of the lobe vanishes, the other carries the whole in-plane normal (sin^2 theta)
    zero, full = (ndote, ndotp) if lobe == "specular" else (ndotp, ndote)
    assert np.abs(zero[sel]).max() < 1e-6
    sin2 = 1 - np.sum(n * -d, -1) ** 2
    np.testing.assert_allclose(full[sel] ** 2, sin2[sel], atol=1e-6)
    # e and e_perp are unit, orthogonal, perpendicular to the ray
    np.testing.assert_allclose(np.linalg.norm(e[sel], axis=-1), 1, atol=1e-9)
    assert np.abs(np.sum(e * ep, -1)[sel]).max() < 1e-9 and np.abs(np.sum(e * d, -1)[sel]).max() < 1e-9


def _device_target(e, ep, w):
    m = backend.ad()
    v = lambda x: m.Array3f(*(np.ascontiguousarray(x.reshape(-1, 3)[:, k].astype(np.float32)) for k in range(3)))  # noqa: E731
    return AopTarget(v(e), v(ep), m.Float(w.reshape(-1).astype(np.float32)), float(w.sum())), v


@pytest.mark.parametrize("branch", ["min", "specular", "pbrdf"])
def test_loss_is_zero_at_truth_and_descends_from_a_tilted_normal(branch):
    backend.set_backend("llvm")
    m = backend.ad()
    cam, d, mask, n = _sphere(20.0)
    L = np.full(d.shape, 0.5)
    s = np.stack(render_stokes_reference(n, d, cam.up_world, 0 * L, L))
    e, ep, w = target_arrays(s, mask, d, cam.up_world)
    tgt, vec = _device_target(e, ep, w)
    spec = m.Bool(np.ones(w.size, bool))
    at_truth = azimuth_loss(vec(n), tgt, branch, spec)
    assert float(at_truth[0]) < 1e-10
    # rotate the normals' azimuth by 20 degrees about the view ray: the loss grows, and its gradient
    # step brings it down again
    a = np.radians(20.0)
    o = -d
    nt = n * np.cos(a) + np.cross(o, n) * np.sin(a) + o * np.sum(o * n, -1, keepdims=True) * (1 - np.cos(a))
    x = vec(nt)
    dr.enable_grad(x)
    loss = azimuth_loss(x, tgt, branch, spec)
    dr.backward(loss)
    g = np.stack([dr.grad(x)[k].numpy() for k in range(3)], -1)
    lr = 0.05 / max(np.abs(g).max(), 1e-12)
    x2 = vec(nt - lr * g.reshape(nt.shape))
    after = azimuth_loss(x2, tgt, branch, spec)
    assert float(loss[0]) > 1e-3 and float(after[0]) < float(loss[0])


def test_min_branch_is_ambiguity_aware_and_pbrdf_branch_follows_the_model():
    backend.set_backend("llvm")
    m = backend.ad()
    cam, d, mask, n = _sphere()
    L = np.full(d.shape, 0.5)
    s = np.stack(render_stokes_reference(n, d, cam.up_world, 0 * L, L))  # specular AoP = phi + 90
    e, ep, w = target_arrays(s, mask, d, cam.up_world)
    tgt, vec = _device_target(e, ep, w)
    # a normal field rotated 90 degrees in azimuth (the diffuse reading of a specular AoP)
    o = -d
    n90 = np.cross(o, n) + o * np.sum(o * n, -1, keepdims=True)
    x = vec(n90)
    assert float(azimuth_loss(x, tgt, "min")[0]) < 1e-8  # min cannot tell the two apart
    assert float(azimuth_loss(x, tgt, "specular")[0]) > 0.1
    spec_dom = m.Bool(np.zeros(w.size, bool))  # a model that predicts diffuse polarization everywhere
    assert float(azimuth_loss(x, tgt, "pbrdf", spec_dom)[0]) < 1e-8
    assert float(azimuth_loss(x, tgt, "pbrdf", ~spec_dom)[0]) > 0.1
    with pytest.raises(ValueError, match="branch"):
        azimuth_error(x, tgt.e, tgt.e_perp, "nope")


def test_unpolarized_view_gives_zero_weight_and_a_finite_loss():
    backend.set_backend("llvm")
    cam, d, mask, n = _sphere()
    s = np.zeros((3,) + d.shape)
    s[0] = 0.5
    e, ep, w = target_arrays(s, mask, d, cam.up_world)
    assert w.sum() == 0
    tgt, vec = _device_target(e, ep, w)
    v = float(azimuth_loss(vec(n), tgt)[0])
    assert v == 0.0
