"""The rasterizer's median and front depths (forward only, for meshing) against the float64 reference, and
the depth the mesh fuses (outputs.mesh_depth)."""

from __future__ import annotations

import drjit as dr
import numpy as np
import pytest

from polgs import backend as B
from polgs.raster import render
from raster_reference import render_reference
from raster_scenes import random_scene, to_drjit, to_torch


@pytest.fixture(params=["llvm", "cuda"])
def backend(request):
    if request.param == "cuda" and not dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("Dr.Jit CUDA backend not available on this machine")
    prev = B.backend()
    B.set_backend(request.param)
    yield request.param
    B.set_backend(prev)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_median_depth_matches_reference(backend, seed):
    scene = random_scene(seed, n=40)
    out = render(scene[0], *to_drjit(*scene[1:]))
    ref = render_reference(scene[0], *to_torch(*scene[1:]))
    H, W = scene[0].height, scene[0].width
    md = np.asarray(out.median_depth().array).reshape(H, W)
    rmd = ref.median_depth.numpy()
    ok = ~ref.median_ambiguous.numpy()
    assert (rmd[ok] > 0).sum() > 20  # the scenes have pixels where the ray mostly stops
    np.testing.assert_allclose(md[ok], rmd[ok], rtol=1e-4, atol=1e-5)
    alpha = ref.alpha.detach().numpy()
    assert np.all(md[ok & (alpha < 0.5 - 1e-3)] == 0)  # never crossed: no median


def test_median_depth_is_the_front_surface(backend):
    """Two parallel disks, the front one semi-transparent (alpha ~0.6): the expected depth lies between
    them, the median depth on the front sheet."""
    from polgs.camera import Camera

    m = B.ad()
    K = np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    cam = Camera(K=K, w2c=np.eye(4), width=32, height=32)
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])  # one wide disk per sheet
    n = 2
    op = np.array([0.6, 0.99])
    means = m.Array3f(*[m.Float(pts[:, i]) for i in range(3)])
    quats = m.Array4f(m.Float(np.ones(n)), m.Float(np.zeros(n)), m.Float(np.zeros(n)), m.Float(np.zeros(n)))
    scales = m.Array2f(m.Float(np.full(n, 0.5)), m.Float(np.full(n, 0.5)))
    feats = m.TensorXf(np.zeros((n, 3), np.float32))
    out = render(cam, means, quats, scales, m.Float(op), feats)
    c = slice(14, 18)  # the centre, where the front disk's alpha is ~0.6
    md = np.asarray(out.median_depth().array).reshape(32, 32)[c, c]
    ed = np.asarray(out.normalized_depth().array).reshape(32, 32)[c, c]
    np.testing.assert_allclose(md, 2.0, rtol=1e-4)
    assert np.all(ed > 2.05)  # the expected depth is pulled behind the front sheet


def test_surface_probe_first_hit_and_depth_bias(backend):
    """A translucent front sheet (opacity 0.3) before an opaque back sheet: the first-hit opacity and depth
    are the front's, the median depth lies on the back sheet, and polgs.metrics reads the back sheet's offset from
    a GT plane at the front as (z_back - z_front) / (z_front / f) pixel footprints."""
    from polgs.camera import Camera
    from polgs.metrics import depth_bias_px

    m = B.ad()
    f = 40.0
    K = np.array([[f, 0, 16], [0, f, 16], [0, 0, 1]])
    cam = Camera(K=K, w2c=np.eye(4), width=32, height=32)
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.1]])
    n = 2
    means = m.Array3f(*[m.Float(pts[:, i]) for i in range(3)])
    quats = m.Array4f(m.Float(np.ones(n)), m.Float(np.zeros(n)), m.Float(np.zeros(n)), m.Float(np.zeros(n)))
    scales = m.Array2f(m.Float(np.full(n, 0.5)), m.Float(np.full(n, 0.5)))
    feats = m.TensorXf(np.zeros((n, 3), np.float32))
    out = render(cam, means, quats, scales, m.Float(np.array([0.3, 0.99])), feats)
    md, o1, d1 = (np.asarray(x.array).reshape(32, 32) for x in out.surface_probe())
    c = slice(14, 18)
    np.testing.assert_allclose(o1[c, c], 0.3, rtol=1e-6)
    np.testing.assert_allclose(d1[c, c], 2.0, rtol=1e-4)  # the first surfel met: the front sheet
    np.testing.assert_allclose(md[c, c], 2.1, rtol=1e-4)
    np.testing.assert_array_equal(md, np.asarray(out.median_depth().array).reshape(32, 32))
    valid = np.zeros((32, 32), bool)
    valid[c, c] = True
    bias = depth_bias_px(md, np.full((32, 32), 2.0), valid, cam)
    assert bias.size == 16
    np.testing.assert_allclose(bias, 0.1 / (2.0 / f), rtol=1e-3)  # 2 px footprints behind
    # where no surfel reaches the ray, the probe reads 0
    out_far = render(cam, means, quats, m.Array2f(m.Float(np.full(n, 0.01)), m.Float(np.full(n, 0.01))),
                     m.Float(np.array([0.3, 0.99])), feats)
    assert np.asarray(out_far.surface_probe()[1].array).reshape(32, 32)[0, 0] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_front_depth_matches_reference(backend, seed):
    """surface_probe(FRONT_LEVEL): the depth where T first falls below 0.9, against the reference's crossing
    of the same level."""
    from polgs.outputs import FRONT_LEVEL

    scene = random_scene(seed, n=40)
    out = render(scene[0], *to_drjit(*scene[1:]))
    ref = render_reference(scene[0], *to_torch(*scene[1:]), level=FRONT_LEVEL)
    H, W = scene[0].height, scene[0].width
    fd = np.asarray(out.surface_probe(FRONT_LEVEL)[0].array).reshape(H, W)
    md = np.asarray(out.median_depth().array).reshape(H, W)
    rfd = ref.median_depth.numpy()
    ok = ~ref.median_ambiguous.numpy()
    assert (rfd[ok] > 0).sum() > (md > 0).sum() > 20  # more pixels gather 10 % opacity than 50 %
    np.testing.assert_allclose(fd[ok], rfd[ok], rtol=1e-4, atol=1e-5)


def test_front_depth_is_the_translucent_front_sheet(backend):
    """A front sheet of opacity 0.3 before an opaque one: the median depth is the back sheet's, the front
    depth (T = 0.7 < 0.9 after the first sheet) the front's."""
    from polgs.camera import Camera
    from polgs.outputs import FRONT_LEVEL

    m = B.ad()
    cam = Camera(K=np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]), w2c=np.eye(4), width=32, height=32)
    n = 2
    means = m.Array3f(m.Float([0.0, 0.0]), m.Float([0.0, 0.0]), m.Float([2.0, 2.1]))
    quats = m.Array4f(m.Float(np.ones(n)), m.Float(np.zeros(n)), m.Float(np.zeros(n)), m.Float(np.zeros(n)))
    scales = m.Array2f(m.Float(np.full(n, 0.5)), m.Float(np.full(n, 0.5)))
    out = render(cam, means, quats, scales, m.Float(np.array([0.3, 0.99])), m.TensorXf(np.zeros((n, 3), np.float32)))
    c = slice(14, 18)
    fd = np.asarray(out.surface_probe(FRONT_LEVEL)[0].array).reshape(32, 32)[c, c]
    md = np.asarray(out.median_depth().array).reshape(32, 32)[c, c]
    np.testing.assert_allclose(fd, 2.0, rtol=1e-4)
    np.testing.assert_allclose(md, 2.1, rtol=1e-4)


@pytest.mark.parametrize("how", ["mean", "median", "front"])
def test_the_mesh_fuses_the_configured_depth(sphere, tmp_path, monkeypatch, how):
    """write_outputs hands the TSDF the depth outputs.mesh_depth names (the renders' mean, median or front
    depth), on the pixels where alpha > 0.5 and the probe crossed its level; the EXR carries ZF."""
    import polgs.mesh
    from polgs.config import FitConfig, replace
    from polgs.exr import read_exr
    from polgs.fit import Trainer
    from polgs.outputs import MESH_DEPTHS, render_all, write_outputs

    got = {}
    real = polgs.mesh.mesh_from_depth

    def spy(depths, masks, cameras, **kw):
        got["depths"], got["masks"] = depths, masks
        return real(depths, masks, cameras, **kw)

    monkeypatch.setattr(polgs.mesh, "mesh_from_depth", spy)
    cfg = replace(FitConfig(iterations=0), n_init=400, hull_grid=32, env_resolution=8, init_opacity=0.5,
                  mesh_resolution=32, mesh_depth=how)
    tr = Trainer(sphere, tmp_path / "run", cfg, progress=False)
    write_outputs(tr, tmp_path / "run", log=lambda _: None)
    ref = render_all(tr, tmp_path / "again")
    key = MESH_DEPTHS[how]
    for d, mk, r in zip(got["depths"], got["masks"], ref):
        np.testing.assert_array_equal(d, r[key])
        np.testing.assert_array_equal(mk, (r["alpha"] > 0.5) & ((r[key] > 0) if how != "mean" else True))
    r0 = ref[0]
    assert ((r0["front_depth"] > 0) & (r0["median_depth"] > 0)).sum() > 50
    assert not np.array_equal(r0["front_depth"], r0["median_depth"])  # the opacity-0.5 seeds stack
    ch = read_exr(next((tmp_path / "run" / "renders").glob("*.exr")))
    assert "ZF" in ch
