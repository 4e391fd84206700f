"""Surfel model activations, Adam against a closed-form quadratic, densification bookkeeping."""

import drjit as dr
import numpy as np
import pytest

from polgs import backend
from polgs.densify import DensifyConfig, Densifier
from polgs.rotation import quat_to_matrix
from polgs.model import GROUPS, SurfelModel
from polgs.optim import Adam


def _model(n=50, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3))
    nrm = rng.normal(size=(n, 3))
    return SurfelModel.from_points(pts, nrm, spacing=0.05, seed=seed), pts, nrm


def test_activations_roundtrip():
    m, pts, nrm = _model()
    h = m.host_activated()
    np.testing.assert_allclose(h["means"], pts, atol=1e-6)
    np.testing.assert_allclose(h["scales"], 0.05, rtol=1e-5)
    np.testing.assert_allclose(h["opacities"], 0.1, rtol=1e-4)
    np.testing.assert_allclose(h["colors"], 0.5, atol=1e-6)
    n_unit = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    np.testing.assert_allclose(quat_to_matrix(h["quats"].astype(np.float64))[:, :, 2], n_unit, atol=1e-5)
    a = m.activated()
    np.testing.assert_allclose(np.asarray(a.opacities), 0.1, rtol=1e-4)


def test_nan_parameters_are_rejected():
    m, _, _ = _model(5)
    h = m.to_host()
    h["means"][0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        SurfelModel(h)


def test_adam_minimizes_quadratic():
    Float = backend.ad().Float
    target = np.linspace(-1, 1, 30).astype(np.float32)
    p = Float(np.zeros(30, np.float32))
    dr.enable_grad(p)
    opt = Adam({"x": p}, {"x": 0.05}, {"x": 1})
    for _ in range(400):
        x = opt.params["x"]
        loss = dr.sum(dr.square(x - Float(target)))
        dr.backward(loss)
        opt.step()
    np.testing.assert_allclose(np.asarray(opt.params["x"]), target, atol=2e-3)


def test_densify_clones_splits_prunes_and_keeps_moments():
    m, _, _ = _model(6)
    h = m.to_host()
    h["log_scales"][:3] = np.log(0.001)  # small -> clone
    h["log_scales"][3:] = np.log(0.5)  # big -> split
    h["opacity_logit"][5] = -10  # transparent -> pruned
    m = SurfelModel(h)
    opt = Adam(m.params, {k: 0.01 for k in GROUPS}, GROUPS)
    # fake moments: element i has moment i
    opt.m["means"] = backend.ad().Float(np.repeat(np.arange(6, dtype=np.float32), 3))
    d = Densifier(DensifyConfig(grad_threshold=1.0, percent_dense=0.01), extent=10.0, n=6)
    d.observe(np.array([2.0, 0, 2.0, 2.0, 0, 0]), np.ones(6))
    info = d.densify_and_prune(m, opt, prune_big=False)
    # 6 + 2 clones + 2 children of surfel 3 - parent 3 - transparent 5 = 8
    assert info["cloned"] == 2 and info["split"] == 1 and info["n"] == 8
    mom = np.asarray(opt.m["means"]).reshape(-1, 3)[:, 0]
    assert sorted(mom.tolist()) == sorted([0, 1, 2, 4, 0, 2, 3, 3])
    h2 = m.to_host()
    assert np.allclose(np.exp(h2["log_scales"][-2:]), 0.5 / 1.6)
    assert m.n == 8 and d.state.count.shape == (8,)


def test_opacity_reset_scales_opacity():
    m, _, _ = _model(10)
    opt = Adam(m.params, {k: 0.01 for k in GROUPS}, GROUPS)
    d = Densifier(DensifyConfig(), extent=1.0, n=10)
    d.reset_opacity(m, opt)
    np.testing.assert_allclose(m.host_activated()["opacities"], 0.012, rtol=1e-3)
