"""Coarse-to-fine training images (polgs/coarse.py, docs/method.md "Coarse to fine"): the binning of images
and cameras, the schedule, the trainer's levels and density budget, a resume across a level change, and
a CLI fit with the option that completes and evaluates."""

import json

import numpy as np
import pytest

from cli_runner import run_main
from polgs.camera import Camera, bin_image, intrinsics_from_fov, look_at
from polgs.coarse import bin_view, level_factor, levels, work_fraction
from polgs.config import FitConfig, replace
from polgs.fit import Trainer
from polgs.views import TrainView


def test_binning_keeps_the_flux_and_commutes_with_the_stokes_parameters():
    rng = np.random.default_rng(0)
    s0 = rng.uniform(0.2, 1.0, (10, 7, 3))
    s1, s2 = (rng.uniform(-0.3, 0.3, (10, 7, 3)) * s0 for _ in range(2))
    f = 2
    b0 = bin_image(s0, f)
    assert b0.shape == (5, 3, 3)  # the remainder column is dropped
    # the flux of the kept pixels is kept: each output pixel is the mean of its block
    np.testing.assert_allclose(b0.sum() * f * f, s0[:10, :6].sum(), rtol=1e-12)
    np.testing.assert_allclose(b0[1, 2], s0[2:4, 4:6].mean((0, 1)), rtol=1e-12)
    # what a polarizer at angle a would show, binned, is the polarizer on the binned Stokes
    for a in np.radians([0.0, 30.0, 45.0, 90.0, 135.0]):
        through = lambda t0, t1, t2: 0.5 * (t0 + t1 * np.cos(2 * a) + t2 * np.sin(2 * a))  # noqa: E731
        np.testing.assert_allclose(bin_image(through(s0, s1, s2), f), through(b0, bin_image(s1, f), bin_image(s2, f)),
                                   rtol=1e-12, atol=1e-14)
    assert bin_image(np.ones((4, 6), bool), 2, 3).shape == (2, 2)  # fy x fx
    with pytest.raises(ValueError, match="cannot be binned"):
        bin_image(s0, 11)


def test_bin_view_is_a_black_background_render_at_the_coarse_size():
    """Object Stokes constant inside a disc, background random: the binned s0 is the covered fraction times
    the object's, the DoP and AoP are the object's wherever the binned mask is set."""
    H = W = 16
    yy, xx = np.mgrid[:H, :W]
    mask = (yy - 7.3) ** 2 + (xx - 8.1) ** 2 < 30.0
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 1, (3, H, W, 3)).astype(np.float32)  # the background: anything
    s[0][mask], s[1][mask], s[2][mask] = 0.5, 0.1, -0.05
    cam = Camera(intrinsics_from_fov(W, H, 40.0), look_at((0, -3, 0.5), (0, 0, 0)), W, H)
    b = bin_view(TrainView("v", cam, s, mask), 4)
    frac = bin_image(mask, 4)
    assert b.s.shape == (3, 4, 4, 3) and b.s.dtype == np.float32 and b.camera.width == 4
    np.testing.assert_array_equal(b.mask, frac > 0)
    np.testing.assert_allclose(b.s[0][..., 0], 0.5 * frac, atol=1e-6)
    on = b.mask
    np.testing.assert_allclose(np.hypot(b.s[1], b.s[2])[on] / b.s[0][on], np.hypot(0.1, 0.05) / 0.5, rtol=1e-5)
    np.testing.assert_allclose(b.s[1][on] / b.s[0][on], 0.2, rtol=1e-5)
    assert not b.s[:, ~b.mask].any()  # no background radiance
    assert bin_view(b, 1) is b


@pytest.mark.parametrize("f", [2, 3, 4])
def test_binned_camera_projects_to_the_scaled_pixel_and_keeps_the_block_rays(f):
    W, H = 24, 18
    K = intrinsics_from_fov(W, H, 50.0)
    K[0, 2] += 1.7  # off-centre principal point, non-square pixels
    K[1, 1] *= 1.1
    cam = Camera(K, look_at((0.3, -2.5, 0.7), (0, 0, 0)), W, H)
    b = cam.binned(f)
    assert (b.width, b.height) == (W // f, H // f)
    pts = np.random.default_rng(2).uniform(-0.5, 0.5, (50, 3))
    uv, z = cam.project(pts)
    uvb, zb = b.project(pts)
    # continuous coordinates (index + 0.5) scale by 1/f
    np.testing.assert_allclose(uvb + 0.5, (uv + 0.5) / f, atol=1e-9)
    np.testing.assert_allclose(zb, z)
    # the ray through a binned pixel's centre is the ray through its block's centre
    _, d = b.pixel_rays()
    u, v = 1, 2
    c = np.array([f * u + (f - 1) / 2, f * v + (f - 1) / 2, 1.0])
    want = cam.w2c[:3, :3].T @ np.linalg.solve(cam.K, c)
    np.testing.assert_allclose(d[v, u], want / np.linalg.norm(want), atol=1e-12)
    from polgs.interop.raw import output_camera

    np.testing.assert_array_equal(output_camera(cam, "bin", "mono").K, cam.binned(2).K)  # one convention
    assert cam.binned(1) is cam


def test_schedule_levels_and_work():
    sched = (300, 900)
    assert [level_factor(sched, it) for it in (0, 299, 300, 899, 900, 2999)] == [4, 4, 2, 2, 1, 1]
    assert levels(sched, 3000) == [(0, 300, 4), (300, 900, 2), (900, 3000, 1)]
    assert levels((), 10) == [(0, 10, 1)]
    assert levels(sched, 900) == [(0, 300, 4), (300, 900, 2)]  # the config check forbids this one
    assert work_fraction(sched, 3000, 128, 128) == pytest.approx((300 / 16 + 600 / 4 + 2100) / 3000)
    assert work_fraction((), 3000, 128, 128) == 1.0


def test_config_checks_the_schedule_naming_the_flag():
    from polgs.cli import _parse
    from polgs.commandline import UsageError
    from polgs.config import FitConfig

    fit = lambda *a: _parse("fit", ["ds", "-o", "run", *a]).config  # noqa: E731
    assert fit("--coarse-to-fine", "300", "900", "--preset", "fast").objective.coarse_to_fine == (300, 900)
    assert fit().objective.coarse_to_fine == ()
    for flags, needle in ((("--coarse-to-fine", "900", "300"), "increasing"),
                          (("--coarse-to-fine", "0"), "increasing"),
                          (("--coarse-to-fine", "1", "2", "3", "4", "5"), "at most 4"),
                          (("--coarse-to-fine", "9000"), "full resolution by --iterations")):
        with pytest.raises(UsageError, match=r"--coarse-to-fine \(objective.coarse_to_fine\).*" + needle):
            fit(*flags)
    cfg = fit("--coarse-to-fine", "3", "9")
    assert FitConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg  # a JSON list back to the tuple


def test_trainer_levels_switch_at_the_schedule_with_a_growing_budget(sphere, tmp_path, restore_threads):
    import drjit as dr

    from fit_settings import settings
    from polgs.densify import surfel_budget

    cfg, run = settings(iterations=8, n_init=500, hull_grid=32, warmup=0, env_resolution=8, threads=1,
                        coarse_to_fine=(2, 5), render_crop=False)  # whole images (the crops: test_objective.py)
    tr = Trainer(sphere, tmp_path / "run", cfg, run, progress=False)
    W = tr.views[0].camera.width
    budgets = []
    for it, f in ((0, 4), (1, 4), (2, 2), (4, 2), (5, 1), (7, 1)):
        dev, aop = tr.train_views(it)
        assert tr.levels.factor == f and tr.densifier.level == f, it
        assert all(d.camera.width == W // f and d.s0.shape[:2] == (W // f, W // f) for d in dev)
        assert len(aop) == len(dev) and dr.width(aop[0].weight) == (W // f) ** 2
        assert tr.train_views(it)[0] is dev  # built once per level
        budgets.append(tr.densifier.budget)
        assert tr.densifier.budget == surfel_budget(cfg.densify, [v.mask for v in tr.levels.current_views])
    assert tr.train_views(7) == (tr.dev, tr.aop_targets)  # full resolution: the trainer's own views
    assert budgets[0] < budgets[2] < budgets[4]  # the budget grows with the resolution
    # the density statistics of a coarse level are read in full-resolution pixels
    tr.train_views(0)
    tr.densifier.state.grad_accum[:] = 0
    tr.densifier.state.max_radius[:] = 0
    tr.densifier.observe(np.full(tr.model.n, 8.0), np.full(tr.model.n, 3.0))
    assert tr.densifier.state.grad_accum[0] == 2.0 and tr.densifier.state.max_radius[0] == 12.0
    # densify.coarse_budget "full": every level keeps the full-size views' budget
    from dataclasses import replace

    full_cfg = replace(cfg, densify=replace(cfg.densify, coarse_budget="full"))
    full = Trainer(sphere, tmp_path / "full", full_cfg, run, progress=False)
    for it in (0, 2, 5):
        full.train_views(it)
        assert full.densifier.budget == budgets[4] and full.densifier.level == full.levels.factor, it


def test_resume_across_a_level_change_equals_the_uninterrupted_run(sphere, tmp_path, restore_threads):
    from test_resume_state import assert_same_state, cfg

    c = cfg(coarse_to_fine=(3, 6))
    a = Trainer(sphere, tmp_path / "a", *c, progress=False).run()
    Trainer(sphere, tmp_path / "b", *c, progress=False).run(until=4)
    b = Trainer(sphere, tmp_path / "b", *cfg(coarse_to_fine=(3, 6), resume=True), progress=False).run()
    assert_same_state(a.state_dict(), b.state_dict(), "resumed at iteration 4 (level 2 of 4, 2, 1)")


def test_cli_fit_with_coarse_to_fine_completes_and_evaluates(sphere_dir, tmp_path):
    from polgs.cli import main

    run = tmp_path / "run"
    base = ["fit", str(sphere_dir), "-o", str(run), "--n-init", "500", "--hull-grid", "32", "--warmup", "1",
            "--env-resolution", "8", "--mesh-resolution", "64", "--quiet", "--log-every", "1"]
    r = run_main(main, base + ["--iterations", "6", "--coarse-to-fine", "2", "4"], "polgs")
    assert r.returncode == 0, r.stderr
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [rec["binning"] for rec in log] == [4, 4, 2, 2, 1, 1]  # the step each line logs: iteration - 1
    assert json.loads((run / "config.json").read_text())["objective"]["coarse_to_fine"] == [2, 4]
    from polgs.dataset import load_dataset
    from polgs.exr import read_exr

    full = load_dataset(sphere_dir).views[0].camera
    render = read_exr(run / "renders" / "000.exr")  # the outputs are rendered at the dataset's size
    assert all(c.shape[:2] == (full.height, full.width) for c in render.values())
    r = run_main(main, ["eval", str(run), "--gt", str(sphere_dir), "--points", "5000"], "polgs")
    assert r.returncode == 0, r.stderr
    m = json.loads((run / "metrics.json").read_text())
    assert 0 <= m["normal_mae_deg"] <= 90 and m["chamfer"] > 0 and len(m["per_view"]) == 4
    # three levels bin the 32² views to 4²: refused before training, one line naming the option
    r = run_main(main, base + ["--force", "--iterations", "6", "--coarse-to-fine", "1", "2", "3"], "polgs")
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0, r.stderr
    assert "--coarse-to-fine" in r.stderr and "4x4" in r.stderr
    assert (run / "metrics.json").is_file()  # refused before --force emptied the old run



def test_coarse_antialiased_renders_only_the_coarse_levels_mass_preserving(sphere, tmp_path, render_calls):
    """model.coarse_antialiased: the steps on binned views render with the antialiased dilation, the
    full-size ones and the outputs after training without (plain --coarse-to-fine: never)."""
    for on in (True, False):
        render_calls.clear()
        c = replace(FitConfig(iterations=3), n_init=300, hull_grid=32, env_resolution=8, warmup=1,
                    coarse_to_fine=(1, 2), coarse_antialiased=on)
        tr = Trainer(sphere, tmp_path / f"aa{on}", c, progress=False)
        for it in range(3):  # binned 4x4, 2x2, then full size
            tr.step(it)
        steps = [k for k in render_calls if "depth2" in k]  # the steps' renders, not the band prior's (once a view)
        assert [k["antialiased"] for k in steps] == [on, on, False]
        tr.render_view(tr.dev[0])  # after training: full size, plain
        assert render_calls[-1]["antialiased"] is False
