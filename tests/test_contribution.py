"""polgs.contribution: each surfel's blending weight summed over a view's pixels, against the torch
reference rasterizer (tests/raster_reference.py) and against hand-made stacks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from polgs import backend
from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.contribution import contribution, view_weights
from raster_reference import render_reference
from raster_scenes import random_scene, to_torch


@pytest.fixture(autouse=True, scope="module")
def _llvm():
    backend.set_backend("llvm")


def surfels(means, quats, scales, opac):
    return {"means": np.asarray(means), "quats": np.asarray(quats), "scales": np.asarray(scales),
            "opacities": np.asarray(opac)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_view_weights_match_the_reference_compositor(seed):
    cam, means, quats, scales, opac, _ = random_scene(seed, n=30, width=32, height=28)
    got = view_weights(cam, surfels(means, quats, scales, opac), lowpass=0.3)
    tm, tq, ts, to, tf = to_torch(means, quats, scales, opac, np.ones((len(opac), 1)))
    tf.requires_grad_(True)
    ref = render_reference(cam, tm, tq, ts, to, tf)
    ref.features.sum().backward()
    want = tf.grad[:, 0].numpy()
    assert want.max() > 1.0  # the scene covers pixels
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3)


def stack(n_layers: int, opacity: float, gap: float = 0.05, front_scale: float = 0.15, scale: float = 0.15):
    """n_layers parallel discs facing a camera on the z axis, gap apart, the first (front_scale) at the origin."""
    K = intrinsics_from_fov(48, 48, 40.0)
    cam = Camera(K, look_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), up=(0, 1, 0)), 48, 48)
    means = np.array([[0.0, 0.0, -gap * k] for k in range(n_layers)])
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n_layers, 1))
    scales = np.full((n_layers, 2), scale)
    scales[0] = front_scale
    return cam, surfels(means, quats, scales, np.full(n_layers, opacity))


def test_a_disc_behind_an_opaque_one_carries_almost_nothing():
    cam, s = stack(2, 0.99, front_scale=0.6, scale=0.05)  # the back disc inside the front's opaque core
    w = view_weights(cam, s, lowpass=0.3)
    alone = view_weights(cam, {k: v[1:] for k, v in s.items()}, lowpass=0.3)
    assert w[0] > 200 and alone[0] > 5  # both cover pixels
    assert w[1] < 0.03 * alone[0]  # ~1-4 % of the light passes the front disc there


def test_translucent_layers_share_the_weight_front_to_back():
    o = 0.3
    cam, s = stack(3, o)
    w = view_weights(cam, s, lowpass=0.3)
    # equal Gaussian discs, alpha = o G: W_k ~ (z_0 / z_k)^2 integral of o G (1 - o G)^k, and for a 2D Gaussian
    # integral G^(m+1) / integral G = 1 / (m + 1): W_1 / W_0 = 1 - o/2, W_2 / W_1 = (1 - o + o^2/3) / (1 - o/2)
    z = 3.0 + 0.05 * np.arange(3)
    want = np.array([1 - o / 2, (1 - o + o * o / 3) / (1 - o / 2)]) * (z[:-1] / z[1:]) ** 2
    np.testing.assert_allclose(w[1:] / w[:-1], want, rtol=0.02)


def test_contribution_is_the_largest_over_the_views():
    cam, s = stack(2, 0.99, front_scale=0.6, scale=0.6)
    back = Camera(cam.K, look_at(np.array([0.0, 0.0, -3.0]), np.zeros(3), up=(0, 1, 0)), 48, 48)
    one, other = view_weights(cam, s, 0.3), view_weights(back, s, 0.3)
    assert one[0] > 1.5 * one[1] and other[1] > 1.5 * other[0]  # each disc is the front one from one side
    # rtol: the weights are float32 gradients summed by the backward's atomic adds, whose order differs
    # between calls on more than one Dr.Jit thread (seen: 2.6e-7 relative, under load)
    np.testing.assert_allclose(contribution([cam, back], s, 0.3), np.maximum(one, other), rtol=1e-5)


def test_density_control_prunes_by_weight_at_the_end_of_densification():
    from polgs.config import DensifyConfig
    from polgs.densify import Densifier
    from polgs.model import GROUPS, SurfelModel
    from polgs.optim import Adam

    rng = np.random.default_rng(0)
    n = 8
    m = SurfelModel.from_points(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), 0.1, seed=0)
    opt = Adam(m.params, {k: 0.01 for k in GROUPS}, GROUPS)
    opt.load_state_dict({**opt.state_dict(), "m.means": np.repeat(np.arange(n, dtype=np.float32), 3)}, m.params)
    weights = np.array([0.5, 0.01, 2.0, 0.09, 0.1, 3.0, 0.0, 0.2])
    seen = []
    d = Densifier(DensifyConfig(prune_weight=0.1, start=10_000), extent=1.0, n=n,
                  weigh=lambda model: seen.append(model.n) or weights)
    d.state.count[:] = np.arange(n)
    assert d.step(999, m, opt, n_views=1, iterations=2000) is None and not seen  # only at the stop (T/2)
    info = d.step(1000, m, opt, n_views=1, iterations=2000)
    keep = np.nonzero(weights >= 0.1)[0]
    assert seen == [n] and info["pruned"] == n - len(keep) and m.n == len(keep)
    np.testing.assert_array_equal(opt.moments("means")[0][:, 0], keep)  # the moments follow their surfels
    np.testing.assert_array_equal(d.state.count, keep)  # and so do the statistics


def test_prune_by_weight_never_empties_the_model():
    from polgs.config import DensifyConfig
    from polgs.densify import Densifier
    from polgs.model import GROUPS, SurfelModel
    from polgs.optim import Adam

    m = SurfelModel.from_points(np.eye(3), np.eye(3), 0.1)
    opt = Adam(m.params, {k: 0.01 for k in GROUPS}, GROUPS)
    d = Densifier(DensifyConfig(prune_weight=1.0), extent=1.0, n=3, weigh=lambda model: np.array([0.1, 0.3, 0.2]))
    assert d.prune_hidden(m, opt)["n"] == 1 and m.n == 1


def test_a_fit_prunes_its_hidden_surfels_once_densification_stops(tmp_path):
    """The trainer weighs its surfels in every training view (Trainer.blending_weights) at iteration T/2."""
    from analytic_scene import make_sphere_dataset
    from fit_settings import settings
    from polgs.config import DensifyConfig
    from polgs.dataset import load_dataset
    from polgs.fit import Trainer

    make_sphere_dataset(tmp_path / "ds", n_views=3, size=32)
    cfg, run = settings(iterations=8, n_init=400, hull_grid=24, env_resolution=8, lambda_dssim=0.0, lambda_dn=0.0,
                        lambda_curv=0.0, threads=1, checkpoint_every=10**6,
                        densify=DensifyConfig(start=10**6, prune_weight=0.5))
    tr = Trainer(load_dataset(tmp_path / "ds"), tmp_path / "run", cfg, run, progress=False)
    stats = [tr.step(it) for it in range(8)]
    assert [s.n for s in stats[:3]] == [400] * 3
    pruned = stats[3].densify["pruned"]  # step 3 ends at iteration 4 = T/2
    assert 0 < pruned < 400 and all(s.n == 400 - pruned for s in stats[3:])
    assert all(s.densify is None for s in stats[4:])  # once
    # the survivors carried >= 0.5 px before; removing surfels only raises the others' transmittance
    assert tr.blending_weights(tr.model).min() >= 0.5 * 0.9
