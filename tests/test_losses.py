"""Losses and the image ops under them (polgs.losses, polgs.imageops; references in tests/loss_reference.py): SSIM vs float64 references, zero on identical inputs, gradients vs torch autograd / finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from _shading_backends import BACKENDS, use_backend
import loss_reference as R
from polgs import imageops as I
from polgs import losses as L
from polgs.camera import intrinsics_from_fov


def T(m, a, f64=False):
    a = np.asarray(a)
    return (m.TensorXf64 if f64 else m.TensorXf)(a.astype(np.float64 if f64 else np.float32))


def val(x):
    return float(x[0])


def ssim_ref(a, b):
    """float64 numpy/scipy SSIM of 3DGS: separable Gaussian 11 / 1.5, zero padding."""
    g = I.gaussian_window(11, 1.5)

    def blur(x):
        x = ndimage.correlate1d(x, g, axis=0, mode="constant", cval=0.0)
        return ndimage.correlate1d(x, g, axis=1, mode="constant", cval=0.0)

    mu1, mu2 = blur(a), blur(b)
    s11 = blur(a * a) - mu1**2
    s22 = blur(b * b) - mu2**2
    s12 = blur(a * b) - mu1 * mu2
    C1, C2 = 0.01**2, 0.03**2
    return np.mean(((2 * mu1 * mu2 + C1) * (2 * s12 + C2)) / ((mu1**2 + mu2**2 + C1) * (s11 + s22 + C2)))


def images(H=23, W=31, C=3, seed=0):
    r = np.random.default_rng(seed)
    a = ndimage.gaussian_filter(r.uniform(size=(H, W, C)), (1.5, 1.5, 0))
    b = np.clip(a + 0.1 * r.normal(size=a.shape), 0, 1)
    return a, b


@pytest.mark.parametrize("name", BACKENDS)
def test_ssim_matches_reference(name):
    m = use_backend(name)
    a, b = images()
    assert abs(val(R.ssim(T(m, a), T(m, b))) - ssim_ref(a, b)) < 2e-5
    assert abs(val(R.ssim(T(m, a, True), T(m, b, True))) - ssim_ref(a, b)) < 1e-12
    assert abs(val(R.dssim(T(m, a), T(m, a)))) < 1e-6
    assert abs(val(R.rgb_loss(T(m, a), T(m, a)))) < 1e-6
    ref = 0.8 * np.abs(a - b).mean() + 0.2 * (1 - ssim_ref(a, b))
    assert abs(val(R.rgb_loss(T(m, a), T(m, b))) - ref) < 2e-5
    # torch, when present, as a second reference (3DGS's own conv2d formulation)
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    g = torch.tensor(I.gaussian_window(), dtype=torch.float64)
    w = (g[:, None] * g[None]).expand(3, 1, 11, 11)
    x, y = (torch.tensor(v).permute(2, 0, 1)[None] for v in (a, b))
    mu1, mu2 = F.conv2d(x, w, padding=5, groups=3), F.conv2d(y, w, padding=5, groups=3)
    s11 = F.conv2d(x * x, w, padding=5, groups=3) - mu1**2
    s22 = F.conv2d(y * y, w, padding=5, groups=3) - mu2**2
    s12 = F.conv2d(x * y, w, padding=5, groups=3) - mu1 * mu2
    t = (((2 * mu1 * mu2 + 1e-4) * (2 * s12 + 9e-4)) / ((mu1**2 + mu2**2 + 1e-4) * (s11 + s22 + 9e-4))).mean()
    assert abs(float(t) - ssim_ref(a, b)) < 1e-12


@pytest.mark.parametrize("name", BACKENDS)
def test_blur_is_self_adjoint_and_matches_scipy(name):
    m = use_backend(name)
    r = np.random.default_rng(1)
    x, y = r.normal(size=(2, 17, 13, 2))
    bx = R.gaussian_blur(T(m, x, True)).numpy()
    by = R.gaussian_blur(T(m, y, True)).numpy()
    g = I.gaussian_window()
    ref = ndimage.correlate1d(ndimage.correlate1d(x, g, 0, mode="constant"), g, 1, mode="constant")
    assert np.allclose(bx, ref, atol=1e-12)
    assert abs(np.sum(bx * y) - np.sum(x * by)) < 1e-10


@pytest.mark.parametrize("name", BACKENDS)
def test_rgb_loss_gradient_vs_torch_and_fd(name):
    m = use_backend(name)
    import drjit as dr

    a, b = images(15, 18, seed=2)
    p = T(m, a, True)
    dr.enable_grad(p)
    loss = R.rgb_loss(p, T(m, b, True))
    dr.backward_from(loss)
    g = dr.grad(p).numpy()
    # finite differences on a few elements against the float64 numpy reference
    f = lambda x: 0.8 * np.abs(x - b).mean() + 0.2 * (1 - ssim_ref(x, b))
    r = np.random.default_rng(3)
    for _ in range(12):
        i = tuple(r.integers(0, s) for s in a.shape)
        if abs(a[i] - b[i]) < 1e-4:
            continue
        e = np.zeros_like(a)
        e[i] = 1e-6
        fd = (f(a + e) - f(a - e)) / 2e-6
        assert abs(g[i] - fd) < 1e-6, (i, g[i], fd)
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    gw = torch.tensor(I.gaussian_window(), dtype=torch.float64)
    w = (gw[:, None] * gw[None]).expand(3, 1, 11, 11)
    x = torch.tensor(a).permute(2, 0, 1)[None].requires_grad_(True)
    y = torch.tensor(b).permute(2, 0, 1)[None]
    cv = lambda z: F.conv2d(z, w, padding=5, groups=3)
    mu1, mu2 = cv(x), cv(y)
    s11, s22, s12 = cv(x * x) - mu1**2, cv(y * y) - mu2**2, cv(x * y) - mu1 * mu2
    ss = (((2 * mu1 * mu2 + 1e-4) * (2 * s12 + 9e-4)) / ((mu1**2 + mu2**2 + 1e-4) * (s11 + s22 + 9e-4))).mean()
    lt = 0.8 * (x - y).abs().mean() + 0.2 * (1 - ss)
    lt.backward()
    assert np.allclose(g, x.grad[0].permute(1, 2, 0).numpy(), atol=1e-12)


@pytest.mark.parametrize("name", BACKENDS)
def test_fused_ssim_equals_the_reference_value_and_gradients(name):
    """ssim_fused (cached target blurs, hand-written backward/forward) against ssim (Dr.Jit AD through
    five blurs) and the float64 numpy reference, in float64 and float32."""
    m = use_backend(name)
    import drjit as dr

    a, b = images(19, 26, seed=4)
    for f64, tol in ((True, 1e-12), (False, 2e-5)):
        ref = R.ssim(T(m, a, f64), T(m, b, f64))
        p = T(m, a, f64)
        dr.enable_grad(p)
        fused = I.ssim_fused(p, I.SSIMTarget(T(m, b, f64)))
        assert abs(val(fused) - ssim_ref(a, b)) < tol and abs(val(fused) - val(ref)) < tol
        dr.backward_from(fused)
        g = dr.grad(p).numpy()
        q = T(m, a, f64)
        dr.enable_grad(q)
        dr.backward_from(R.ssim(q, T(m, b, f64)))
        g_ref = dr.grad(q).numpy()
        assert np.abs(g_ref).max() > 1e-5  # a gradient that can differ
        assert np.abs(g - g_ref).max() < (1e-9 if f64 else 1e-4) * np.abs(g_ref).max()
        g64 = g if f64 else g64
    # forward mode: the directional derivative equals <grad, v>
    v = np.random.default_rng(5).normal(size=a.shape)
    p = T(m, a, True)
    dr.enable_grad(p)
    dr.set_grad(p, T(m, v, True))
    out = I.ssim_fused(p, I.SSIMTarget(T(m, b, True)))
    assert abs(float(dr.forward_to(out)[0]) - float(np.sum(g64 * v))) < 1e-12
    with pytest.raises(ValueError, match="shapes differ"):
        I.ssim_fused(T(m, a), I.SSIMTarget(T(m, b[:-1])))


@pytest.mark.parametrize("name", BACKENDS)
def test_masked_l1_and_stokes(name):
    m = use_backend(name)
    import drjit as dr

    a, b = images(10, 12, seed=4)
    mask = (np.random.default_rng(5).uniform(size=(10, 12, 1)) > 0.4).astype(float)
    got_all = val(L.masked_l1(T(m, a), T(m, b), T(m, mask)))
    got_mask = val(L.masked_l1(T(m, a), T(m, b), T(m, mask), denominator="mask"))
    d = np.abs(a - b) * mask
    assert abs(got_all - d.mean()) < 1e-6
    assert abs(got_mask - d.sum() / (mask.sum() * 3)) < 1e-6
    assert abs(val(L.masked_l1(T(m, a), T(m, b))) - np.abs(a - b).mean()) < 1e-6
    st = val(L.stokes_loss(T(m, a), T(m, b), T(m, b), T(m, a), T(m, mask)))
    assert abs(st - 2 * d.mean()) < 1e-6
    # gradient outside the mask is zero
    p = T(m, a)
    dr.enable_grad(p)
    dr.backward_from(L.masked_l1(p, T(m, b), T(m, mask)))
    g = dr.grad(p).numpy()
    assert np.all(g[np.broadcast_to(mask, g.shape) == 0] == 0) and np.abs(g).sum() > 0


@pytest.mark.parametrize("name", BACKENDS)
def test_mask_loss(name):
    m = use_backend(name)
    import drjit as dr

    r = np.random.default_rng(6)
    mask = np.zeros((30, 40, 1))
    mask[8:20, 10:25] = 1
    op = r.uniform(size=(30, 40, 1))
    dil = ndimage.maximum_filter(mask, size=(9, 9, 1), mode="nearest")
    assert np.array_equal(R.max_filter(T(m, mask), 9).numpy(), dil)
    ref = np.mean(op * (1 - dil))
    o = T(m, op)
    dr.enable_grad(o)
    loss = R.mask_loss(o, T(m, mask))
    assert abs(val(loss) - ref) < 1e-6
    dr.backward_from(loss)
    assert np.allclose(dr.grad(o).numpy(), (1 - dil) / op.size)
    # opacity only inside the dilated mask costs nothing
    assert val(R.mask_loss(T(m, dil * op), T(m, mask))) == 0.0


def plane_depth(K, H, W, n, d0, kind="z"):
    """Depth image of the plane n.X = d0 (camera frame) through every pixel."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    t = d0 / (rays @ n)  # X = t * ray, ray has z = 1 -> t is the z-depth
    if kind == "distance":
        t = t * np.linalg.norm(rays, axis=-1)
    return t[..., None]


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("kind", ["z", "distance"])
def test_depth_to_normal_plane_and_sphere(name, kind):
    m = use_backend(name)
    H, W = 24, 32
    K = intrinsics_from_fov(W, H, 50.0)
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)  # faces the camera (negative z)
    depth = plane_depth(K, H, W, n, -3.0 * 1.0, kind)
    assert np.all(depth > 0)
    nd = R.depth_to_normal(T(m, depth, True), K, kind=kind).numpy()
    assert np.allclose(nd, n, atol=1e-9)
    # mask: outside pixels give 0, border pixels next to the mask still get the plane normal
    mask = np.zeros((H, W, 1))
    mask[5:15, 6:20] = 1
    ndm = R.depth_to_normal(T(m, depth, True), K, T(m, mask, True), kind=kind).numpy()
    assert np.allclose(ndm[mask[..., 0] == 1], n, atol=1e-9) and np.all(ndm[mask[..., 0] == 0] == 0)
    # sphere of radius 1 at z = 4: interior normals close to analytic ones
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    rn = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    c = np.array([0, 0, 4.0])
    b = rn @ c
    disc = b * b - (c @ c - 1)
    hit = disc > 0.05
    t = b - np.sqrt(np.maximum(disc, 0))
    X = rn * t[..., None]
    dep = (X[..., 2] if kind == "z" else t)[..., None] * hit[..., None] + (~hit[..., None]) * 1.0
    nsp = R.depth_to_normal(T(m, dep, True), K, T(m, hit[..., None].astype(float), True), kind=kind).numpy()
    gt = (X - c) / np.linalg.norm(X - c, axis=-1, keepdims=True)
    inner = ndimage.binary_erosion(hit, iterations=1)
    cosd = np.sum(nsp * gt, -1)[inner]
    assert cosd.min() > 0.995, cosd.min()


@pytest.mark.parametrize("name", BACKENDS)
def test_depth_normal_loss(name):
    m = use_backend(name)
    import drjit as dr

    H, W = 12, 14
    K = intrinsics_from_fov(W, H, 45.0)
    n = np.array([0.2, 0.1, -1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(K, H, W, n, -2.5)
    normal = np.broadcast_to(n, (H, W, 3)) * 0.7  # unnormalized blend is fine
    assert abs(val(L.depth_normal_loss(T(m, depth, True), T(m, normal, True), K))) < 1e-12
    # world normals with a rotation give the same
    a = 0.4
    Rw2c = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    nw = np.broadcast_to(Rw2c.T @ n, (H, W, 3))
    assert abs(val(L.depth_normal_loss(T(m, depth, True), T(m, nw, True), K, world_to_camera=Rw2c))) < 1e-12
    # gradients vs finite differences (bumpy depth, random normals), masked
    r = np.random.default_rng(7)
    dep = depth * (1 + 0.05 * r.normal(size=depth.shape))
    nr = normal + 0.3 * r.normal(size=normal.shape)
    mask = np.ones((H, W, 1))
    mask[:3, :4] = 0
    def grad_pass():
        args = [T(m, dep, True), T(m, nr, True)]
        dr.enable_grad(*args)
        loss = L.depth_normal_loss(args[0], args[1], K, T(m, mask, True), denominator="mask")
        dr.backward_from(loss)
        return dr.grad(args[0]).numpy(), dr.grad(args[1]).numpy()

    # repeated AD passes agree: bit for bit on one thread (what --threads 1 promises, docs/method.md
    # "Determinism"); on the thread pool up to the order of the parallel sums (~1e-17 here), far below
    # what a wrong gradient (a launch race) would change
    threads = dr.thread_count()
    try:
        dr.set_thread_count(1)
        grads = [grad_pass() for _ in range(4)]
    finally:
        dr.set_thread_count(threads)
    gd, gn = grads[0]
    assert all(np.array_equal(gd, a) and np.array_equal(gn, b) for a, b in grads)
    for a, b in [grad_pass() for _ in range(4)]:
        np.testing.assert_allclose(a, gd, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(b, gn, rtol=1e-9, atol=1e-14)
    assert np.all(np.isfinite(gd)) and np.all(np.isfinite(gn))

    def f(dd, nn):
        return val(L.depth_normal_loss(T(m, dd, True), T(m, nn, True), K, T(m, mask, True), denominator="mask"))

    h = 1e-6
    for _ in range(8):
        i = (r.integers(0, H), r.integers(0, W), 0)
        e = np.zeros_like(dep)
        e[i] = h
        assert abs(gd[i] - (f(dep + e, nr) - f(dep - e, nr)) / (2 * h)) < 1e-6
        j = (r.integers(0, H), r.integers(0, W), r.integers(0, 3))
        e = np.zeros_like(nr)
        e[j] = h
        assert abs(gn[j] - (f(dep, nr + e) - f(dep, nr - e)) / (2 * h)) < 1e-6


def curvature_ref(n, mask):
    """numpy twin of the official normal2curv + l1 (replicate padding)."""
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
    p = np.pad(n, ((1, 1), (1, 1), (0, 0)), mode="edge")
    mp = np.pad(mask, ((1, 1), (1, 1), (0, 0)), mode="edge")
    c = n * mask
    lap = 0
    for sl in ((slice(0, -2), slice(1, -1)), (slice(2, None), slice(1, -1)), (slice(1, -1), slice(0, -2)), (slice(1, -1), slice(2, None))):
        lap = lap + (p[sl] - c) * mp[sl]
    return np.mean(np.abs(lap * mask).sum(-1))


@pytest.mark.parametrize("name", BACKENDS)
def test_curvature_and_opacity_losses(name):
    m = use_backend(name)
    import drjit as dr

    r = np.random.default_rng(8)
    n = r.normal(size=(9, 11, 3))
    mask = (r.uniform(size=(9, 11, 1)) > 0.3).astype(float)
    assert abs(val(L.curvature_loss(T(m, n, True), T(m, mask, True))) - curvature_ref(n, mask)) < 1e-12
    flat = np.broadcast_to([0.0, 0.0, -1.0], (9, 11, 3))
    assert val(L.curvature_loss(T(m, flat, True))) < 1e-12
    a = r.uniform(size=1000)
    w = np.where((a > 0.2) & (a <= 0.8), 1.0, np.where(((a > 0.01) & (a <= 0.2)) | ((a > 0.8) & (a <= 0.99)), 0.01, 0.0))
    assert abs(val(L.opacity_loss(m.Float64(a))) - np.mean(np.exp(-20 * (a - 0.5) ** 2) * w)) < 1e-9
    x = m.Float64(a)
    dr.enable_grad(x)
    dr.backward_from(L.opacity_loss(x))
    assert np.all(np.isfinite(dr.grad(x).numpy()))
    # the binary entropy: value against numpy, gradient against ln((1 - a) / a) / N (closed form)
    ent = -(a * np.log(a) + (1 - a) * np.log(1 - a))
    assert abs(val(L.opacity_entropy_loss(m.Float64(a))) - ent.mean()) < 1e-9
    x = m.Float64(a)
    dr.enable_grad(x)
    dr.backward_from(L.opacity_entropy_loss(x))
    np.testing.assert_allclose(dr.grad(x).numpy(), np.log((1 - a) / a) / a.size, rtol=1e-7, atol=1e-12)
    assert val(L.opacity_entropy_loss(m.Float64(np.array([0.0, 1.0])))) < 1e-4  # clamped, finite at 0 and 1


@pytest.mark.parametrize("name", BACKENDS)
def test_normalized_stokes_loss_matches_numpy(name):
    """Σ_mask (|Δs1| + |Δs2|) / max(g0, 0.02) / (#mask · C), against a direct numpy evaluation."""
    m = use_backend(name)
    r = np.random.default_rng(3)
    H, W = 9, 11
    s1, s2, g1, g2 = (r.normal(0, 0.05, (H, W, 3)) for _ in range(4))
    g0 = r.uniform(0.0, 0.5, (H, W, 3))
    g0[0, 0] = 0.001  # below the floor
    mask = (r.uniform(size=(H, W, 1)) > 0.4).astype(np.float64)
    ref = ((np.abs(s1 - g1) + np.abs(s2 - g2)) * mask / np.maximum(g0, 0.02)).sum() / (mask.sum() * 3)
    got = val(L.normalized_stokes_loss(*(T(m, x) for x in (s1, s2, g1, g2, g0)), T(m, mask)))
    assert abs(got - ref) < 1e-5 * max(1.0, ref)
    assert val(L.normalized_stokes_loss(*(T(m, x) for x in (g1, g2, g1, g2, g0)), T(m, mask))) == 0.0


@pytest.mark.parametrize("name", BACKENDS)
def test_alpha_bce_matches_numpy_and_its_gradient_empties_the_gaps(name):
    import drjit as dr

    m = use_backend(name)
    r = np.random.default_rng(4)
    a = r.uniform(0.0, 1.0, 200)
    mk = (r.uniform(size=200) > 0.5).astype(np.float64)
    ac = np.clip(a, 1e-4, 1 - 1e-4)
    ref = -np.mean(mk * np.log(ac) + (1 - mk) * np.log(1 - ac))
    x = m.Float(a.astype(np.float32))
    dr.enable_grad(x)
    loss = L.alpha_bce(x, m.Float(mk.astype(np.float32)))
    assert abs(val(loss) - ref) < 1e-4 * ref
    dr.backward(loss)
    g = dr.grad(x).numpy()
    # gradient descent raises alpha inside the mask and lowers it outside (the gaps between thin parts)
    assert (g[mk > 0] < 0).all() and (g[mk == 0] > 0).all()
