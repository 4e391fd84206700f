"""bench/step.py profiles the trainer's own stages through its timing hook (polgs.fit.STAGES), on seeded
surfels or a checkpoint's trained ones, and its command line rejects bad input with one line."""

import subprocess
import sys

import numpy as np
import pytest

from bench_scripts import ROOT, assert_names_the_machine, load, sphere_dataset


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return sphere_dataset(tmp_path_factory, "sphere-step")


def test_cli_bad_dataset_one_line(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "step.py"), str(tmp_path / "nope")],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "no dataset directory" in r.stderr and "Traceback" not in r.stderr


def test_profile_of_a_checkpoint_uses_its_trained_surfels(sphere, tmp_path):
    """--checkpoint: the profiled trainer holds the checkpoint's surfels (not the seeds), past the warm-up;
    every stage is timed once per timed step, and the hook is unset afterwards; a missing checkpoint file
    is one line."""
    from polgs.config import FitConfig, replace
    from polgs.dataset import load_dataset
    from polgs.fit import STAGES, Trainer

    bs = load("step")
    fit = Trainer(load_dataset(sphere), tmp_path / "fit", replace(FitConfig(iterations=3), n_init=300, hull_grid=32),
                  progress=False).run()
    [(tr, S, real)] = bs.profile(sphere, 1000, steps=2, warmup_steps=1, out_dir=tmp_path / "p",
                                 checkpoint=tmp_path / "fit" / "checkpoint.npz")
    assert tr.model.n == fit.model.n != 1000 and len(real) == 2 and tr.timing is None
    np.testing.assert_array_equal(tr.densifier.state.count.shape, (fit.model.n,))
    assert S.order == list(STAGES) and all(len(S.rec[n]) == 2 for n in STAGES)
    assert sum(r[2] for r in S.rec["render"]) > 0  # the stage's kernels were attributed to it
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "step.py"), str(sphere), "--checkpoint",
                        str(tmp_path / "none.npz")], capture_output=True, text=True)
    assert r.returncode != 0 and "no checkpoint file" in r.stderr and "Traceback" not in r.stderr


def test_occlusion_is_profiled_beside_the_default(sphere, tmp_path):
    """--occlusion: each count twice, without and with --occlusion, steps alternating, and their paired ratio
    (the grid is built in the first step past the warm-up, so the timed steps trace it)."""
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "step.py"), str(sphere), "--surfels", "300",
                        "--steps", "1", "--warmup-steps", "1", "--occlusion", "--out", str(tmp_path / "q")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "occlusion=False (medians" in r.stdout and "occlusion=True occlusion_indirect=learned" in r.stdout
    assert "--occlusion / no occlusion, real step:" in r.stdout and "paired" in r.stdout
    assert "one grid rebuild" in r.stdout
    assert r.stdout.count("rasterizer alone (") == 2 and "the rest of the real step:" in r.stdout


def test_the_rasterizer_alone_is_timed_on_the_trainer_and_leaves_no_trace(sphere, tmp_path, render_calls):
    """raster_alone times the render stage's call + backward on the trainer's own surfels (one render per
    warm-up and timed view), and clears what its backward left: the trainer's next step is the step of an
    identical trainer that never ran it."""
    bs = load("step")
    a, b = (bs.make_trainer(sphere, 300, tmp_path / k) for k in "ab")
    it = a.cfg.objective.warmup + 1
    ms = bs.raster_alone(b, it, [0, 1], warmup=1)
    assert ms.shape == (2,) and (ms > 0).all() and len(render_calls) == 3
    a.step(it)
    b.step(it)
    for k, v in a.model.params.items():
        np.testing.assert_allclose(np.asarray(b.model.params[k]), np.asarray(v), rtol=1e-5, atol=1e-7, err_msg=k)


def test_layouts_are_profiled_side_by_side(sphere, tmp_path, monkeypatch):
    """A "layout" variant runs its trainer's steps under that tile layout (the rasterizer sees it, the
    variants alternate, the backend's own layout is back afterwards); --layout prints the paired ratio to
    the first, and a malformed layout is one line."""
    import polgs.raster as R
    from polgs.raster import _project

    own = R.tile_layout()
    wide, narrow = _project.TileLayout(4, 4, 16, 16), _project.TileLayout(4, 4, 4, 4)
    seen = []
    real_params = R.camera_params
    monkeypatch.setattr(R, "camera_params", lambda *a, **k: seen.append((p := real_params(*a, **k)).layout) or p)
    runs = load("step").profile(sphere, 300, steps=1, warmup_steps=1, out_dir=tmp_path / "p",
                                variants=({"layout": wide}, {"layout": narrow}))
    assert len(runs) == 2 and R.tile_layout() == own
    assert set(seen) == {wide, narrow} and seen[0] == wide and seen[-1] == narrow
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "step.py"), str(sphere), "--surfels", "300",
                        "--steps", "1", "--warmup-steps", "1", "--layout", "4/4/16/16,4/4/4/4", "--threads", "1",
                        "--out", str(tmp_path / "q")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "layout=4/4/4/4 (medians" in r.stdout and "layout 4/4/4/4 / 4/4/16/16, real step:" in r.stdout
    assert_names_the_machine(r.stdout, threads=1)  # the header names the machine (and the backend's own layout)
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "step.py"), str(sphere), "--layout", "4/4/5/4"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "--layout '4/4/5/4'" in r.stderr and "Traceback" not in r.stderr


def test_render_crop_is_profiled_beside_full_images(tmp_path):
    """--render-crop: each count on full images and on the loss-crop windows, steps alternating, with their
    paired ratio; a second comparison flag beside it is one clear line."""
    from analytic_scene import make_sphere_dataset

    ds = tmp_path / "ds"
    make_sphere_dataset(ds, n_views=2, size=96, fov=70)  # its windows are smaller than the images
    script = str(ROOT / "bench" / "step.py")
    r = subprocess.run([sys.executable, script, str(ds), "--surfels", "300", "--steps", "1", "--warmup-steps", "1",
                        "--render-crop", "--threads", "1", "--out", str(tmp_path / "q")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "render_crop=False (medians" in r.stdout and "render_crop=True (medians" in r.stdout
    assert "--render-crop / full images, real step:" in r.stdout and "paired" in r.stdout
    assert_names_the_machine(r.stdout, threads=1)
    r = subprocess.run([sys.executable, script, str(ds), "--render-crop", "--occlusion"], capture_output=True, text=True)
    assert r.returncode != 0 and "give one of them" in r.stderr and "Traceback" not in r.stderr


def test_t_min_variants_reach_the_rasterizer(sphere, tmp_path):
    """A "t_min" variant's scope is the rasterizer's transmittance stop (a dense opaque scene's alpha stays
    below 1 - t_min inside it, reaches ~1 outside, and the stop is restored); --t-min prints the paired
    ratio to the first value, and a malformed value is one line."""
    from polgs import backend as B
    from polgs.raster import _kernels, render
    from raster_scenes import random_scene, to_drjit

    B.set_backend("llvm")
    cam, *arrs = random_scene(7, n=60, width=16, height=16, scale_px=6.0, opacity=(0.9, 1.0))
    own = _kernels.T_MIN
    with load("step")._variant_scope({"t_min": 0.5}):
        inside = render(cam, *to_drjit(*arrs)).alpha.numpy().max()
    assert _kernels.T_MIN == own
    outside = render(cam, *to_drjit(*arrs)).alpha.numpy().max()
    assert inside <= 0.5 + 1e-6 < 0.99 < outside
    script = str(ROOT / "bench" / "step.py")
    r = subprocess.run([sys.executable, script, str(sphere), "--surfels", "300", "--steps", "1", "--warmup-steps", "1",
                        "--t-min", "1e-4,1e-2", "--threads", "1", "--out", str(tmp_path / "q")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "t_min=0.01 (medians" in r.stdout and "t-min 0.01 / 0.0001, real step:" in r.stdout
    r = subprocess.run([sys.executable, script, str(sphere), "--t-min", "1e-4,2"], capture_output=True, text=True)
    assert r.returncode != 0 and "--t-min '1e-4,2'" in r.stderr and "Traceback" not in r.stderr


def _assert_pair_printed(sphere, tmp_path, flag: str, variant: str, ratio: str) -> None:
    """bench/step.py FLAG on the sphere: it prints the second variant's table and the paired ratio."""
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "step.py"), str(sphere), "--surfels", "300",
                        "--steps", "1", "--warmup-steps", "1", flag, "--threads", "1",
                        "--out", str(tmp_path / "q")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{variant} (medians" in r.stdout and ratio in r.stdout


def test_statistics_are_profiled_beside_the_steps_after_the_stop(sphere, tmp_path, monkeypatch):
    """The bench's steps are those after densification stops (no statistics read); an "observe" variant's
    trainer reads and accumulates them every step; --observe prints their paired ratio."""
    from polgs.densify import Densifier

    calls = []
    real_observe = Densifier.observe
    monkeypatch.setattr(Densifier, "observe", lambda self, g, r: (calls.append(id(self)), real_observe(self, g, r))[1])
    runs = load("step").profile(sphere, 300, steps=2, warmup_steps=1, out_dir=tmp_path / "p",
                                variants=({"observe": False}, {"observe": True}))
    (plain, _, _), (observing, _, _) = runs
    assert calls and set(calls) == {id(observing.densifier)}
    assert not plain.densifier.observing(10**6 - 2, 10**6) and observing.densifier.state.count.max() > 0
    _assert_pair_printed(sphere, tmp_path, "--observe", "observe=True", "/ statistics read (before it), real step:")


def test_the_renders_nan_test_is_profiled_beside_training_renders(sphere, tmp_path, monkeypatch):
    """Training renders leave out the rasterizer's NaN test; a "check_finite" variant's renders make it;
    --check-finite prints the paired ratio."""
    import polgs.raster as R

    seen = []
    real_validate = R._validate
    monkeypatch.setattr(R, "_validate", lambda *a: (seen.append(a[-1]), real_validate(*a))[1])
    runs = load("step").profile(sphere, 300, steps=1, warmup_steps=1, out_dir=tmp_path / "p",
                                variants=({"check_finite": False}, {"check_finite": True}))
    assert [tr.render_checks for tr, _, _ in runs] == [False, True] and True in seen and False in seen
    _assert_pair_printed(sphere, tmp_path, "--check-finite", "check_finite=True", "/ the renders' NaN test, real step:")


def test_balanced_lanes_are_profiled_beside_tile_order(sphere, tmp_path, monkeypatch):
    """A "balance" variant runs its trainer's steps with the rasterizer's backward lanes balanced or in tile
    order (the kernels see it, the module's own setting is back afterwards); --balance prints the ratio."""
    from polgs.raster import _kernels

    own = _kernels.BALANCE
    seen = []
    real = _kernels.balanced_tiles
    monkeypatch.setattr(_kernels, "balanced_tiles", lambda *a: (seen.append(_kernels.BALANCE), real(*a))[1])
    load("step").profile(sphere, 300, steps=1, warmup_steps=1, out_dir=tmp_path / "p",
                         variants=({"balance": False}, {"balance": True}))
    assert set(seen) == {False, True} and _kernels.BALANCE == own
    _assert_pair_printed(sphere, tmp_path, "--balance", "balance=True", "balanced lanes / tile order, real step:")


def test_the_leaves_plain_scatter_is_profiled_beside_the_additive_unravel(sphere, tmp_path, monkeypatch):
    """A "sole_reader" variant runs its trainer's steps with the parameter leaves' unravels additive or plain
    (the model sees it, the module's own setting is back afterwards); --sole-reader prints the ratio."""
    from polgs import _xp, model

    own = model.SOLE_READER
    seen = []
    real = _xp.unravel
    monkeypatch.setattr(model, "unravel", lambda *a, **kw: (seen.append(kw.get("sole_reader")), real(*a, **kw))[1])
    load("step").profile(sphere, 300, steps=1, warmup_steps=1, out_dir=tmp_path / "p",
                         variants=({"sole_reader": False}, {"sole_reader": True}))
    assert set(seen) == {False, True} and model.SOLE_READER == own
    _assert_pair_printed(sphere, tmp_path, "--sole-reader", "sole_reader=True",
                         "plain-scatter leaves / additive leaves, real step:")
