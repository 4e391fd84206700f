"""Occlusion-aware specular (polgs/occlusion.py, docs/method.md "Occlusion-aware specular"): the voxel
traversal against the slow fixed-step reference, the occluded fraction of a two-object scene against its
closed form, the voxelization of surfels, and the trainer: blocked mirror rays see the learned indirect
radiance through the same pBRDF, the indirect radiance learns only with --occlusion, and a resumed fit
traces the same grid as the uninterrupted one."""

from __future__ import annotations

import numpy as np
import pytest

from fit_settings import settings
from polgs import backend
from polgs.fit import Trainer
from polgs.occlusion import GridTracer, OccupancyGrid, march_reference


def _visible(grid, o, d):
    m = backend.ad()
    f = lambda a: m.Array3f(*np.asarray(a, np.float32).T)  # noqa: E731
    return np.asarray(GridTracer(grid).visible(f(o), f(d)))


def _hemisphere(n, rng):
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _plane_and_sphere(r, h, rng):
    """Points of the plane z = 0 over [-1, 1]² and of the sphere of radius r centred at (0, 0, h)."""
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 240), np.linspace(-1, 1, 240)), -1).reshape(-1, 2)
    u = rng.normal(size=(80000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.c_[g, np.zeros(len(g))], np.array([0, 0, h]) + r * u


def _cap(r, h):
    """Fraction of the hemisphere's directions (uniform in solid angle) from the origin that meet a sphere of
    radius r centred at height h above it: its cap's solid angle 2π(1 - cos α), sin α = r / h, over 2π."""
    return 1 - np.sqrt(1 - (r / h) ** 2)


def _visible_n(grid, o, d, n):
    m = backend.ad()
    f = lambda a: m.Array3f(*np.asarray(a, np.float32).T)  # noqa: E731
    return np.asarray(GridTracer(grid).visible(f(o), f(d), True, f(n)))


def test_traversal_matches_the_fixed_step_reference(restore_threads):
    rng = np.random.default_rng(1)
    occ = (rng.random((24, 24, 24)) < 0.04).astype(np.float32)  # scattered opaque blockers
    grid = OccupancyGrid(occ, np.array([-1.0, -1.0, -1.0]), 2.0 / 24)
    o = rng.uniform(-1.3, 1.3, size=(3000, 3))  # inside and outside the grid
    d = rng.normal(size=(3000, 3))
    fast, ref = _visible(grid, o, d), march_reference(grid, o, d, substeps=256)
    assert 0.2 < fast.mean() < 0.8  # both outcomes are frequent
    # the reference samples every 1/256 voxel and can miss a corner that a ray only clips by less (at
    # 1/16 voxel it disagrees on 0.7 % of these rays, at 1/64 on 0.03 %); nothing else differs
    assert (fast == ref).mean() >= 0.999
    # translucent voxels: the transmittance is the product over the voxels passed, and the shell and
    # tangent-plane rules apply as the reference applies them
    soft = OccupancyGrid(np.where(rng.random((24, 24, 24)) < 0.15, rng.uniform(0.1, 0.9, (24, 24, 24)), 0.0)
                         .astype(np.float32), grid.lo, grid.voxel)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = np.where((np.sum(d * n, 1) < 0)[:, None], -d, d)  # rays leave their surface
    fast, ref = _visible_n(soft, o[:600], d[:600], n[:600]), march_reference(soft, o[:600], d[:600], n[:600],
                                                                             substeps=256)
    assert 0.05 < np.mean((fast > 0.01) & (fast < 0.99))  # partial transmittance is common
    close = np.abs(fast - ref) < 1e-4
    assert close.mean() >= 0.99, np.abs(fast - ref).max()
    # and the colours seen along the way: composited front to back with the same weights
    soft.color = rng.uniform(0, 1, (24, 24, 24, 3)).astype(np.float32)
    m = backend.ad()
    f = lambda a: m.Array3f(*np.asarray(a[:600], np.float32).T)  # noqa: E731
    T, C = GridTracer(soft).trace(f(o), f(d), True, f(n))
    T, C = np.asarray(T), np.asarray(C).T
    T_ref, C_ref = march_reference(soft, o[:600], d[:600], n[:600], substeps=256, colors=True)
    ok = np.abs(T - T_ref) < 1e-4
    assert ok.mean() >= 0.99 and np.abs(C - C_ref)[ok].max() < 1e-4
    assert C[ok].max() > 0.1 and np.all(C.sum(1) <= 3 * (1 - T) + 1e-5)  # the weights and T sum to 1
    assert (fast[ref == 0] == 0).all()  # every block the reference sees, the traversal sees too


def test_two_objects_occluded_fraction_against_the_closed_form(restore_threads):
    """Rays from the plane point under a sphere: the blocked fraction is the sphere's cap (closed form),
    up to the voxelization: a surface point's voxel reaches √3 voxels beyond it and the dilation one more
    voxel's diagonal, so the voxelized sphere lies inside radius r + 2√3 voxels; finer voxels, closer;
    the plane the rays start on blocks none of them, grazing ones included."""
    rng = np.random.default_rng(0)
    r, h = 0.3, 0.6
    plane, sphere = _plane_and_sphere(r, h, rng)
    d = _hemisphere(20000, rng)
    o = np.zeros((len(d), 3))
    errors = []
    for res in (64, 128):
        pts = np.r_[plane, sphere]
        only_plane = OccupancyGrid.from_points(pts, np.r_[np.ones(len(plane)), np.zeros(len(sphere))], res)
        assert _visible(only_plane, o, d).min() == 1.0
        grid = OccupancyGrid.from_points(pts, np.ones(len(pts)), res)
        frac = 1 - _visible(grid, o, d).mean()
        assert _cap(r, h) - 0.01 <= frac <= _cap(r + 2 * np.sqrt(3) * grid.voxel, h), (res, frac, _cap(r, h))
        errors.append(frac - _cap(r, h))
    assert errors[1] < errors[0] * 0.7  # finer voxels, closer to the closed form


def test_surfels_occupy_their_discs_and_translucent_ones_only_in_stacks():
    n = np.array([[1.0, 0, 0, 0]])  # identity rotation: the disc spans x and y
    big = {"means": np.zeros((1, 3)), "quats": n, "scales": np.array([[0.5, 0.5]]), "opacities": np.array([0.9])}
    anchor = {k: np.r_[v, v] for k, v in big.items()}
    anchor["means"] = np.array([[0, 0, 0], [1.0, 1.0, 1.0]])  # fixes the grid's extent
    anchor["opacities"] = np.array([0.9, 0.0])
    g = OccupancyGrid.from_surfels(anchor, 24)
    centre = lambda p: tuple(np.floor((np.asarray(p) - g.lo) / g.voxel).astype(int))  # noqa: E731
    for p in ([0, 0, 0], [0.5, 0, 0], [-0.5, 0, 0], [0, 0.5, 0], [0, -0.5, 0]):
        assert g.alpha[centre(p)] == pytest.approx(0.9, abs=1e-6), p  # the centre and the rim points of the disc
    assert g.alpha[centre([0, 0, 0.4])] == 0  # off the disc's plane
    assert np.isclose(g.alpha, 0.9, atol=1e-6).sum() == 5  # each voxel once per surfel, not once per sample
    faint = dict(anchor, opacities=np.array([0.2, 0.0]))
    assert g.occupied.sum() == 5 and not OccupancyGrid.from_surfels(faint, 24).occupied.any()
    stack = {k: np.concatenate([v[:1]] * 3 + [v[1:]]) for k, v in faint.items()}  # three surfels of 0.2 in one place
    a = OccupancyGrid.from_surfels(stack, 24).alpha[centre([0, 0, 0])]
    assert a == pytest.approx(1 - 0.8 ** 3, abs=1e-6)  # they composite
    st = g.state_dict()
    back = OccupancyGrid.from_state(st)
    assert np.array_equal(back.alpha, g.alpha) and back.voxel == g.voxel and np.array_equal(back.lo, g.lo)


class _Blocked(GridTracer):
    """A tracer that blocks every ray and sees `seen` there (the blending is what is tested, not the grid)."""

    def __init__(self, seen=0.0):
        super().__init__(OccupancyGrid(np.zeros((8, 8, 8), np.float32), np.zeros(3), 1.0))
        self.seen = seen

    def trace(self, origin, direction, active=True, normal=None, clearance=2.0, colors=True):
        import drjit as dr

        m = backend.ad()
        n = dr.width(origin[0])
        return dr.zeros(m.Float, n), m.Array3f(*(dr.full(m.Float, self.seen, n) for _ in range(3)))


def _cfg(**kw):
    base = dict(iterations=6, n_init=500, hull_grid=32, warmup=2, env_resolution=8, log_every=1,
                checkpoint_every=1000, mesh="none", threads=1, occlusion=True, occlusion_every=2,
                occlusion_grid=24)
    base.update(kw)
    return settings(**base)


def test_blocked_rays_see_the_indirect_radiance_through_the_same_pbrdf(sphere, tmp_path, restore_threads):
    tr = Trainer(sphere, tmp_path / "run", *_cfg(), progress=False)
    k = -0.7  # one raw radiance for the whole cube map and every surfel's indirect radiance
    tr.env.load_state_dict({**tr.env.state_dict(), "texels": np.full_like(tr.env.state_dict()["texels"], k)})
    h = tr.model.to_host()
    h["indirect_raw"][:] = k
    tr.model.load_host(h)
    dv = tr.dev[0]
    tr._final_tracer = None
    open_sky = tr.render_view(dv, None)  # the sphere is convex: its grid blocks nothing...
    tr._final_tracer = _Blocked()
    blocked = tr.render_view(dv, None)  # ...here every mirror ray sees the indirect radiance instead
    cov = np.asarray(open_sky.raster.alpha.array) > 0.5
    assert cov.sum() > 50 and np.asarray(open_sky.specular.array).reshape(-1, 3)[cov].max() > 1e-3
    for name in ("s0", "s1", "s2", "specular"):
        a = np.asarray(getattr(open_sky, name).array).reshape(-1, 3)[cov]
        b = np.asarray(getattr(blocked, name).array).reshape(-1, 3)[cov]
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6, err_msg=name)
    h["indirect_raw"][:] = k + 1.0  # and it is that radiance: a brighter one, a brighter specular lobe
    tr.model.load_host(h)
    brighter = np.asarray(tr.render_view(dv, None).specular.array).reshape(-1, 3)[cov]
    np.testing.assert_allclose(brighter, np.asarray(blocked.specular.array).reshape(-1, 3)[cov] * np.e,
                               rtol=1e-3, atol=1e-6)


def test_hit_colours_enter_the_same_pbrdf_without_feature_channels(sphere, tmp_path, restore_threads):
    """model.occlusion_indirect "hit": a blocked ray sees the colour the grid composites where it meets the
    surfels, as incident radiance in the same pBRDF, and the rasterizer carries no indirect channels."""
    tr = Trainer(sphere, tmp_path / "run", *_cfg(occlusion_indirect="hit"), progress=False)
    act, out = tr.rasterize_view(tr.dev[0])
    assert out.features.shape[-1] == 4  # colour + roughness, no indirect radiance
    c = 0.37
    tr.env.load_state_dict({**tr.env.state_dict(), "texels": np.full_like(tr.env.state_dict()["texels"], np.log(c))})
    tr._final_tracer = GridTracer(OccupancyGrid(np.zeros((8, 8, 8), np.float32), np.zeros(3), 1.0))  # nothing
    open_sky = tr.render_view(tr.dev[0], None)
    tr._final_tracer = _Blocked(c)
    hit = tr.render_view(tr.dev[0], None)
    cov = np.asarray(open_sky.raster.alpha.array) > 0.5
    assert np.asarray(open_sky.specular.array).reshape(-1, 3)[cov].max() > 1e-3
    for name in ("s0", "s1", "s2", "specular"):
        np.testing.assert_allclose(np.asarray(getattr(hit, name).array).reshape(-1, 3)[cov],
                                   np.asarray(getattr(open_sky, name).array).reshape(-1, 3)[cov], rtol=1e-4,
                                   atol=1e-6, err_msg=name)


def test_the_indirect_radiance_learns_only_where_rays_are_blocked(sphere, tmp_path, restore_threads):
    off = Trainer(sphere, tmp_path / "off", *_cfg(occlusion=False), progress=False)
    start = off.model.to_host()["indirect_raw"].copy()
    off.run()
    assert np.array_equal(off.model.to_host()["indirect_raw"], start)  # no gradient reached it
    on = Trainer(sphere, tmp_path / "on", *_cfg(), progress=False)
    on.run(until=2)
    on.tracer, on.tracer_it = _Blocked(), 2  # every ray blocked from here on (rebuilt at 4: blocked until then)
    on.run(until=3)
    assert np.abs(on.model.to_host()["indirect_raw"] - start[0, 0]).max() > 1e-4


def test_a_resumed_fit_traces_the_same_grid(sphere, tmp_path, restore_threads):
    a = Trainer(sphere, tmp_path / "a", *_cfg(), progress=False).run()
    b = Trainer(sphere, tmp_path / "b", *_cfg(), progress=False).run(until=3)
    assert b.tracer is not None and "occlusion" in b.state_dict()
    r = Trainer(sphere, tmp_path / "b", *_cfg(resume=True), progress=False)
    assert r.tracer_it == 2 and np.array_equal(r.tracer.grid.alpha, b.tracer.grid.alpha)
    r.run()
    sa, sr = a.state_dict(), r.state_dict()
    for comp in ("model", "occlusion"):
        for key, v in sa[comp].items():
            assert np.array_equal(np.asarray(v), np.asarray(sr[comp][key])), f"{comp}.{key}"


def test_no_grid_and_no_channels_without_a_specular_lobe(sphere, tmp_path, restore_threads):
    """--lobe diffuse (the hull baseline) has no mirror rays: --occlusion, on by default, builds no grid there
    and renders no indirect channels, and the fit is the one with --no-occlusion."""
    from polgs.fit import surfel_features

    d = Trainer(sphere, tmp_path / "d", *_cfg(lobe="diffuse"), progress=False)
    assert d.cfg.model.occlusion and d.occlusion_tracer(None) is None and d.occlusion_tracer(3) is None
    act = d.model.activated()
    assert surfel_features(act, True, None).shape[1] == d.rasterize_view(d.dev[0], 3)[1].features.shape[2]
    d.run()
    n = Trainer(sphere, tmp_path / "n", *_cfg(lobe="diffuse", occlusion=False), progress=False).run()
    assert d.tracer is None and "occlusion" not in d.state_dict()
    assert np.array_equal(d.model.to_host()["means"], n.model.to_host()["means"])


@pytest.mark.parametrize("bad", [{"occlusion_grid": 4}, {"occlusion_every": 0}, {"lr_indirect": -1.0}])
def test_bad_occlusion_settings_are_refused(bad):
    from polgs.config import validate

    with pytest.raises(ValueError, match=next(iter(bad))):
        validate(settings(**bad)[0])


def test_the_grid_against_an_exact_ray_cast_on_ground_truth(sphere_dir, restore_threads):
    """bench/occlusion.py on the analytic sphere: Mitsuba's exact cast finds no mirror ray blocked (convex),
    and the grid of the GT mesh agrees on nearly every ray (docs/method.md quotes it on the built-in scenes)."""
    pytest.importorskip("mitsuba")
    from bench_scripts import load

    r = load("occlusion").measure(sphere_dir, grid=32, pixels=200, every=1)
    assert r["rays"] > 300 and r["exact_blocked"] == 0.0
    assert r["agreement"] >= 0.99 and r["grid_blocked"] <= 0.01


def test_the_blocked_share_of_a_fit(sphere_dir, tmp_path, restore_threads):
    """bench/occlusion.py --run: the trainer's own tracing of a fit's final surfels, a fraction, the same on
    a second call; a grid too coarse to hold a surface (every voxel a shell) blocks (almost) nothing. (A 3-iteration
    fit of a 4-view hull is not a sphere: its lumpy surfels block some of their own rays.)"""
    from bench_scripts import load
    from polgs.dataset import load_dataset

    Trainer(load_dataset(sphere_dir), tmp_path / "run", *_cfg(iterations=3), progress=False).run()
    bench = load("occlusion")
    share = bench.run_blocked_share(sphere_dir, tmp_path / "run", every=1, grid=24)
    assert 0.0 < share < 1.0 and share == bench.run_blocked_share(sphere_dir, tmp_path / "run", every=1, grid=24)
    assert bench.run_blocked_share(sphere_dir, tmp_path / "run", every=1, grid=6) < min(1e-3, share)
