"""The trainer end to end on the analytic sphere: smoke run, NaN stop, bad input, CLI, Ctrl-C + resume
(tests/test_resume_state.py compares a resumed fit with an uninterrupted one component by component)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from analytic_scene import make_sphere_dataset
from fit_settings import settings
from polgs.dataset import DatasetError, load_dataset
from polgs.fit import Trainer, TrainingError


def tiny(**kw):
    base = dict(iterations=4, n_init=500, hull_grid=32, warmup=2, env_resolution=8, log_every=1,
                checkpoint_every=2, mesh_resolution=64)
    base.update(kw)
    return settings(**base)


@pytest.fixture
def sphere(sphere_dir):  # this module's tests take the dataset folder
    return sphere_dir


def test_smoke_two_iterations_with_pol_and_specular(sphere, tmp_path):
    tr = Trainer(load_dataset(sphere), tmp_path / "run", *tiny(iterations=3, warmup=1), progress=False).run()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [1, 2, 3]
    assert log[-1]["l_pol"] > 0 and all(np.isfinite(r["loss"]) for r in log)
    assert (tmp_path / "run" / "checkpoint.npz").is_file() and tr.model.n > 0


def test_nan_loss_stops_with_iteration_named(sphere, tmp_path):
    tr = Trainer(load_dataset(sphere), tmp_path / "run", *tiny(iterations=5), progress=False)
    h = tr.model.to_host()
    h["color_dc"][:] = 1e30  # overflows to inf in the colours -> inf/NaN loss
    tr.model.load_host(h)  # the model owns its arrays: the next step renders and optimizes these
    with pytest.raises(TrainingError, match="iteration 0"):
        tr.run()


@pytest.mark.parametrize("key", ["means", "log_scales", "quats"])
def test_a_nan_surfel_stops_training_as_a_divergence(sphere, tmp_path, key):
    """Training renders without the rasterizer's NaN test (a host sync per step): a surfel that became NaN
    still stops the fit with a TrainingError (a non-finite loss, or the log line's divergence check), never a
    ValueError from the rasterizer or a silent result."""
    tr = Trainer(load_dataset(sphere), tmp_path / "run", *tiny(iterations=5), progress=False)
    h = tr.model.to_host()
    h[key][0] = np.nan
    tr.model.assign({key: h[key]})  # as an update would (load_host refuses NaN)
    with pytest.raises(TrainingError, match="training diverged at iteration [01]"):
        tr.run()


class _Broken:
    """A dataset wrapper whose images can be damaged per test."""

    def __init__(self, ds, **kw):
        self.ds, self.kw = ds, kw
        self.views = ds.views[: kw.get("n_views", len(ds.views))]
        self.ior = 1.5

    def stokes(self, i):
        s = self.ds.stokes(i)
        return s[:1] if self.kw.get("no_pol") else s

    def mask(self, i):
        m = self.ds.mask(i)
        if self.kw.get("empty_mask"):
            return np.zeros_like(m)
        if self.kw.get("small_mask"):
            return m[:-1]
        return m


@pytest.mark.parametrize("kw, match", [
    ({"n_views": 0}, "no views"),
    ({"no_pol": True}, "lacks s1/s2"),
    ({"empty_mask": True}, "mask is empty"),
    ({"small_mask": True}, "mask is"),
])
def test_bad_input_is_refused_before_training(sphere, tmp_path, kw, match):
    with pytest.raises(DatasetError, match=match):
        Trainer(_Broken(load_dataset(sphere), **kw), tmp_path / "run", *tiny(), progress=False)


def test_cli_fit_and_eval(sphere, tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "polgs.cli", "fit", str(sphere), "-o", str(run), "--iterations", "3",
           "--n-init", "500", "--hull-grid", "32", "--warmup", "1", "--env-resolution", "8",
           "--mesh-resolution", "64", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for f in ("surfels.ply", "envmap.exr", "mesh.ply", "scene.xml", "envmap_mitsuba.exr", "config.json",
              "log.jsonl", "checkpoint.npz",
              "renders/000.exr", "renders/000_normal.png"):
        assert (run / f).is_file(), f
    from interop_data import viewer_parse_surfels
    import trimesh

    assert len(viewer_parse_surfels(run / "surfels.ply")) > 0  # as SuperSplat, graphdeco (SH 3) and SIBR read it
    mesh = trimesh.load(run / "mesh.ply", process=False)  # normals and colours for a mesh viewer
    head = (run / "mesh.ply").read_bytes().split(b"end_header")[0].decode()
    assert all(f"property {t} {k}" in head for t, k in [("float", "nx"), ("uchar", "red"), ("uchar", "blue")])
    np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, atol=1e-5)
    outward = np.sum(mesh.vertex_normals * (mesh.vertices - mesh.vertices.mean(0)), 1) > 0
    assert outward.mean() > 0.5  # wound outward on the whole (a 3-iteration fit is no sphere yet)
    from polgs.interop.outputs import read_surfels_ply
    from polgs.mesh import surfel_colors

    sf = read_surfels_ply(run / "surfels.ply")  # colours: the fitted diffuse of the nearest surfels
    want = surfel_colors(mesh.vertices, sf["xyz"], sf["rgb"], sf["opacity"]) * 255
    err = np.abs(mesh.visual.vertex_colors[:, :3] - want)
    assert err.max() <= 0.51 + 1e-3
    r = subprocess.run([sys.executable, "-m", "polgs.cli", "eval", str(run), "--gt", str(sphere),
                        "--points", "5000"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    m = json.loads((run / "metrics.json").read_text())
    assert 0 <= m["normal_mae_deg"] <= 90 and m["chamfer"] > 0 and len(m["per_view"]) == 4
    assert (run / "eval" / "summary.html").is_file() and (run / "eval" / "000_normal_err.png").is_file()
    page = (run / "eval" / "summary.html").read_text()  # the page reads the run's log, config and timing
    assert 'data-series="loss"' in page and "<td>model.n_init</td><td>500</td>" in page and "training (s)" in page
    # README's run-folder paragraph names every file the run folder holds
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    previews = re.search(r"<view>_\{([\w,]+)\}\.png", readme).group(1).split(",")
    for p in run.rglob("*"):
        if p.is_file():
            name = re.sub(r"^00\d", "<view>", p.name) if p.parent.name in ("renders", "eval") else p.name
            kind = re.fullmatch(r"<view>_(\w+)\.png", name)
            assert (p.parent.name == "renders" and kind and kind.group(1) in previews) or f"`{name}`" in readme \
                or f"`{p.parent.name}/{name}`" in readme, p.relative_to(run)


def test_cli_bad_dataset_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "polgs.cli", "fit", str(tmp_path / "nope"), "-o",
                        str(tmp_path / "run")], capture_output=True, text=True)
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0 and "error" in r.stderr


def test_ctrl_c_leaves_a_checkpoint_and_resume_finishes(sphere, tmp_path):
    import signal
    import time

    run = tmp_path / "run"
    base = [sys.executable, "-m", "polgs.cli", "fit", str(sphere), "-o", str(run), "--n-init", "500",
            "--hull-grid", "32", "--warmup", "1", "--env-resolution", "8", "--mesh", "none",
            "--checkpoint-every", "100000", "--log-every", "1", "--quiet"]
    p = subprocess.Popen(base + ["--iterations", "100000"], stderr=subprocess.PIPE, text=True)
    log = run / "log.jsonl"
    t0 = time.time()
    while not (log.is_file() and len(log.read_text().splitlines()) >= 3) and time.time() - t0 < 120:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "rerun with --resume" in err, err  # 130: the shell convention for Ctrl-C
    ck = np.load(run / "checkpoint.npz")
    done = json.loads(bytes(ck["meta"]).decode())["iteration"]
    assert done >= 3
    r = subprocess.run(base + ["--iterations", str(done + 2), "--resume"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    its = [json.loads(line)["iteration"] for line in log.read_text().splitlines()]
    assert its[-1] == done + 2 and its[-3:] == [done, done + 1, done + 2]


def test_step_gradients_are_reproducible(sphere, tmp_path):
    """Guards against Dr.Jit 1.5's LLVM gradient race (tests/repro_drjit_ravel_gather_race.py): the
    gradients of one full training step, recomputed on the same state, must agree every time."""
    import drjit as dr

    tr = Trainer(load_dataset(sphere), tmp_path / "run", *tiny(iterations=10, warmup=0), progress=False)
    tr.optimize = lambda it: None  # keep the state fixed
    tr.densifier.step = lambda *a, **k: None
    grads = []
    for _ in range(8):
        for p in tr.params.values():
            dr.clear_grad(p)
        tr.sampler.order = [0]
        tr.step(5)
        grads.append({k: np.asarray(dr.grad(p)).copy() for k, p in tr.params.items()})
    for g in grads[1:]:
        for k in g:
            scale = np.abs(grads[0][k]).max() + 1e-30
            assert np.abs(g[k] - grads[0][k]).max() <= 1e-4 * scale, k


def test_windowed_losses_on_the_crop_equal_the_full_image():
    """SSIM, depth-normal and curvature on the object's crop (rescaled) equal the full-image terms,
    values and gradients, when rendered and GT images are zero outside the crop."""
    import drjit as dr

    from polgs import backend
    from polgs.camera import Camera, intrinsics_from_fov, look_at
    from polgs.objective import windowed_losses
    from polgs.views import loss_crop

    m = backend.ad()
    H, W = 96, 128
    rng = np.random.default_rng(3)
    mask = np.zeros((H, W), bool)
    mask[30:60, 50:90] = True
    sup = mask[..., None]
    s0 = (rng.random((H, W, 3)) * sup).astype(np.float32)
    gt = (rng.random((H, W, 3)) * sup).astype(np.float32)
    nrm = (rng.normal(size=(H, W, 3)) * sup).astype(np.float32)
    alpha = (rng.uniform(0.5, 1, (H, W)) * mask).astype(np.float32)
    depth = (alpha * rng.uniform(2, 2.2, (H, W))).astype(np.float32)
    cam = Camera(intrinsics_from_fov(W, H, 40), look_at([3, 0, 1], [0, 0, 0]), W, H)
    crop = loss_crop(mask)
    assert crop != (0, H, 0, W)
    cfg, _ = tiny(iterations=100)
    out = []
    for c in (crop, (0, H, 0, W)):
        xs = [m.TensorXf(a) for a in (s0, nrm, depth)]
        dr.enable_grad(*xs)
        t = windowed_losses(cfg, 50, xs[0], m.TensorXf(gt), xs[1], xs[2], m.TensorXf(alpha), cam, c)
        l_rgb, l_win = t["rgb"], t["depth_normal"] + t["curvature"]
        dr.backward(l_rgb + l_win)
        out.append((float(l_rgb[0]), float(l_win[0]), [np.asarray(dr.grad(x).array) for x in xs]))
    (a1, b1, g1), (a2, b2, g2) = out
    assert a1 == pytest.approx(a2, rel=1e-5) and b1 == pytest.approx(b2, rel=1e-5)
    for x, y in zip(g1, g2):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6 * np.abs(y).max())


def test_same_seed_same_run_with_one_thread(tmp_path):
    """With threads=1 an LLVM fit is bit-reproducible (float atomics of the backward scatters run in one
    order), through densification, the physically based lobe and every polarimetric term; a second seed
    gives another run (the check can fail)."""
    import drjit as dr

    root = tmp_path / "ds"
    make_sphere_dataset(root, n_views=4, size=32)
    ds = load_dataset(root)
    old = dr.thread_count()
    try:
        cfg = dict(iterations=40, warmup=5, threads=1, lobe="fresnel", lambda_aop=0.5, pol_loss="normalized",
                   lambda_mask_bce=0.05, densify=__import__("polgs.densify", fromlist=["x"]).DensifyConfig(
                       start=10, interval=10, grad_threshold=1e-6))
        runs = [Trainer(ds, tmp_path / f"r{k}", *tiny(**cfg, seed=s), progress=False).run()
                for k, s in enumerate((0, 0, 1))]
    finally:
        dr.set_thread_count(old)
    a, b, c = (r.model.to_host() for r in runs)
    assert runs[0].model.n != 500  # densification ran
    # one owner per parameter: the optimizer holds no values, its moments fit the owners' resized arrays
    tr = runs[0]
    assert all(st[0] is None for st in tr.opt.state.values())
    assert {k: len(tr.opt.moments(k)[0]) * tr.opt.rows[k] for k in tr.opt.state} == \
        {k: dr.width(v) for k, v in tr.params.items()}
    for k in a:
        assert a[k].shape == b[k].shape and np.array_equal(a[k], b[k]), k
    assert any(a[k].shape != c[k].shape or not np.array_equal(a[k], c[k]) for k in a)
    np.testing.assert_array_equal(runs[0].env.texels.numpy(), runs[1].env.texels.numpy())


@pytest.mark.parametrize("kw", [dict(lobe="fresnel"), dict(lambda_aop=0.5, aop_branch="pbrdf"),
                                dict(pol_loss="normalized", detach_pol_colors=False),
                                dict(lambda_mask_bce=0.1)])
def test_polarimetric_options_train(sphere, tmp_path, kw):
    """Each option of the physically based model runs a few steps with finite losses and logs l_aop."""
    tr = Trainer(load_dataset(sphere), tmp_path / "run", *tiny(iterations=4, warmup=1, **kw), progress=False).run()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in log)
    if kw.get("lambda_aop"):
        assert log[-1]["l_aop"] > 0
    if kw.get("lobe") == "fresnel":
        assert tr.env.activation == "exp"


def test_azimuth_gradient_matches_finite_differences(sphere, tmp_path):
    """The AoP azimuth term through the trainer's own path (render_view -> rendered normal -> azimuth_loss):
    its gradient w.r.t. surfel rotations equals central differences of the loss."""
    import drjit as dr

    from polgs.azimuth import azimuth_loss

    old = dr.thread_count()  # before the Trainer sets 1 (a process left at 1 thread hangs Mitsuba's loader)
    tr = Trainer(load_dataset(sphere), tmp_path / "run", *tiny(iterations=10, warmup=0, threads=1), progress=False)
    dv = tr.dev[0]

    def loss():
        r = tr.render_view(dv, 5)
        return azimuth_loss(r.normal, tr.aop_targets[0], "min", r.specular_dominant)

    try:
        q = tr.model.params["quats"]
        dr.backward(loss())
        g = dr.grad(q).numpy().copy()
        qh = q.numpy().copy()
        order = np.argsort(-np.abs(g))
        for j in (order[0], order[5], order[20]):
            vals = []
            for sgn in (1, -1):
                qq = qh.copy()
                qq[j] += sgn * 1e-3
                with dr.suspend_grad():
                    tr.model.params["quats"] = type(q)(qq)
                    vals.append(float(loss()[0]))
            tr.model.params["quats"] = q
            fd = (vals[0] - vals[1]) / 2e-3
            assert abs(g[j] - fd) <= 0.02 * abs(fd) + 1e-6, (j, g[j], fd)
    finally:
        dr.set_thread_count(old)


def test_timing_hook_sees_every_stage_in_order_and_changes_nothing(sphere, tmp_path, monkeypatch, request):
    """Trainer(timing=hook): the hook gets each stage of polgs.fit.STAGES once per step, in order, with a wall
    time; the timed step makes the same update as an untimed one; without a hook the step waits for the
    device nowhere (dr.sync_thread is never called)."""
    import drjit as dr

    from polgs import llvm_target
    from polgs.fit import STAGES

    # one thread: with several, LLVM's atomic adds make two identical steps differ in the last bits
    request.addfinalizer(lambda n=dr.thread_count(): dr.set_thread_count(n))
    cfg = tiny(iterations=6, warmup=1, threads=1)
    ds = load_dataset(sphere)
    seen = []
    timed = Trainer(ds, tmp_path / "a", *cfg, progress=False, timing=lambda n, s: seen.append((n, s)))
    plain = Trainer(ds, tmp_path / "b", *cfg, progress=False)
    with llvm_target.gathers():  # its one-time probe (the first step of a process) waits for the device
        pass
    syncs = []
    real_sync = dr.sync_thread
    monkeypatch.setattr(dr, "sync_thread", lambda: (syncs.append(1), real_sync())[1])
    for it in range(3):  # before and after the warm-up
        plain.step(it)
    assert syncs == []
    for it in range(3):
        timed.step(it)
    assert [n for n, _ in seen] == list(STAGES) * 3 and all(s >= 0 for _, s in seen) and syncs
    for k, p in plain.model.params.items():
        np.testing.assert_array_equal(np.asarray(timed.model.params[k]), np.asarray(p), err_msg=k)
    np.testing.assert_array_equal(np.asarray(timed.env.texels), np.asarray(plain.env.texels))


def test_no_statistics_after_densification_stops_and_the_same_fit(sphere, tmp_path, request):
    """From the iteration whose statistics no densification can use on (`Densifier.observing`), the step
    reads none and calls no `observe`; the fit is the one that kept reading them, to the bit (one thread)."""
    import drjit as dr

    request.addfinalizer(lambda n=dr.thread_count(): dr.set_thread_count(n))
    from polgs.densify import DensifyConfig

    ds = load_dataset(sphere)
    T, n_views = 12, len(ds.views)  # one densification, at iteration n_views (its interval), before the stop
    dens = DensifyConfig(start=1, interval=1, stop=n_views + 2, grad_threshold=1e-12, grad_threshold_res=0,
                         opacity_reset_every=0)
    cfg = tiny(iterations=T, warmup=1, threads=1, densify=dens)
    plain = Trainer(ds, tmp_path / "a", *cfg, progress=False)
    always = Trainer(ds, tmp_path / "b", *cfg, progress=False)
    always.densifier.observing = lambda it, iterations: True
    observed = {id(plain): [], id(always): []}
    for tr in (plain, always):
        now, own = [0], tr.densifier.observe
        tr.densifier.observe = lambda g, r, tr=tr, own=own, now=now: (observed[id(tr)].append(now[0]), own(g, r))[1]
        for now[0] in range(T):
            tr.step(now[0])
    stop = plain.densifier.stop_at(T)
    assert stop == n_views + 2 < T and plain.model.n > 500  # it densified (from the 500 seeds)
    assert observed[id(plain)] == list(range(stop - 1)) and observed[id(always)] == list(range(T))
    for k, p in plain.model.params.items():
        np.testing.assert_array_equal(np.asarray(always.model.params[k]), np.asarray(p), err_msg=k)
    np.testing.assert_array_equal(np.asarray(always.env.texels), np.asarray(plain.env.texels))
