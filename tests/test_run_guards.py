"""What polgs guarantees on the run side (issue 23; docs/guarantees.md), each case through the CLI in a real
subprocess: one writer per folder (two processes), --force only after the inputs open, bad and absurd option
values refused up front, SIGTERM/SIGINT end as Ctrl-C. Tiny data: the analytic sphere at 32², 4 views."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from analytic_scene import make_sphere_dataset
from polsynth_helpers import DIFFUSE_PPLASTIC, sphere_scene
from cli_runner import command
from test_cli_io import one_line_error

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--iterations", "2", "--n-init", "500", "--hull-grid", "32", "--warmup", "1", "--env-resolution", "8",
        "--mesh", "none", "--checkpoint-every", "1", "--log-every", "1", "--quiet"]
SMALL = ["--views", "2", "--width", "16", "--height", "16", "--spp", "1"]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])}
ENV.pop("POLGS_DEBUG", None)
ENV.pop("POLSYNTH_DEBUG", None)


def cmd(prog: str, *args) -> list[str]:
    return [sys.executable, "-m", f"{prog}.cli", *map(str, args)]


def run(prog: str, *args, env=None):
    """`prog ARGS` (polgs or polsynth) with the variables env set, its main run in this process
    (tests/cli_runner.py); the cases that need a process of their own use `cmd` in a subprocess."""
    return command(prog, *args, env=env)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("guards")
    make_sphere_dataset(root / "A", n_views=4, size=32)
    return root


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return sphere_scene(tmp_path_factory.mktemp("scene") / "s.xml", DIFFUSE_PPLASTIC)


class Holder:
    """Another process holding a folder's lock (polgs/folderlock.py) until it is told to go or killed."""

    def __init__(self, folder: Path, span=None):
        code = textwrap.dedent(f"""
            import sys
            from polgs.folderlock import held
            with held({str(folder)!r}, "holder", span={span!r}):
                print("locked", flush=True)
                sys.stdin.readline()
        """)
        self.p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True, env=ENV)
        assert self.p.stdout.readline().strip() == "locked"
        self.pid = self.p.pid

    def release(self):
        self.p.communicate("go\n", timeout=60)
        assert self.p.returncode == 0

    def kill(self):
        self.p.kill()
        self.p.wait()


# ---------------------------------------------------------------------------- one writer per folder (item 2)
def test_a_paused_fit_holds_its_run_folder(data, tmp_path):
    run_dir = tmp_path / "run"
    p = subprocess.Popen(cmd("polgs", "fit", data / "A", "-o", run_dir, *TINY[:-1], "--iterations", "50"),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    t0 = time.time()
    while not (run_dir / "checkpoint.npz").is_file() and time.time() - t0 < 120 and p.poll() is None:
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGSTOP)  # a first fit, paused mid-run
    try:
        for extra in ([], ["--force"], ["--resume"]):
            r = run("polgs", "fit", data / "A", "-o", run_dir, *TINY, *extra)
            one_line_error(r, 1, f"run folder {run_dir} is in use by pid {p.pid}")
    finally:
        os.kill(p.pid, signal.SIGCONT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0 and "polgs fit: done" in err, err
    its = [json.loads(ln)["iteration"] for ln in (run_dir / "log.jsonl").read_text().splitlines()]
    assert its == list(range(1, 51))  # one run's lines only
    assert not (run_dir / ".polgs-lock").exists()  # released at the end


def test_a_stale_lock_is_taken_over(data, tmp_path):
    run_dir = tmp_path / "run"
    h = Holder(run_dir)
    h.kill()  # SIGKILL: the lock file stays, its holder is gone
    assert json.loads((run_dir / ".polgs-lock").read_text())["pid"] == h.pid
    r = run("polgs", "fit", data / "A", "-o", run_dir, *TINY)
    assert r.returncode == 0, r.stderr
    assert f"took over the stale lock {run_dir / '.polgs-lock'} (held by pid {h.pid}" in r.stderr
    assert not (run_dir / ".polgs-lock").exists()


def test_a_lock_of_another_host_is_refused_with_the_file_to_remove(data, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / ".polgs-lock").write_text(json.dumps({"pid": 1, "host": "elsewhere", "start": 1}))
    r = run("polgs", "fit", data / "A", "-o", run_dir, *TINY)
    one_line_error(r, 1, "in use by pid 1 on host elsewhere", f"remove {run_dir / '.polgs-lock'}")


def test_bench_suite_and_render_refuse_a_held_folder(data, scene, tmp_path):
    bench = tmp_path / "bench"
    h = Holder(bench)
    try:
        one_line_error(run("polgs", "bench", data, "-o", bench, *TINY[:-1]), 1,
                       f"bench folder {bench} is in use by pid {h.pid}")
    finally:
        h.release()
    suite = tmp_path / "suite.toml"
    suite.write_text('name = "t"\n[render]\nwidth = 16\nheight = 16\nspp = 1\n[rig]\nviews = 2\n'
                     '[[scenes]]\nfamily = "blob"\n[[materials]]\nname = "p"\ntype = "pplastic"\n'
                     '[[environments]]\nprocedural = "sky"\n')
    out = tmp_path / "suite"
    h = Holder(out)
    try:
        one_line_error(run("polsynth", "suite", suite, "-o", out, "--dry-run"), 1,
                       f"suite folder {out} is in use by pid {h.pid}")
        assert sorted(p.name for p in out.iterdir()) == [".polgs-lock"]  # nothing written
    finally:
        h.release()
    ds = tmp_path / "ds"
    h = Holder(ds, span=(1, 2))  # a shard rendering view 1
    try:
        one_line_error(run("polsynth", "render", scene, "-o", ds, *SMALL), 1,
                       f"dataset folder {ds} is in use by pid {h.pid}")
        r = run("polsynth", "render", scene, "-o", ds, *SMALL, "--views-range", "0:1")  # the other shard
        assert r.returncode == 0 and "1 of 2 views remain" in r.stderr, r.stderr
    finally:
        h.release()
    r = run("polsynth", "render", scene, "-o", ds, *SMALL)
    assert r.returncode == 0 and "dataset complete" in r.stderr, r.stderr
    assert not list(ds.glob(".polgs-lock*"))


# ---------------------------------------------------------------------------- --force after the inputs (item 3)
def test_force_with_a_mistyped_dataset_keeps_the_old_run(data, tmp_path):
    run_dir = tmp_path / "run"
    assert run("polgs", "fit", data / "A", "-o", run_dir, *TINY).returncode == 0
    before = sorted(p.relative_to(run_dir) for p in run_dir.rglob("*"))
    r = run("polgs", "fit", data / "typo", "-o", run_dir, *TINY, "--force")
    one_line_error(r, 1, str(data / "typo"))
    assert sorted(p.relative_to(run_dir) for p in run_dir.rglob("*")) == before
    assert (run_dir / "checkpoint.npz").is_file()


# ---------------------------------------------------------------------------- bad option values (item 5)
@pytest.mark.parametrize("args, needle", [
    (["--lr-means", "1e30"], "--lr-means (optim.lr_means) must be at most 1.0"),
    (["--iterations", "100000000000000000000000"], "--iterations (iterations) must be at most 10000000"),
    (["--seed", str(2**40)], "--seed (seed) must be at most"),
    (["--lambda-dn", "1e30"], "--lambda-dn (objective.lambda_dn) must be at most"),
    (["--densify.max-surfels", str(2**40)], "--densify.max-surfels (densify.max_surfels) must be at most"),
])
def test_absurd_config_values_are_refused(data, tmp_path, args, needle):
    r = run("polgs", "fit", data / "A", "-o", tmp_path / "run", *TINY, *args)
    one_line_error(r, 2, needle)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("args, needle", [(["--views-per-unit", "0"], "--views-per-unit must be at least 1, got 0"),
                                          (["--retries", "-1"], "--retries must be at least 0, got -1")])
def test_bad_suite_options_are_refused_before_anything_is_written(tmp_path, args, needle):
    suite = tmp_path / "suite.toml"
    suite.write_text('name = "t"\n[[scenes]]\nfamily = "blob"\n[[materials]]\nname = "p"\ntype = "pplastic"\n'
                     '[[environments]]\nprocedural = "sky"\n')
    one_line_error(run("polsynth", "suite", suite, "-o", tmp_path / "out", *args), 2, needle)
    assert not (tmp_path / "out").exists()


def test_stokes_far_out_of_range_blame_the_data_not_the_learning_rate(tmp_path):
    make_sphere_dataset(tmp_path / "big", n_views=4, size=32, stokes_scale=1e38)
    r = run("polgs", "fit", tmp_path / "big", "-o", tmp_path / "run", *TINY, "--iterations", "5")
    line = one_line_error(r, 1, "training diverged at iteration", "Stokes values reach", "not the learning rate")
    assert "--lr" not in line


def test_surfels_leaving_the_scene_stop_the_fit_and_name_the_learning_rate(data, tmp_path):
    run_dir = tmp_path / "run"
    assert run("polgs", "fit", data / "A", "-o", run_dir, *TINY).returncode == 0
    import numpy as np

    ck = dict(np.load(run_dir / "checkpoint.npz"))
    ck["model.means"] = ck["model.means"] * 50  # as a far too large step would leave them
    np.savez(run_dir / "checkpoint.npz", **ck)
    r = run("polgs", "fit", data / "A", "-o", run_dir, *TINY, "--iterations", "4", "--resume", "--lr-means", "0.5")
    one_line_error(r, 1, "training diverged at iteration 3: surfels left the scene",
                   "--lr-means 0.5 is 3.12e+03x its default")


def test_the_divergence_check_leaves_the_fit_bit_identical(data, tmp_path):
    """The check reads the surfels at every log line: logging every iteration or only at the end trains the
    same model (--threads 1: bit-reproducible)."""
    import numpy as np

    outs = []
    for every in ("1", "1000"):
        r = run("polgs", "fit", data / "A", "-o", tmp_path / every, *TINY, "--iterations", "12", "--log-every", every,
                "--checkpoint-every", "1000", "--threads", "1")
        assert r.returncode == 0, r.stderr
        outs.append(np.load(tmp_path / every / "checkpoint.npz"))
    keys = [k for k in outs[0] if k.startswith(("model.", "env.", "opt."))]
    assert keys and all(np.array_equal(outs[0][k], outs[1][k]) for k in keys)


# ---------------------------------------------------------------------------- sizes (item 6)
MEM = {"POLGS_MEMORY_GIB": "16"}  # the estimates compared against 16 GiB whatever this machine has


def run_mem(prog, *args, env=MEM):
    return run(prog, *args, env=env)


@pytest.mark.parametrize("args, needle", [
    (["--hull-grid", "1024"],
     "--hull-grid 1024 needs about 150 GiB of memory (estimate), more than this machine's 16 GiB"),
    (["--n-init", "1000000000"], "--n-init 1000000000 needs about 2.38e+03 GiB"),
    (["--env-resolution", "4096"], "--env-resolution 4096 needs about 28.1 GiB"),
    (["--mesh", "tsdf", "--mesh-resolution", "1024"], "--mesh-resolution 1024 needs about 48 GiB"),
])
def test_sizes_past_the_memory_are_refused_before_any_work(data, tmp_path, args, needle):
    r = run_mem("polgs", "fit", data / "A", "-o", tmp_path / "run", *TINY, *args)
    one_line_error(r, 2, needle)
    assert not (tmp_path / "run").exists()
    r = run_mem("polgs", "bench", data, "-o", tmp_path / "bench", *TINY[:-1], *args)
    one_line_error(r, 2, needle)
    assert not (tmp_path / "bench").exists()


def test_library_limits_and_a_bad_memory_setting(data, tmp_path, scene):
    one_line_error(run("polgs", "fit", data / "A", "-o", tmp_path / "run", *TINY, "--mesh-resolution", "4096"), 2,
                   "--mesh-resolution (outputs.mesh_resolution) must be at most 1290")
    one_line_error(run("polgs", "fit", data / "A", "-o", tmp_path / "run", *TINY, "--n-init", str(2**31)), 2,
                   "--n-init (model.n_init) must be at most 2147483647")
    one_line_error(run_mem("polgs", "fit", data / "A", "-o", tmp_path / "run", *TINY, env={"POLGS_MEMORY_GIB": "x"}),
                   2, "POLGS_MEMORY_GIB='x' must be a positive number")
    ds = tmp_path / "ds"
    one_line_error(run("polsynth", "render", scene, "-o", ds, *SMALL, "--spp", "99999999999"), 2,
                   "--spp 99999999999 at 16x16", "at most 4294967295 (2^32 - 1) per view")
    one_line_error(run("polsynth", "render", scene, "-o", ds, *SMALL, "--max-depth", str(2**31)), 2,
                   "--max-depth must be at most 2147483647")
    one_line_error(run("polsynth", "render", scene, "-o", ds, "--views", "1", "--width", "100000"), 2,
                   "--spp 256 at 100000x256 is 6553600000 samples per view")
    one_line_error(run_mem("polsynth", "render", scene, "-o", ds, "--views", "1", "--width", "100000", "--spp", "1",
                           env={"POLGS_MEMORY_GIB": "8"}), 2,
                   "--width 100000 --height 256 needs about 12.2 GiB", "more than this machine's 8 GiB")
    assert not ds.exists()


# ---------------------------------------------------------------------------- signals (item 7)
def _wait_for(p, cond, what, timeout=120):
    t0 = time.time()
    while not cond():
        assert p.poll() is None, f"the command ended before {what}"
        assert time.time() - t0 < timeout, f"no {what} after {timeout} s"
        time.sleep(0.02)


def test_sigterm_during_fit_start_up_is_an_interrupt(data, tmp_path):
    run_dir = tmp_path / "run"
    p = subprocess.Popen(cmd("polgs", "fit", data / "A", "-o", run_dir, *TINY, "--hull-grid", "128"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    _wait_for(p, (run_dir / ".polgs-lock").is_file, "run-folder lock")  # past the inputs, in the set-up
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "Traceback" not in err and "error" not in err, err
    assert "polgs fit: interrupted; no checkpoint was written yet: rerun the same command with --force" in err
    assert not (run_dir / ".polgs-lock").exists() and not (run_dir / "checkpoint.npz").exists()
    r = run("polgs", "fit", data / "A", "-o", run_dir, *TINY, "--force")
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_a_render_is_an_interrupt_and_the_render_resumes(scene, tmp_path, sig):
    """The signal goes once view 0 is on disk, so it lands inside Mitsuba's render of a later view however
    fast the machine is (a fixed sleep let a warm kernel cache finish all views first); the rerun renders
    only the views the interrupted one did not finish."""
    ds = tmp_path / "ds"
    args = ["--views", "12", "--width", "48", "--height", "48", "--spp", "1024"]
    p = subprocess.Popen(cmd("polsynth", "render", scene, "-o", ds, *args), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    _wait_for(p, (ds / "views" / "0000.json").is_file, "view 0")
    p.send_signal(sig)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 130 and "Traceback" not in err and "error" not in err, err
    assert "polsynth: interrupted; rerun the same command to resume" in err
    assert not list(ds.glob(".polgs-lock*"))
    done = len(list((ds / "views").glob("*.json")))
    assert 1 <= done < 12, done
    r = run("polsynth", "render", scene, "-o", ds, *args)
    assert r.returncode == 0 and "dataset complete" in r.stderr, r.stderr
    assert f"rendering {12 - done} of views" in r.stderr, r.stderr


# ---------------------------------------------------------------------------- messages (item 8)
BAD_RENDER_OPTIONS = [
    (["--variant", "nosuchvariant"], "--variant 'nosuchvariant' is not a variant of this Mitsuba build; its "
                                     "polarized ones: "),
    (["--variant", "scalar_rgb"], "--variant 'scalar_rgb' is not polarized; polsynth needs one of "),
    (["--camera", "sensor", "--seed", "-1"], "--seed must be at least 0, got -1"),
]


def test_bad_render_options_are_usage_errors_before_anything_is_written(scene, tmp_path):
    """Each bad option on one dataset folder: refused with exit 2 and nothing written, so the corrected command
    (once, after all of them: the folder is still absent) starts afresh. One corrected render stands for
    each case's: nothing the bad ones could have pinned exists."""
    ds = tmp_path / "ds"
    for args, needle in BAD_RENDER_OPTIONS:
        line = one_line_error(run("polsynth", "render", scene, "-o", ds, *SMALL, *args), 2, needle)
        assert "llvm_ad_spectral_polarized" in line or "--seed" in line
        assert not ds.exists(), args  # nothing pinned: the corrected command starts afresh
    r = run("polsynth", "render", scene, "-o", ds, *SMALL, "--camera", "sensor")
    assert r.returncode == 0, r.stderr
