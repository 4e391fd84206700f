"""pBRDF Stokes rendering: Dr.Jit vs float64 reference, AoP/DoP physics on a sphere, roll invariance, gradients."""

from __future__ import annotations

import numpy as np
import pytest

from _shading_backends import BACKENDS, use_backend
from polgs import fresnel as F
from polgs import pbrdf as P
from polgs.camera import Camera, intrinsics_from_fov, look_at, stokes_frame
from polgs.stokes import aop, dop


def V(m, a, f64=False):
    """numpy [N, 3] -> Dr.Jit Array3f(64) [N]."""
    T = m.Array3f64 if f64 else m.Array3f
    a = np.asarray(a, np.float64 if f64 else np.float32)
    return T(a[:, 0], a[:, 1], a[:, 2])


def N(v):
    """Dr.Jit 3-vector -> numpy [N, 3]."""
    return np.stack([np.asarray(v[i].numpy(), np.float64) for i in range(3)], -1)


def sphere_scene(roll_deg=0.0, W=48, H=40, fov=22.0):
    """Unit sphere at the origin seen by a (possibly rolled) camera; normals, rays, up, hit mask."""
    w2c = look_at([0.3, -4.0, 1.2], [0, 0, 0], up=(0, 0, 1))
    a = np.radians(roll_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0, 0], [np.sin(a), np.cos(a), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    cam = Camera(intrinsics_from_fov(W, H, fov), Rz @ w2c, W, H)
    o, d = cam.pixel_rays()
    d = d.reshape(-1, 3)
    b = d @ o
    disc = b * b - (o @ o - 1.0)
    hit = disc > 1e-6
    t = -b - np.sqrt(np.maximum(disc, 0))
    n = o + t[:, None] * d
    n[~hit] = [0, 0, 1]
    return cam, n, d, cam.up_world, hit


def rng_inputs(n=500, seed=0, f64=False):
    r = np.random.default_rng(seed)
    d = r.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    normal = r.normal(size=(n, 3)) * r.uniform(0.2, 1.5, size=(n, 1))  # unnormalized blends
    normal[: n // 2] -= 1.2 * d[: n // 2] * np.linalg.norm(normal[: n // 2], axis=1, keepdims=True)  # front-facing
    up = np.array([0.1, -0.3, 0.95])
    C = r.uniform(0, 1, size=(n, 3))
    L = r.uniform(0, 2, size=(n, 3))
    return normal, d, up, C, L


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("fw", [False, True])
def test_matches_reference(name, fw):
    m = use_backend(name)
    normal, d, up, C, L = rng_inputs()
    out = P.render_stokes(V(m, normal), V(m, d), up, V(m, C), V(m, L), fresnel_weights=fw)
    ref = P.render_stokes_reference(normal, d, up, C, L, fresnel_weights=fw)
    for s, r in zip(out, ref):
        assert np.allclose(N(s), r, atol=2e-5), np.abs(N(s) - r).max()
    if not fw:  # official s0: C + L_r in front, C alone where the specular is clipped (n.o <= 0)
        back = np.sum(normal * -d, -1) <= 0
        assert back.any() and (~back).any()
        assert np.allclose(N(out[0])[back], C[back], atol=1e-6)
        assert np.allclose(N(out[0])[~back], (C + L)[~back], atol=1e-5)


@pytest.mark.parametrize("name", BACKENDS)
def test_one_stokes_frame_for_numpy_and_drjit(name):
    """camera.stokes_frame is the frame of the datasets (numpy rows) and of the kernels (Dr.Jit vectors)."""
    m = use_backend(name)
    cam, n, d, up, hit = sphere_scene(25.0)
    x_m, y_m = stokes_frame(d, up)
    np.testing.assert_allclose(np.sum(x_m * d, -1), 0, atol=1e-12)  # orthonormal, right-handed with -d
    np.testing.assert_allclose(np.linalg.norm(x_m, axis=-1), 1, atol=1e-12)
    np.testing.assert_allclose(np.cross(x_m, y_m), -d, atol=1e-12)
    xd, yd = stokes_frame(V(m, d, f64=True), m.Array3f64(*(float(u) for u in up)))
    np.testing.assert_allclose(N(xd), x_m, atol=1e-12)
    np.testing.assert_allclose(N(yd), y_m, atol=1e-12)
    z, _ = stokes_frame(m.Array3f(0.0, 0.0, 1.0), m.Array3f(0.0, 0.0, 1.0))  # d parallel to up: 0, not NaN
    assert np.all(N(z) == 0)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("roll", [0.0, 25.0, 90.0])
def test_sphere_aop_dop(name, roll):
    """Diffuse AoP = phi, specular AoP = phi + 90 deg, DoP = Fresnel; AoP radial in the image at any roll."""
    m = use_backend(name)
    cam, n, d, up, hit = sphere_scene(roll)
    x_m, y_m = stokes_frame(d, up)
    phi = np.arctan2(np.sum(n * y_m, -1), np.sum(n * x_m, -1))
    theta = np.arccos(np.clip(np.sum(-n * d, -1), 0, 1))
    sel = hit & (theta > np.radians(8))
    one = np.ones_like(n)
    zero = np.zeros_like(n)

    def wrap(a):  # angle difference modulo pi into (-pi/2, pi/2]
        return (a + np.pi / 2) % np.pi - np.pi / 2

    s_d = [N(s) for s in P.render_stokes(V(m, n), V(m, d), up, V(m, one), V(m, zero))]
    s_s = [N(s) for s in P.render_stokes(V(m, n), V(m, d), up, V(m, zero), V(m, one))]
    aop_d = aop(s_d[1][:, 0], s_d[2][:, 0])
    aop_s = aop(s_s[1][:, 0], s_s[2][:, 0])
    assert np.abs(np.degrees(wrap(aop_d - phi))[sel]).max() < 0.05
    assert np.abs(np.degrees(wrap(aop_s - phi - np.pi / 2))[sel]).max() < 0.05
    assert np.allclose(dop(*(s[:, 0] for s in s_d))[sel], F.rho_d(theta[sel]), atol=1e-5)
    assert np.allclose(dop(*(s[:, 0] for s in s_s))[sel], F.rho_s(theta[sel]), atol=1e-5)
    # independent of the frame algebra: the diffuse AoP of a sphere points radially in the image
    uv, _ = cam.project(np.zeros((1, 3)))
    v_idx, u_idx = np.divmod(np.arange(cam.width * cam.height), cam.width)
    radial = np.arctan2(-(v_idx - uv[0, 1]), u_idx - uv[0, 0])  # image up is positive
    assert np.abs(np.degrees(wrap(aop_d - radial))[sel]).max() < 3.0


@pytest.mark.parametrize("name", BACKENDS)
def test_up_rotation_rotates_aop(name):
    """Rotating the camera up vector by alpha about the ray (camera roll) shifts the AoP by +alpha."""
    m = use_backend(name)
    normal, d, up, C, L = rng_inputs(200, seed=3)
    front = np.sum(normal * -d, -1) > 0.05
    alpha = np.radians(31.0)
    up_b = np.broadcast_to(up, d.shape)
    up_perp = up_b - np.sum(up_b * d, -1, keepdims=True) * d
    # Rodrigues rotation of up about d by alpha (right-handed)
    up_rot = up_perp * np.cos(alpha) + np.cross(d, up_perp) * np.sin(alpha)
    s = [N(x) for x in P.render_stokes(V(m, normal), V(m, d), V(m, up_b), V(m, C), V(m, L))]
    t = [N(x) for x in P.render_stokes(V(m, normal), V(m, d), V(m, up_rot), V(m, C), V(m, L))]
    a0, a1 = aop(s[1], s[2]), aop(t[1], t[2])
    diff = (a1 - a0 - alpha + np.pi / 2) % np.pi - np.pi / 2
    big = front[:, None] & (dop(*s) > 1e-3)
    assert np.abs(diff[big]).max() < 1e-3
    assert np.allclose(s[0], t[0]) and np.allclose(dop(*s), dop(*t), atol=1e-5)


@pytest.mark.parametrize("name", BACKENDS)
def test_physical_and_degenerate(name):
    """s0 >= |(s1, s2)| for non-negative colours; zero and camera-facing normals give finite gradients."""
    m = use_backend(name)
    import drjit as dr

    normal, d, up, C, L = rng_inputs(300, seed=5)
    normal[0] = 0.0
    normal[1] = -d[1]  # facing the camera exactly: a = b = 0
    normal[2] = d[2] * 0.7  # exactly back-facing
    n_j = V(m, normal)
    C_j, L_j = V(m, C), V(m, L)
    dr.enable_grad(n_j, C_j, L_j)
    s0, s1, s2 = P.render_stokes(n_j, V(m, d), up, C_j, L_j)
    S0, S1, S2 = N(s0), N(s1), N(s2)
    assert np.all(S0 + 1e-6 >= np.sqrt(S1**2 + S2**2))
    dr.backward_from(dr.sum(s0 + s1 + s2, axis=None) + dr.sum(s1 * s1 + s2 * s2, axis=None))
    for x in (n_j, C_j, L_j):
        assert np.all(np.isfinite(N(dr.grad(x))))
    assert np.allclose(S1[:2], 0, atol=1e-6) and np.allclose(S2[:2], 0, atol=1e-6)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("fw", [False, True])
def test_gradients_match_finite_differences(name, fw):
    """VJP with random cotangents vs central differences of the float64 reference."""
    m = use_backend(name)
    import drjit as dr

    normal, d, up, C, L = rng_inputs(40, seed=7)
    keep = np.abs(np.sum(normal * -d, -1)) > 0.05  # stay off the specular clip at n.o = 0
    normal, d, C, L = normal[keep], d[keep], C[keep], L[keep]
    r = np.random.default_rng(9)
    w = [r.normal(size=C.shape) for _ in range(3)]

    def f(nn, cc, ll):
        out = P.render_stokes_reference(nn, d, up, cc, ll, fresnel_weights=fw)
        return sum(np.sum(wi * si) for wi, si in zip(w, out))

    args = [V(m, x, f64=True) for x in (normal, C, L)]
    dr.enable_grad(*args)
    out = P.render_stokes(args[0], V(m, d, True), up, args[1], args[2], fresnel_weights=fw)
    dr.backward_from(sum(dr.sum(dr.sum(V(m, wi, True) * si), axis=None) for wi, si in zip(w, out)))
    base = [normal, C, L]
    h = 1e-6
    for k in range(3):
        g = N(dr.grad(args[k]))
        fd = np.zeros_like(base[k])
        for i in range(base[k].shape[0]):
            for j in range(3):
                p = [b.copy() for b in base]
                q = [b.copy() for b in base]
                p[k][i, j] += h
                q[k][i, j] -= h
                fd[i, j] = (f(*p) - f(*q)) / (2 * h)
        assert np.allclose(g, fd, rtol=1e-5, atol=1e-6), (k, np.abs(g - fd).max())


@pytest.mark.parametrize("name", BACKENDS)
def test_detached_pol_colours(name):
    """Official variant: the s1/s2 loss moves the normal but not C or L_r; s0 keeps all gradients."""
    m = use_backend(name)
    import drjit as dr

    normal, d, up, C, L = rng_inputs(100, seed=11)
    for detach in (False, True):
        n_j, C_j, L_j = V(m, normal), V(m, C), V(m, L)
        dr.enable_grad(n_j, C_j, L_j)
        s0, s1, s2 = P.render_stokes(n_j, V(m, d), up, C_j, L_j, detach_pol_colors=detach)
        dr.backward_from(dr.sum(dr.sum(s1 + s2), axis=None))
        gC, gL, gn = (np.abs(N(dr.grad(x))).sum() for x in (C_j, L_j, n_j))
        assert gn > 0
        assert (gC == 0 and gL == 0) if detach else (gC > 0 and gL > 0)
        n_j, C_j = V(m, normal), V(m, C)
        dr.enable_grad(C_j)
        s0, _, _ = P.render_stokes(n_j, V(m, d), up, C_j, V(m, L), detach_pol_colors=detach)
        dr.backward_from(dr.sum(dr.sum(s0), axis=None))
        assert np.allclose(N(dr.grad(C_j)), 1.0)


@pytest.mark.parametrize("name", BACKENDS)
def test_image_wrappers(name):
    m = use_backend(name)
    normal, d, up, C, L = rng_inputs(6 * 5, seed=2)
    img = lambda a: m.TensorXf(a.astype(np.float32).reshape(6, 5, 3))
    out = P.render_stokes_image(img(normal), img(d), up, img(C), img(L))
    ref = P.render_stokes_reference(normal, d, up, C, L)
    for s, r in zip(out, ref):
        assert s.shape == (6, 5, 3)
        assert np.allclose(s.numpy(), r.reshape(6, 5, 3), atol=2e-5)


@pytest.mark.parametrize("name", BACKENDS)
def test_image_wrapper_gradients(name):
    """Gradients through the TensorXf [H, W, 3] wrappers match finite differences, in repeated runs."""
    m = use_backend(name)
    import drjit as dr

    H, W = 5, 6
    normal, d, up, C, L = rng_inputs(H * W, seed=13)
    r = np.random.default_rng(14)
    w = [r.normal(size=(H * W, 3)) for _ in range(3)]

    def f(nn):
        return sum(np.sum(a * b) for a, b in zip(w, P.render_stokes_reference(nn, d, up, C, L)))

    fd = np.zeros_like(normal)
    for idx in np.ndindex(normal.shape):
        e = np.zeros_like(normal)
        e[idx] = 1e-6
        fd[idx] = (f(normal + e) - f(normal - e)) / 2e-6
    img = lambda a: m.TensorXf64(a.reshape(H, W, 3))
    for _ in range(3):  # repeated: catches asynchronous-launch races
        x = img(normal)
        dr.enable_grad(x)
        out = P.render_stokes_image(x, img(d), up, img(C), img(L))
        dr.backward_from(sum(dr.sum(o.array * m.Float64(a.reshape(-1))) for o, a in zip(out, w)))
        assert np.allclose(dr.grad(x).numpy().reshape(-1, 3), fd, rtol=1e-5, atol=1e-6)
