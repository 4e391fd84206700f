"""`--densify.mask-prune`: the masks police the surfels at every densification. A surfel whose centre
projects onto some view's background is pruned; one whose disc (±1σ) reaches the background is split
(docs/method.md, "Density control"). Checked on a sphere seen by three cameras, with exact masks."""

from types import SimpleNamespace

import numpy as np
import pytest

from analytic_scene import RADIUS, make_sphere_dataset, ray_sphere
from polgs.camera import Camera, intrinsics_from_fov, look_at
from fit_settings import settings
from polgs.dataset import load_dataset
from polgs.densify import DensifyConfig, Densifier, grow_mask
from polgs.fit import Trainer
from polgs.model import GROUPS, SurfelModel
from polgs.optim import Adam, update_params

R = 0.5  # sphere radius


def _views(size=64):
    out = []
    for eye in ([3.0, 0.0, 0.5], [0.0, 3.0, 0.5], [-2.0, -2.0, 1.0]):
        cam = Camera(intrinsics_from_fov(size, size, 40), look_at(eye, [0, 0, 0]), size, size)
        out.append(SimpleNamespace(camera=cam, mask=ray_sphere(cam, R)[0]))
    return out


def _model():
    """0: a small surfel on the sphere; 1: one floating above it; 2: a wide one tangent to the sphere."""
    pts = np.array([[R, 0, 0], [0, 0, 0.9], [0, R, 0]], np.float64)
    nrm = np.array([[1.0, 0, 0], [0, 0, 1], [0, 1, 0]])
    m = SurfelModel.from_points(pts.astype(np.float32), nrm, spacing=0.01, opacity=0.5)
    h = m.to_host()
    h["log_scales"][2] = np.log(0.3)
    m = SurfelModel(h)
    return m, Adam(m.params, {k: 0.01 for k in GROUPS}, GROUPS)


def _slow_off_mask(views, p, px):
    """Reference: for each view and point, the distance (pixels) from its projection to the nearest mask
    pixel centre, off when it exceeds px (in front of the camera and inside the image only)."""
    count = np.zeros(len(p), int)
    for v in views:
        vv, uu = np.nonzero(v.mask)
        for i, x in enumerate(p):
            uv, z = v.camera.project(x[None])
            u, w = uv[0]
            ui, wi = int(np.round(u)), int(np.round(w))
            if z[0] <= 0 or not (0 <= ui < v.camera.width and 0 <= wi < v.camera.height):
                continue
            count[i] += np.min(np.hypot(uu - ui, vv - wi)) > px
    return count


def test_grow_mask_is_the_euclidean_neighbourhood():
    m = np.zeros((9, 9), bool)
    m[4, 4] = True
    g = grow_mask(m, 1.5)
    assert g[3:6, 3:6].all() and g.sum() == 9  # diagonal neighbours at sqrt(2) <= 1.5, (4, 6) at 2 is not
    assert grow_mask(m, 2.0).sum() == 13
    assert (grow_mask(m, 0) == m).all()


def test_off_mask_matches_a_brute_force_reference():
    views = _views(32)
    d = Densifier(DensifyConfig(mask_prune=True, mask_prune_px=1.5), extent=3.0, n=1, views=views)
    rng = np.random.default_rng(0)
    p = rng.uniform(-1.0, 1.0, (300, 3))
    assert np.array_equal(d.off_mask(p), _slow_off_mask(views, p, 1.5))
    assert 0 < (d.off_mask(p) > 0).mean() < 1  # both kinds of points occur


def test_mask_prune_prunes_the_floater_and_splits_the_wide_surfel():
    views = _views()
    m, opt = _model()
    d = Densifier(DensifyConfig(mask_prune=True, grad_threshold=1.0), extent=3.0, n=m.n, views=views)
    off, spanning = d.mask_violations(m.to_host()["means"], m.to_host()["quats"], np.exp(m.to_host()["log_scales"]))
    assert off.tolist() == [False, True, False] and spanning.tolist() == [False, False, True]
    d.observe(np.zeros(3), np.ones(3))  # no gradient: nothing is hot
    info = d.densify_and_prune(m, opt, prune_big=False)
    assert info["off_mask"] == 1 and info["spanning"] == 1 and info["split"] == 1 and info["cloned"] == 0
    h = m.to_host()
    assert m.n == 3  # the small one, and the two children of the wide one (both land on the masks: seed 0)
    assert np.allclose(h["means"][0], [R, 0, 0])
    assert np.allclose(np.exp(h["log_scales"][1:]), 0.3 / 1.6, rtol=1e-5)


def test_without_mask_prune_nothing_is_tested():
    m, opt = _model()
    d = Densifier(DensifyConfig(grad_threshold=1.0), extent=3.0, n=m.n, views=_views())
    assert d.silhouettes == []
    d.observe(np.zeros(3), np.ones(3))
    info = d.densify_and_prune(m, opt, prune_big=False)
    assert m.n == 3 and info["pruned"] == 0 and info["split"] == 0 and info["off_mask"] == 0


@pytest.fixture(scope="module")
def sphere_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("maskprune") / "s"
    make_sphere_dataset(root, n_views=4, size=48)
    return root


def test_trainer_with_mask_prune_keeps_every_centre_on_the_masks(sphere_ds, tmp_path):
    dens = DensifyConfig(start=10, interval=10, stop=1000, mask_prune=True, opacity_reset_every=0)
    cfg = settings(iterations=30, n_init=200, hull_grid=32, env_resolution=8, warmup=1000, densify=dens,
                   checkpoint_every=10**6, log_every=10)
    tr = Trainer(load_dataset(sphere_ds), tmp_path / "run", *cfg, progress=False)
    # a floater, as a badly placed split child would be: added far above the sphere
    h = tr.model.to_host()
    h["means"][0] = [0.0, 0.0, 1.35 * RADIUS]
    update_params([tr.model], {"means": h["means"]})  # same count: the moments stay
    assert tr.densifier.off_mask(h["means"][:1])[0] > 0
    for it in range(10):
        stats = tr.step(it)
    assert stats.densify is not None and stats.densify["off_mask"] >= 1
    h = tr.model.to_host()
    off, _ = tr.densifier.mask_violations(h["means"], h["quats"], np.exp(h["log_scales"]))
    assert not off.any()
