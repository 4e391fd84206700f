"""The silhouette-band prior (objective.lambda_band, polgs/hullprior.py): the band against a brute-force
distance, the loss against numpy and finite differences, the hull's band normals against the analytic
sphere's, the prior's own dilation, and a fit with the term that logs it, renders each view's prior once and
resumes exactly."""

import json

import drjit as dr
import numpy as np
import pytest

from fit_settings import settings
from polgs.fit import Trainer
from polgs.hullprior import band_weight
from polgs.losses import band_normal_loss
from polgs.metrics import angular_error_deg


def brute_force_band(mask: np.ndarray, band_px: float) -> np.ndarray:
    """Mask pixels whose centre is within band_px of some background pixel centre, by trying them all."""
    bg = np.argwhere(~mask).astype(float)
    out = np.zeros(mask.shape, bool)
    for y, x in np.argwhere(mask):
        out[y, x] = np.sqrt(((bg - (y, x)) ** 2).sum(1)).min() <= band_px
    return out


@pytest.mark.parametrize("band_px", [1.0, 1.5, 2.5])
def test_the_band_is_every_mask_pixel_within_band_px_of_a_background_centre(band_px):
    yy, xx = np.mgrid[:40, :48]
    mask = ((yy - 18) ** 2 + (xx - 20) ** 2 < 12**2) | ((yy - 24) ** 2 / 4 + (xx - 33) ** 2 < 7**2)
    w = band_weight(mask, band_px)
    assert w.dtype == np.float32 and set(np.unique(w)) == {0.0, 1.0}
    assert np.array_equal(w > 0, brute_force_band(mask, band_px))
    if band_px == 1.5:  # the 8-connected edge ring: a pixel with a background pixel among its 8 neighbours
        pad = np.pad(~mask, 1)
        ring = mask & np.any([pad[1 + dy:41 + dy, 1 + dx:49 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], 0)
        assert np.array_equal(w > 0, ring)


def test_band_normal_loss_matches_numpy_and_its_gradient_finite_differences():
    m = dr.llvm.ad
    rng = np.random.default_rng(3)
    n = rng.normal(size=(64, 3)) * rng.uniform(0.2, 2.0, size=(64, 1))
    n[5] = 0.0  # an uncovered pixel: no cost, no gradient
    p = rng.normal(size=(64, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    w = (rng.uniform(size=64) > 0.4).astype(np.float64)
    w[5] = 1.0

    def ref(nn, length=None):  # length: the detached |n| (held at n's while differencing)
        ln = np.linalg.norm(nn, axis=1)
        cos = np.where(ln > 0, (nn * p).sum(1) / np.maximum(ln, 1e-300), 0.0)
        return float(np.mean(w * (ln if length is None else length) * (1 - cos)))

    arr = lambda a: m.Array3f(*(m.Float(a[:, k].astype(np.float32)) for k in range(3)))  # noqa: E731
    N = arr(n)
    dr.enable_grad(N)
    loss = band_normal_loss(N, arr(p), m.Float(w.astype(np.float32)))
    assert float(loss[0]) == pytest.approx(ref(n), rel=1e-5)
    dr.backward(loss)
    g = np.stack([np.asarray(dr.grad(N)[k]) for k in range(3)], 1)
    assert np.all(g[5] == 0) and np.all(g[w == 0] == 0)
    assert np.all(np.linalg.norm(g, axis=1) <= w / 64 * (1 + 1e-5))  # at most weight / pixels
    h = 1e-5
    for i, k in [(0, 0), (7, 1), (20, 2), (41, 0)]:
        e = np.zeros_like(n)
        e[i, k] = h
        length = np.linalg.norm(n, axis=1)
        fd = (ref(n + e, length) - ref(n - e, length)) / (2 * h)
        assert g[i, k] == pytest.approx(fd, rel=2e-3, abs=1e-7)


@pytest.fixture(scope="module")
def sphere8(tmp_path_factory):
    """The analytic sphere, 8 views of 48² (enough views for a hull close to the sphere)."""
    from analytic_scene import make_sphere_dataset
    from polgs.dataset import load_dataset

    root = tmp_path_factory.mktemp("sphere8") / "ds"
    make_sphere_dataset(root, n_views=8, size=48)
    return load_dataset(root)


def test_the_hull_prior_on_the_band_is_the_spheres_normal(sphere8, tmp_path):
    t = Trainer(sphere8, tmp_path / "run", *settings(iterations=0, n_init=4000, hull_grid=64, lambda_band=1.0,
                                                     threads=1), progress=False)
    errs, tilt_facing = [], []
    for i, dv in enumerate(t.dev):
        weight, prior = t.band_prior(dv)
        assert t.band_prior(dv)[1] is prior  # rendered once per view, then kept
        w = np.asarray(weight).reshape(48, 48)
        band = band_weight(t.views[i].mask, 1.5)
        assert np.all(w <= band) and w.sum() >= 0.95 * band.sum()  # where the hull covers its band
        pn = np.stack([np.asarray(prior[k]) for k in range(3)], 1).reshape(48, 48, 3)
        gt = sphere8.normal(i)
        sel = w > 0
        errs.append(angular_error_deg(pn, gt)[sel])
        _, d = dv.camera.pixel_rays()
        tilt_facing.append(angular_error_deg(-d, gt)[sel])  # a surface facing the camera: the blend's bias
    err = np.concatenate(errs)
    # the band's normals are ~60-90° from the view ray; the hull's band normals follow them
    assert np.mean(err) < 15.0 and np.mean(np.concatenate(tilt_facing)) > 60.0  # 12.3° and 75.5° here (prior at 0.3 px²)


def fit_cfg(**kw):
    base = dict(iterations=8, n_init=500, hull_grid=32, warmup=2, env_resolution=8, log_every=1,
                checkpoint_every=1000, mesh_resolution=64, threads=1, lambda_band=2.0)
    base.update(kw)
    return settings(**base)


def _unit(n):
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)


def test_the_sharp_prior_is_taken_where_it_covers_whole_and_agrees(sphere8, tmp_path):
    """objective.band_sharp_lowpass: every band pixel's prior is the sharp render's normal where that render
    covers it whole (alpha >= COVERED_ALPHA) and lies within AGREE_DEG of the band_lowpass render's, and the
    band_lowpass render's elsewhere; on the sphere the gated prior is no worse than either render alone."""
    from polgs.hullprior import AGREE_DEG, COVERED_ALPHA

    cfg = dict(iterations=0, n_init=4000, hull_grid=64, lambda_band=1.0, threads=1)
    t = Trainer(sphere8, tmp_path / "run", *settings(band_sharp_lowpass=0.01, **cfg), progress=False)
    errs = {"gated": [], "blurred": [], "sharp": []}
    taken = 0
    for i, dv in enumerate(t.dev):
        weight, prior = t.band_prior(dv)
        raster = dict(antialiased=False, dilation=t.cfg.model.raster_dilation)
        nb, _ = t._hull_prior._normals(dv.camera, {**raster, "lowpass": 0.3})
        ns, alpha = t._hull_prior._normals(dv.camera, {**raster, "lowpass": 0.01})
        ub, us = _unit(nb), _unit(ns)
        take = (alpha >= COVERED_ALPHA) & ((ub * us).sum(-1) >= np.cos(np.radians(AGREE_DEG)))
        sel = np.asarray(weight) > 0
        pn = np.stack([np.asarray(prior[k]) for k in range(3)], 1)
        np.testing.assert_allclose(pn[sel & take], us[sel & take], atol=1e-5)
        np.testing.assert_allclose(pn[sel & ~take], ub[sel & ~take], atol=1e-5)
        taken += (sel & take).sum()
        gt = sphere8.normal(i).reshape(-1, 3)
        for k, n in (("gated", pn), ("blurred", ub), ("sharp", us)):
            errs[k].append(angular_error_deg(n, gt)[sel])
    e = {k: float(np.mean(np.concatenate(v))) for k, v in errs.items()}
    n_band = sum(len(v) for v in errs["gated"])
    assert 0.5 * n_band < taken < n_band  # both renders are used
    assert e["gated"] <= min(e["blurred"], e["sharp"]) + 0.05, e  # 8.84° against 12.28° and 8.89°; 981 of 992 taken


def test_without_the_term_no_prior_is_rendered(sphere, tmp_path, render_calls):
    Trainer(sphere, tmp_path / "a", *fit_cfg(lambda_band=0.0, iterations=4), progress=False).run()
    assert len(render_calls) == 4 and all("depth2" in c for c in render_calls)  # the 4 training steps only
    log = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert all("l_band" not in rec for rec in log)


@pytest.mark.parametrize("band_lowpass, sharp, expected", [(0.3, None, [0.3]), (0.05, None, [0.05]),
                                                           (None, None, [0.01]), (0.3, 0.02, [0.3, 0.02])])
def test_the_prior_renders_with_its_own_dilation(sphere, tmp_path, render_calls, band_lowpass, sharp, expected):
    """objective.band_lowpass px² for the prior's renders (None: the fit's), then band_sharp_lowpass's (None:
    no second render); the fit's own for the steps."""
    Trainer(sphere, tmp_path / "a", *fit_cfg(iterations=2, raster_lowpass=0.01, band_lowpass=band_lowpass,
                                             band_sharp_lowpass=sharp), progress=False).run()
    prior = [c["lowpass"] for c in render_calls if "depth2" not in c]
    steps = [c["lowpass"] for c in render_calls if "depth2" in c]
    assert prior == expected * 2 and steps == [0.01] * 2  # 2 steps, each on a new view


def test_a_fit_with_the_band_term_logs_it_and_resumes_exactly(sphere, tmp_path, render_calls):
    a = Trainer(sphere, tmp_path / "a", *fit_cfg(), progress=False).run()
    log = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert all(rec["l_band"] > 0 for rec in log)
    prior_renders = [c for c in render_calls if c.get("lowpass") is not None and c.get("depth2") is None]
    assert len(prior_renders) == 2 * len(sphere.views)  # one prior per view (0.3 and 0.01 px²) over 8 steps of 4 views
    b = Trainer(sphere, tmp_path / "b", *fit_cfg(), progress=False).run(until=3)
    r = Trainer(sphere, tmp_path / "b", *fit_cfg(resume=True), progress=False).run()  # carves the hull again
    assert b.iterations_done == 3 and r.iterations_done == 8
    sa, sr = a.state_dict(), r.state_dict()
    for comp in ("model", "env", "opt"):
        for k, v in sa[comp].items():
            if isinstance(v, np.ndarray):
                assert np.array_equal(v, sr[comp][k]), f"{comp}.{k} differs after the resume"


def test_the_band_prior_bench_scores_the_three_ways(sphere8, tmp_path, capsys):
    """bench/band_prior.py: the three ways' errors on the sphere's band, printed and in its JSON; the gated
    prior better than the 0.3 px² render alone, which is the worst here (the fit's defaults: 20000 seeds; 14.9°
    at 0.3 px², 11.5° at 0.01, 12.2° gated)."""
    from bench_scripts import load

    bench = load("band_prior")
    assert bench.main([str(sphere8.root), "--json", str(tmp_path / "p.json")]) == 0
    r = json.loads((tmp_path / "p.json").read_text())[str(sphere8.root)]
    assert set(r) == set(bench.WAYS) and "gated" in capsys.readouterr().out
    assert all(0.95 <= w["covered"] <= 1.0 and 0 <= w["over_45"] < 0.05 for w in r.values())
    assert r["gated"]["mean_deg"] < r["0.3 px²"]["mean_deg"] - 1.0
    assert r["0.3 px²"]["mean_deg"] > r["0.01 px²"]["mean_deg"] + 2.0
