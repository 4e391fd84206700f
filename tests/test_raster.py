"""polgs.raster against its float64 torch twin (tests/raster_reference.py), plus edge cases.

Tolerances (float32 Dr.Jit vs float64 torch, measured ~1e-6 relative):
  forward: max abs error <= 2e-5 * (1 + max |reference|) on pixels outside the ambiguity band;
  gradients (VJP with random cotangents): ||g - g_ref|| <= 1e-4 * ||g_ref|| per input group.
Pixels where a discrete decision (alpha vs 1/255, opacity*G vs 0.99, T vs 1e-4, the depth clamp)
lies within 0.2% of its threshold are excluded from the forward comparison and get a zero cotangent,
instead of loosening every tolerance; tests assert that band stays small.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import drjit as dr

from polgs import backend as B
from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.raster import bin_tiles, camera_params, project, rasterize, render
from raster_reference import project_reference, render_reference

from raster_scenes import random_scene, to_drjit, to_torch

FWD_TOL = 2e-5
GRAD_TOL = 1e-4


@pytest.fixture(params=["llvm", "cuda"])
def backend(request):
    name = request.param
    if name == "cuda" and not dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("Dr.Jit CUDA backend not available on this machine")
    prev = B.backend()
    B.set_backend(name)
    yield name
    B.set_backend(prev)


def _outputs(out):
    return [out.features.numpy(), out.alpha.numpy(), out.depth.numpy(), out.normal.numpy()]


def _ref_outputs(ref):
    return [ref.features, ref.alpha, ref.depth, ref.normal]


def _compare_forward(out, ref, tol=FWD_TOL):
    ok = ~ref.ambiguous.numpy()
    assert ok.mean() > 0.9, "ambiguity band covers too much of the image for a meaningful test"
    for name, x, y in zip(("features", "alpha", "depth", "normal"), _outputs(out), _ref_outputs(ref)):
        y = y.detach().numpy()
        assert x.shape == y.shape, name
        err = np.abs(x - y)[ok].max() if ok.any() else 0.0
        assert err <= tol * (1 + np.abs(y).max()), f"{name}: max error {err:.3g}"


def _vjp_both(scene, seed, background=None):
    cam = scene[0]
    H, W, C = cam.height, cam.width, scene[5].shape[1]
    tin = to_torch(*scene[1:], grad=True)
    ref = render_reference(cam, *tin, background=background)
    rng = np.random.default_rng(1000 + seed)
    keep = (~ref.ambiguous.numpy()).astype(np.float64)
    cots = [rng.normal(size=(H, W, C)) * keep[..., None], rng.normal(size=(H, W)) * keep,
            rng.normal(size=(H, W)) * keep, rng.normal(size=(H, W, 3)) * keep[..., None]]
    loss = sum((torch.tensor(c) * o).sum() for c, o in zip(cots, _ref_outputs(ref)))
    loss.backward()
    m = B.ad()
    xs = to_drjit(*scene[1:], grad=True)
    out = render(cam, *xs, background=background)
    lf = 0
    for c, o in zip(cots, (out.features, out.alpha, out.depth, out.normal)):
        lf = lf + dr.sum(m.TensorXf(c.astype(np.float32)) * o, axis=None)
    dr.backward(lf)
    grads = []
    for name, x, t in zip(("means", "quats", "scales", "opacities", "features"), xs, tin):
        g = np.asarray(dr.grad(x).numpy(), np.float64)
        if name != "features":
            g = g.T if g.ndim == 2 else g
        grads.append((name, g, t.grad.numpy()))
    return out, ref, grads


# ---------------------------------------------------------------------------------------------
# forward and gradients against the reference

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_matches_reference(backend, seed):
    scene = random_scene(seed)
    out = render(scene[0], *to_drjit(*scene[1:]), background=[0.1, 0.2, 0.3])
    ref = render_reference(scene[0], *to_torch(*scene[1:]), background=[0.1, 0.2, 0.3])
    _compare_forward(out, ref)
    np.testing.assert_array_equal(out.meta.visible.numpy(), ref.visible.numpy())
    np.testing.assert_allclose(out.meta.radii.numpy(), ref.radii.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_vjp_matches_reference(backend, seed):
    scene = random_scene(seed, n=20 + 4 * seed)
    _, _, grads = _vjp_both(scene, seed, background=[0.3, 0.1, 0.5])
    for name, g, gr in grads:
        assert np.isfinite(g).all(), name
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= GRAD_TOL, f"{name}: relative VJP error {rel:.3g}"


@pytest.mark.parametrize("c", [1, 4, 5, 8])
def test_vjp_other_channel_counts(backend, c):
    """C = 1, 4 (the trainer's colour + roughness), 5 and 8 (channels beyond the three packed ones come from
    a separate buffer)."""
    scene = random_scene(20 + c, n=24, c=c)
    out, ref, grads = _vjp_both(scene, 20 + c, background=list(np.linspace(0.1, 0.9, c)))
    _compare_forward(out, ref)
    for name, g, gr in grads:
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= GRAD_TOL, f"{name}: relative VJP error {rel:.3g}"


def test_dense_scene_exercises_t_cutoff(backend):
    """Many opaque layers: pixels hit the T < 1e-4 stop and the 0.99 clamp; still matches."""
    scene = random_scene(7, n=60, width=16, height=16, scale_px=6.0, opacity=(0.9, 1.0))
    out, ref, grads = _vjp_both(scene, 7)
    assert ref.stopped.numpy().sum() >= 10, "scene does not exercise the T cut-off"
    _compare_forward(out, ref)
    for name, g, gr in grads:
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= GRAD_TOL, f"{name}: relative VJP error {rel:.3g}"


def test_comparison_can_fail(backend):
    """The forward check is sensitive: a half-pixel shift of the principal point must fail it."""
    cam, *arrs = random_scene(0)
    K = cam.K.copy()
    K[0, 2] += 0.5
    shifted = Camera(K, cam.w2c, cam.width, cam.height)
    out = render(shifted, *to_drjit(*arrs))
    ref = render_reference(cam, *to_torch(*arrs))
    with pytest.raises(AssertionError):
        _compare_forward(out, ref)


def test_reference_finite_differences():
    """The reference's own autograd agrees with central differences (float64) on a tiny scene."""
    cam, *arrs = random_scene(3, n=5, width=8, height=8, scale_px=2.0)
    tin = to_torch(*arrs, grad=True)
    rng = np.random.default_rng(0)
    cot = [torch.tensor(rng.normal(size=s)) for s in ((8, 8, 3), (8, 8), (8, 8), (8, 8, 3))]

    def f(*xs):
        r = render_reference(cam, *xs)
        return sum((c * o).sum() for c, o in zip(cot, _ref_outputs(r)))

    assert torch.autograd.gradcheck(f, tuple(tin), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_densification_gradient(backend):
    """meta.mean2d_grad_norm() is |dL/dxy| scaled by (W/2, H/2), xy from the reference's projection."""
    cam, *arrs = random_scene(4)
    tin = to_torch(*arrs, grad=True)
    import raster_reference as refmod

    captured = {}
    orig = refmod.project_reference

    def spy(*a, **k):
        pr = orig(*a, **k)
        pr["xy"].retain_grad()
        captured["xy"] = pr["xy"]
        return pr

    refmod.project_reference = spy
    try:
        ref = render_reference(cam, *tin)
    finally:
        refmod.project_reference = orig
    (ref.features.sum() + ref.alpha.sum()).backward()
    g = captured["xy"].grad.numpy() * np.array([cam.width / 2, cam.height / 2])
    expect = np.linalg.norm(g, axis=1)
    xs = to_drjit(*arrs, grad=True)
    out = render(cam, *xs)
    dr.backward(dr.sum(out.features, axis=None) + dr.sum(out.alpha, axis=None))
    got = out.meta.mean2d_grad_norm().numpy()
    np.testing.assert_allclose(got, expect, rtol=1e-3, atol=1e-3 * expect.max())


# ---------------------------------------------------------------------------------------------
# stages

def test_project_matches_reference(backend):
    cam, *arrs = random_scene(5)
    proj = project(camera_params(cam), *to_drjit(*arrs)[:4])
    pr = project_reference(cam, *to_torch(*arrs)[:4])
    np.testing.assert_allclose(proj.xy.numpy().T, pr["xy"].numpy(), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(proj.conic.numpy().T, pr["conic"].numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(proj.plane.numpy().T, pr["plane"].numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(proj.normal.numpy().T, pr["normal"].numpy(), atol=1e-5)
    n = proj.normal.numpy().T
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    # camera-facing: normal . (centre - camera) < 0 for every visible surfel
    view = arrs[0] - cam.center
    vis = proj.visible.numpy()
    assert ((n * view).sum(1)[vis] < 0).all()


def _square_pairs(xy, r, vis, rects) -> int:
    """(tile, surfel) pairs of the square bound: visible surfels whose box [x - r, x + r] x [y - r, y + r]
    meets a tile's rectangle of pixel centres (what binning without the ellipse test would list)."""
    return sum(int((vis & (xy[:, 0] + r >= x0) & (xy[:, 0] - r <= x1) & (xy[:, 1] + r >= y0)
                    & (xy[:, 1] - r <= y1)).sum()) for x0, x1, y0, y1 in rects)


@pytest.mark.parametrize("layout", [None, (8, 1, 1, 1), (4, 4, 16, 16), (4, 4, 4, 4), (2, 8, 4, 4)])
def test_bin_tiles_lists(backend, layout, monkeypatch):
    """Brute-force lists for the backend's tile layout and others (row-major and grouped tile ids)."""
    from polgs.raster import _project

    if layout is not None:
        monkeypatch.setitem(_project.LAYOUTS, backend, _project.TileLayout(*layout))
    cam, *arrs = random_scene(6, n=40, width=29, height=19)
    cp = camera_params(cam)
    proj = project(cp, *to_drjit(*arrs)[:4])
    bins = bin_tiles(proj, cp)
    ids, start, end = bins.ids.numpy(), bins.start.numpy(), bins.end.numpy()
    xy, r, vis = proj.xy.numpy().T, proj.radius.numpy(), proj.visible.numpy()
    a, b, c = np.asarray(proj.conic.numpy(), np.float64)
    t2 = 2 * np.log(np.maximum(255 * arrs[3], 1.0))
    z = proj.depth.numpy()
    T = bins.layout.tile
    assert bins.n_tiles_x == -(-29 // T) and bins.n_tiles_y == -(-19 // T) and len(ids) == bins.n_entries
    n_hit, seen, rects = 0, set(), []
    for t in range(bins.n_tiles):
        lst = bins.order.numpy()[ids[start[t]:end[t]]]
        x0, x1, y0, y1 = bins.tile_rect(t)
        if x0 >= cam.width or y0 >= cam.height:  # a padding id of the last tile group: nothing listed
            assert len(lst) == 0, f"tile {t} lies off the image but lists surfels"
            continue
        seen.add((x0, y0))
        x1, y1 = min(x1, cam.width - 1), min(y1, cam.height - 1)
        rects.append((x0, x1, y0, y1))
        # every surfel with a pixel of alpha >= 1/255 in the tile is listed (float64, pixel by pixel) ...
        py, px = np.mgrid[y0:y1 + 1, x0:x1 + 1].reshape(2, -1, 1)
        dx, dy = xy[:, 0] - px, xy[:, 1] - py
        q = a * dx * dx + 2 * b * dx * dy + c * dy * dy
        hit = vis & (q <= t2).any(0)
        assert set(np.nonzero(hit)[0].tolist()) <= set(lst.tolist()), f"tile {t} misses a contributor"
        # ... and every listed one has its cut-off ellipse meet the tile (sampled 0.1 px finely)
        sy, sx = np.mgrid[y0:y1 + 1e-9:0.1, x0:x1 + 1e-9:0.1].reshape(2, -1, 1)
        dx, dy = xy[lst, 0] - sx, xy[lst, 1] - sy
        qs = (a[lst] * dx * dx + 2 * b[lst] * dx * dy + c[lst] * dy * dy).min(0)
        assert (qs <= t2[lst] * 1.01 + 0.05).all(), f"tile {t} lists a surfel whose ellipse misses it"
        n_hit += hit.sum()
        assert len(lst) == len(set(lst.tolist()))
        assert (np.diff(z[lst]) >= 0).all(), f"tile {t} not depth sorted"
    assert len(seen) == bins.n_tiles_x * bins.n_tiles_y, "some tile of the image has no id"
    assert n_hit > 0
    assert bins.n_entries < _square_pairs(xy, r, vis, rects), "the ellipse test culled nothing on tilted surfels"


@pytest.mark.parametrize("seed", [0, 7])
def test_ellipse_culling_keeps_every_contributor(backend, seed):
    """On elongated, tilted surfels (the case the ellipse test is for) binning drops a sizeable share of
    the square bound's (tile, surfel) pairs, and the images and gradients still match the float64
    reference, which composites every surfel in every pixel."""
    scene = list(random_scene(seed, n=80, width=40, height=32, scale_px=5.0))
    scene[3] = scene[3] * np.array([1.0, 0.15])  # needle-like surfels
    out, ref, grads = _vjp_both(scene, seed)
    _compare_forward(out, ref)
    for name, g, gr in grads:
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= GRAD_TOL, f"{name}: relative VJP error {rel:.3g}"
    bins, proj = out.meta.bins, out.meta.projected
    rects = [bins.tile_rect(t) for t in range(bins.n_tiles)]
    rects = [(x0, min(x1, 39), y0, min(y1, 31)) for x0, x1, y0, y1 in rects if x0 < 40 and y0 < 32]
    square = _square_pairs(proj.xy.numpy().T, proj.radius.numpy(), proj.visible.numpy(), rects)
    assert out.meta.n_entries <= 0.85 * square, f"ellipse culling kept {out.meta.n_entries} of {square} pairs"


def test_stages_chain_equals_render(backend):
    cam, *arrs = random_scene(8)
    xs = to_drjit(*arrs)
    cp = camera_params(cam)
    proj = project(cp, *xs[:4])
    f, a, d, n = rasterize(proj, bin_tiles(proj, cp), cp, xs[4])
    out = render(cam, *xs)
    for x, y in zip((f, a, d, n), (out.features, out.alpha, out.depth, out.normal)):
        np.testing.assert_array_equal(x.numpy(), y.numpy())


# ---------------------------------------------------------------------------------------------
# edge cases

def _cam(w, h, eye=(0.3, -3.0, 0.8)):
    return Camera(intrinsics_from_fov(w, h, 50.0), look_at(np.array(eye), np.zeros(3)), w, h)


def _empty_scene(c=3):
    return np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 2)), np.zeros(0), np.zeros((0, c))


def test_zero_surfels(backend):
    out = render(_cam(10, 6), *to_drjit(*_empty_scene()), background=[0.5, 0.25, 1.0])
    f, a, d, n = _outputs(out)
    assert f.shape == (6, 10, 3) and a.shape == (6, 10) and d.shape == (6, 10) and n.shape == (6, 10, 3)
    np.testing.assert_allclose(f, np.broadcast_to([0.5, 0.25, 1.0], f.shape))
    assert (a == 0).all() and (d == 0).all() and (n == 0).all()
    assert dr.width(out.meta.radii) == 0


def test_all_behind_camera_and_off_screen(backend):
    cam, *arrs = random_scene(9)
    means = arrs[0]
    behind = cam.center + (cam.center - means)  # mirrored behind the camera
    far_side = means + np.array([40.0, 0, 0])  # far off to the side: off screen
    for pts in (behind, far_side):
        xs = to_drjit(pts, *arrs[1:], grad=True)
        out = render(cam, *xs)
        assert out.meta.n_entries == 0
        assert not out.meta.visible.numpy().any()
        assert (out.alpha.numpy() == 0).all()
        dr.backward(dr.sum(out.features, axis=None) + dr.sum(out.alpha, axis=None))
        g = dr.grad(xs[0]).numpy()
        assert np.isfinite(g).all() and (g == 0).all()


@pytest.mark.parametrize("size", [(1, 1), (13, 5), (5, 21), (24, 16)])
def test_image_sizes(backend, size):
    w, h = size
    cam, *arrs = random_scene(10, n=16, width=w, height=h, scale_px=max(1.0, min(w, h) / 6))
    _, ref, grads = _vjp_both((cam, *arrs), 10)
    out = render(cam, *to_drjit(*arrs))
    _compare_forward(out, ref)
    for name, g, gr in grads:
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= GRAD_TOL or np.linalg.norm(gr) < 1e-8, f"{name} {size}: {rel:.3g}"


@pytest.mark.parametrize("scale_px", [0.05, 40.0])
def test_tiny_and_huge_surfels(backend, scale_px):
    cam, *arrs = random_scene(11, n=12, width=24, height=16, scale_px=scale_px)
    out, ref, grads = _vjp_both((cam, *arrs), 11)
    _compare_forward(out, ref)
    for name, g, gr in grads:
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= GRAD_TOL, f"{name}: {rel:.3g}"


def test_no_feature_channels(backend):
    cam, *arrs = random_scene(12)
    arrs[-1] = np.zeros((len(arrs[3]), 0))
    xs = to_drjit(*arrs, grad=True)
    out = render(cam, *xs)
    assert out.features.shape == (cam.height, cam.width, 0)
    ref = render_reference(cam, *to_torch(*arrs))
    ok = ~ref.ambiguous.numpy()
    np.testing.assert_allclose(out.alpha.numpy()[ok], ref.alpha.numpy()[ok], atol=2e-5)
    dr.backward(dr.sum(out.alpha, axis=None))
    assert np.isfinite(dr.grad(xs[0]).numpy()).all()


@pytest.mark.parametrize("which", ["means", "quats", "scales", "opacities", "features"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_inputs_raise(backend, which, bad):
    cam, *arrs = random_scene(13, n=6)
    idx = ["means", "quats", "scales", "opacities", "features"].index(which)
    a = np.array(arrs[idx], dtype=np.float64)
    a.reshape(-1)[1] = bad
    arrs[idx] = a
    with pytest.raises(ValueError, match=which):
        render(cam, *to_drjit(*arrs))


def test_zero_quaternion_raises(backend):
    cam, *arrs = random_scene(13, n=6)
    arrs[1][2] = 0
    with pytest.raises(ValueError, match="quat"):
        render(cam, *to_drjit(*arrs))


def test_no_recompilation_across_steps(backend):
    """New N and a new camera (same image size and C) compile no kernel (dr.opaque everywhere).

    N is drawn fresh each run (up to 1000, one capacity bucket of the gradient buffer), so kernels
    that baked N in could not be served from Dr.Jit's on-disk cache of an earlier run."""
    rng = np.random.default_rng()
    ns = rng.choice(np.arange(20, 1000), 4, replace=False)

    def make(seed, n, eye, fscale):
        cam, *arrs = random_scene(seed, n=int(n), width=32, height=24)
        cam = Camera(cam.K * np.array([[fscale, 1, 1], [1, fscale, 1], [1, 1, 1]]),
                     look_at(np.array(eye), np.zeros(3)), 32, 24)
        xs = to_drjit(*arrs, grad=True)
        dr.eval(xs)
        return cam, xs

    def step(cam, xs):
        out = render(cam, *xs)
        dr.backward(dr.sum(out.features, axis=None) + dr.sum(out.depth, axis=None) +
                    dr.sum(out.normal, axis=None) + dr.sum(out.alpha, axis=None))
        dr.eval([dr.grad(x) for x in xs])
        out.meta.mean2d_grad_norm().numpy()

    scenes = [make(0, ns[0], (0.3, -3.0, 0.8), 1.0), make(1, ns[1], (0.2, -3.1, 0.9), 1.02),
              make(2, ns[2], (-0.5, -2.9, 1.0), 0.97), make(3, ns[3], (0.1, -3.3, 0.2), 1.05)]
    flag = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        step(*scenes[0])
        step(*scenes[1])
        dr.kernel_history()  # clear
        step(*scenes[2])
        step(*scenes[3])
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)
    fresh = [k for k in hist if k["type"] == dr.KernelType.JIT and not k.get("cache_hit", 0)]
    assert len(hist) > 0 and fresh == [], f"{len(fresh)} kernels compiled on steps with new N / camera"


@pytest.mark.parametrize("layout", [(8, 1, 1, 1), (8, 1, 16, 16), (8, 2, 2, 8), (4, 4, 16, 16), (4, 4, 4, 4),
                                    (4, 1, 8, 2), (4, 2, 1, 1), (2, 8, 4, 4)])
def test_tile_layouts_agree(backend, layout, monkeypatch):
    """Every tile layout (tile size, tile grouping, pixels per lane; CUDA uses (8, 1, 1, 1), LLVM
    (4, 4, 16, 16) on 16-lane packets and (4, 4, 4, 4) on narrower ones) gives the same images and gradients
    as this machine's default, on an image that is not a whole number of tiles or groups."""
    from polgs.raster import _project

    scene = random_scene(14, n=30, width=21, height=18)
    base_out, _, base_grads = _vjp_both(scene, 14)
    monkeypatch.setitem(_project.LAYOUTS, backend, _project.TileLayout(*layout))
    assert camera_params(scene[0]).layout == _project.TileLayout(*layout)
    out, _, grads = _vjp_both(scene, 14)
    for x, y in zip(_outputs(out), _outputs(base_out)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    for (name, g, _), (_, gb, _) in zip(grads, base_grads):
        np.testing.assert_allclose(g, gb, rtol=1e-4, atol=1e-5 * np.abs(gb).max(), err_msg=name)


def test_llvm_layout_follows_the_packet_width(monkeypatch):
    """The LLVM layout: one lane per 4x4 tile on 16-lane (AVX-512) packets, four lanes of 4 pixels on 8-lane
    (AVX2) and narrower ones, the wide one where the width is unknown; tile_layout() picks it from
    polgs.llvm_target.vector_width() on first use."""
    from polgs import llvm_target
    from polgs.raster import _project

    assert _project.llvm_layout(16) == _project.llvm_layout(None) == _project.TileLayout(4, 4, 16, 16)
    assert _project.llvm_layout(8) == _project.llvm_layout(4) == _project.TileLayout(4, 4, 4, 4)
    monkeypatch.setattr(B, "backend", lambda: "llvm")
    for width in (8, 16):
        monkeypatch.delitem(_project.LAYOUTS, "llvm", raising=False)
        monkeypatch.setattr(llvm_target, "vector_width", lambda w=width: w)
        assert _project.tile_layout() == _project.llvm_layout(width)
        monkeypatch.setattr(llvm_target, "vector_width", lambda: 4 if width == 16 else 16)
        assert _project.tile_layout() == _project.llvm_layout(width)  # chosen once, then kept
    width = llvm_target.vector_width()
    assert width is None or width in (4, 8, 16)


def test_tiled_torch_reference_agrees_without_t_cutoff():
    """The benchmark's torch tiled baseline computes the same images where T stays above 1e-4."""
    from raster_reference import render_reference_tiled

    cam, *arrs = random_scene(15, n=20, width=21, height=13)
    ts = to_torch(*arrs)
    ref = render_reference(cam, *ts)
    tiled = render_reference_tiled(cam, *ts)
    assert not ref.stopped.any()
    for x, y in zip(tiled, _ref_outputs(ref)):
        np.testing.assert_allclose(x.detach().numpy(), y.detach().numpy(), atol=1e-10)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_balanced_lanes_agree_with_tile_order(backend, threads, monkeypatch, restore_threads):
    """The backward loop's lanes take the tiles in the order of their work (docs/raster.md "Balanced
    lanes"): the same images and, up to the order of the gradient sums, the same gradients as tile order,
    on an image that is not a whole number of tiles or groups and at several pool sizes."""
    from polgs.raster import _kernels

    if backend == "llvm":
        dr.set_thread_count(threads)
    scene = random_scene(31, n=60, width=37, height=29)
    monkeypatch.setattr(_kernels, "BALANCE", False)
    base_out, _, base_grads = _vjp_both(scene, 31)
    monkeypatch.setattr(_kernels, "BALANCE", True)
    out, ref, grads = _vjp_both(scene, 31)
    for x, y in zip(_outputs(out), _outputs(base_out)):
        np.testing.assert_array_equal(x, y)  # the forward is untouched
    for (name, g, gr), (_, gb, _) in zip(grads, base_grads):
        np.testing.assert_allclose(g, gb, rtol=1e-4, atol=1e-5 * np.abs(gb).max(), err_msg=name)
        rel = np.linalg.norm(g - gr) / max(np.linalg.norm(gr), 1e-12)
        assert rel <= GRAD_TOL, f"{name}: relative VJP error {rel:.3g}"


@pytest.mark.parametrize("n, blocks", [(16, 1), (4096, 2), (100, 3), (7, 2)])
def test_slot_ranks_deal_chunks_of_similar_work_to_equal_blocks(n, blocks):
    """Every work rank is taken by exactly one slot; a chunk of CHUNK consecutive ranks stays together; the
    launch's `blocks` equal parts get every blocks-th chunk, so their total work is as even as the chunks'."""
    from polgs.raster._kernels import CHUNK, _slot_ranks

    r = np.asarray(_slot_ranks(n, blocks))
    assert sorted(r.tolist()) == list(range(n))
    n_ch = -(-n // CHUNK)
    dealt = sorted(range(n_ch), key=lambda c: (c % blocks, c // blocks))  # block by block, in rank order
    np.testing.assert_array_equal(r, np.concatenate([np.arange(c * CHUNK, min(c * CHUNK + CHUNK, n)) for c in dealt]))
    if n == 4096:  # ranks 0..n-1 as the work: the two halves carry the same total within one chunk's spread
        half = r.astype(np.int64).reshape(2, -1).sum(1)  # tile order would give 1 : 3
        assert abs(half[0] - half[1]) <= 0.01 * half.mean()
