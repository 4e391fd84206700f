"""Surfel model activations, Adam against a closed-form quadratic and torch, densification bookkeeping, and
who owns the parameters (the model and the environment; the optimizer only its state)."""

import drjit as dr
import numpy as np
import pytest

from polgs import backend
from polgs.densify import DensifyConfig, Densifier
from polgs.rotation import quat_to_matrix
from polgs.model import GROUPS, SurfelModel
from polgs.optim import Adam, update_params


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
    params = {"x": p}
    for _ in range(400):
        loss = dr.sum(dr.square(params["x"] - Float(target)))
        dr.backward(loss)
        params = opt.step(params)
    np.testing.assert_allclose(np.asarray(params["x"]), target, atol=2e-3)


def test_densify_clones_splits_prunes_and_keeps_moments():
    m, _, _ = _model(6)
    h = m.to_host()
    h["log_scales"][:3] = np.log(0.001)  # small -> clone
    h["log_scales"][3:] = np.log(0.5)  # big -> split
    h["opacity_logit"][5] = -10  # transparent -> pruned
    m = SurfelModel(h)
    opt = Adam(m.params, {k: 0.01 for k in GROUPS}, GROUPS)
    # fake moments: element i has moment i
    opt.load_state_dict({**opt.state_dict(), "m.means": np.repeat(np.arange(6, dtype=np.float32), 3)}, m.params)
    d = Densifier(DensifyConfig(grad_threshold=1.0, percent_dense=0.01), extent=10.0, n=6)
    d.observe(np.array([2.0, 0, 2.0, 2.0, 0, 0]), np.ones(6))
    info = d.densify_and_prune(m, opt, prune_big=False)
    # 6 + 2 clones + 2 children of surfel 3 - parent 3 - transparent 5 = 8
    assert info["cloned"] == 2 and info["split"] == 1 and info["n"] == 8
    mom = opt.moments("means")[0][:, 0]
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


# ------------------------------------------------------------------ Adam against torch.optim.Adam
def _feed(params, grads):
    """Give every array of `params` exactly the gradient `grads[name]` (loss = sum(p * g))."""
    Float = backend.ad().Float
    loss = 0
    for k, p in params.items():
        loss = loss + dr.sum(p * Float(grads[k].reshape(-1).astype(np.float32)))
    dr.backward(loss)


def _torch_remap(topt, tparams, name, index, new_value):
    """The reference of Adam.remap: swap torch's parameter and gather its Adam state rows (as 3DGS does)."""
    import torch

    old = tparams[name]
    st = topt.state.pop(old)
    new = torch.nn.Parameter(torch.tensor(new_value, dtype=torch.float64))
    ok = torch.tensor(index >= 0)
    src = torch.tensor(np.maximum(index, 0))
    for key in ("exp_avg", "exp_avg_sq"):
        st[key] = torch.where(ok[:, None], st[key][src], 0.0)
    for g in topt.param_groups:
        g["params"] = [new if q is old else q for q in g["params"]]
    topt.state[new] = st
    tparams[name] = new


def test_adam_matches_torch_through_lr_changes_remap_and_moment_reset():
    """The update equals torch.optim.Adam (float64, eps=1e-15) step by step to 1e-6 relative: a group
    whose learning rate changes every step (the position lr), a remap that clones, drops and adds a
    fresh element, and a reset of the moments of some elements.

    Dr.Jit's moment EMAs are float32 lerps with the betas rounded to float32 (1 - 0.999f = 0.000999987);
    polgs.optim.Adam uses those betas throughout, so the reference runs with them too."""
    import torch

    rng = np.random.default_rng(7)
    rows = {"a": 3, "b": 1}
    host = {"a": rng.normal(size=(6, 3)), "b": rng.normal(size=(5, 1))}
    lrs = {"a": 0.01, "b": 0.05}
    Float = backend.ad().Float
    params = {k: Float(v.reshape(-1).astype(np.float32)) for k, v in host.items()}
    for p in params.values():
        dr.enable_grad(p)
    opt = Adam(params, lrs, rows)
    tp = {k: torch.nn.Parameter(torch.tensor(v.astype(np.float32).astype(np.float64))) for k, v in host.items()}
    topt = torch.optim.Adam([{"params": [tp["a"]], "lr": lrs["a"]}, {"params": [tp["b"]], "lr": lrs["b"]}],
                            betas=tuple(float(np.float32(b)) for b in (0.9, 0.999)), eps=1e-15)

    def step(s):
        grads = {k: rng.normal(size=tuple(tp[k].shape)).astype(np.float32) for k in tp}
        grads["a"][0] = 0.0  # an element without gradient this step
        lr_a = 0.01 * 0.8 ** s  # changes every step
        opt.lrs["a"] = lr_a
        topt.param_groups[0]["lr"] = lr_a
        _feed(params, grads)
        params.update(opt.step(params))
        for k in tp:
            tp[k].grad = torch.tensor(grads[k].astype(np.float64))
        topt.step()
        for k in tp:
            got = np.asarray(params[k]).reshape(tp[k].shape)
            want = tp[k].detach().numpy()
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7, err_msg=f"{k} after step {s}")
            m, v = opt.moments(k)
            st = topt.state[tp[k]]
            np.testing.assert_allclose(m, st["exp_avg"].numpy(), rtol=1e-6, atol=1e-9, err_msg=f"m.{k}")
            np.testing.assert_allclose(v, st["exp_avg_sq"].numpy(), rtol=1e-6, atol=1e-12, err_msg=f"v.{k}")

    for s in range(4):
        step(s)
    # clone element 2, drop 1 and 4, add a fresh one (zero moments)
    index = np.array([0, 2, 2, 3, -1, 5])
    cur = np.asarray(params["a"]).reshape(-1, 3)
    new = np.where((index >= 0)[:, None], cur[np.maximum(index, 0)], rng.normal(size=(6, 3))).astype(np.float32)
    opt.remap(index, ["a"])
    params["a"] = backend.device(new)
    dr.enable_grad(params["a"])
    _torch_remap(topt, tp, "a", index, new.astype(np.float64))
    assert opt.state_dict()["t.a"] == 4  # the step count goes on
    for s in range(4, 7):
        step(s)
    mask = np.array([True, False, True, False, False])
    opt.reset_moments("b", mask)
    for key in ("exp_avg", "exp_avg_sq"):
        topt.state[tp["b"]][key][torch.tensor(mask)] = 0.0
    assert np.all(opt.moments("b")[0][mask] == 0) and np.all(opt.moments("b")[0][~mask] != 0)
    for s in range(7, 10):
        step(s)


def test_adam_lr_change_does_not_recompile():
    """A learning rate that changes every step reuses the compiled update kernel (Dr.Jit passes it
    opaquely): after two warm-up steps every kernel launch of a step is a cache hit."""
    Float = backend.ad().Float
    p = Float(np.linspace(-1, 1, 64).astype(np.float32))
    dr.enable_grad(p)
    params = {"x": p}
    opt = Adam(params, {"x": 0.1}, {"x": 1})

    def one(lr):
        opt.lrs["x"] = lr
        dr.backward(dr.sum(dr.square(params["x"] - 0.25)))
        params.update(opt.step(params))

    one(0.1)
    one(0.09)
    was = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history_clear()
        for s in range(5):
            one(0.08 * 0.9 ** s)
        hist = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, was)
    assert len(hist) >= 5 and all(k["cache_hit"] for k in hist), hist


def test_adam_state_dict_roundtrip_and_refuses_wrong_sizes():
    Float = backend.ad().Float
    x = Float(np.arange(6, dtype=np.float32))
    dr.enable_grad(x)
    params = {"x": x}
    mk = lambda: Adam(params, {"x": 0.1}, {"x": 2})  # noqa: E731
    a = mk()
    for _ in range(3):
        dr.backward(dr.sum(dr.square(params["x"])))
        params = a.step(params)
    a.lrs["x"] = 0.03
    b = mk()
    b.load_state_dict(a.state_dict(), params)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and int(sb["t.x"]) == 3 and float(sb["lr.x"]) == pytest.approx(0.03)
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)
    with pytest.raises(ValueError, match="m.x hold 4 values"):
        b.load_state_dict({**sa, "m.x": np.zeros(4, np.float32)}, params)
    with pytest.raises(ValueError, match="no moments or learning rate for x"):
        b.load_state_dict({}, params)
    with pytest.raises(ValueError, match="no moments or learning rate for x"):  # every part, the rate too
        b.load_state_dict({k: v for k, v in sa.items() if k != "lr.x"}, params)


def test_update_params_hands_values_to_their_owners_and_resizes_the_moments():
    """update_params: each owner takes its groups; with an index the moments follow (clone element 1, drop 0,
    one fresh); a group nobody owns, an index of the wrong length, or a step on arrays of another size than
    the moments are refused."""
    from polgs.envmap import EnvironmentCubemap

    m, _, _ = _model(3)
    env = EnvironmentCubemap(2)
    opt = Adam({**m.params, **env.params}, dict.fromkeys([*GROUPS, "envmap"], 0.01), {**GROUPS, "envmap": 3})
    opt.load_state_dict({**opt.state_dict(), "m.means": np.repeat(np.arange(1, 4, dtype=np.float32), 3)},
                        {**m.params, **env.params})
    texels = env.texels
    h = m.to_host()
    index = np.array([1, 1, 2, -1])
    new = {k: np.concatenate([v[[1, 1, 2]], v[:1]]) for k, v in h.items()}
    update_params([m, env], new, opt, index)
    assert m.n == 4 and env.texels is texels  # the environment keeps its texels
    np.testing.assert_array_equal(m.to_host()["means"], new["means"])
    np.testing.assert_array_equal(opt.moments("means")[0][:, 0], [2, 2, 3, 0])
    step = opt.step({**m.params, **env.params})  # sizes agree again (no gradients: a zero step)
    update_params([m, env], step)
    assert m.params["means"] is step["means"] and env.texels is step["envmap"]
    with pytest.raises(KeyError, match="no owner holds nope"):
        update_params([m, env], {"nope": np.zeros(3)})
    with pytest.raises(ValueError, match="the index 2"):
        update_params([m], {"means": np.zeros((4, 3), np.float32)}, opt, np.array([0, 1]))
    assert m.params["means"] is step["means"]  # refused before anything changed
    with pytest.raises(ValueError, match="a resize goes through update_params"):
        opt.step({**m.params, "means": backend.device(np.zeros((5, 3))), **env.params})
