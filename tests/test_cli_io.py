"""Trustworthy I/O of `polgs` (issue 10), as a user meets it: every case through the command line, its `main`
run in this process as a subprocess would run it (tests/cli_runner.py, compared with real subprocesses in
tests/test_cli_runner.py), or in a subprocess where the case needs a process of its own.

Never mix two datasets or runs (used folders refused, checkpoint and run fingerprints, stale renders),
one line on stderr for every mistake (exit 2 for options, 1 for input, 130 for Ctrl-C), strict JSON.
Small data: the analytic sphere at 32², 4 views, 2 iterations.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dataclasses import fields

from polgs.config import FitConfig

from analytic_scene import make_sphere_dataset
from cli_runner import polgs as polgs_here

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--iterations", "2", "--n-init", "500", "--hull-grid", "32", "--warmup", "1", "--env-resolution", "8",
        "--mesh", "none", "--checkpoint-every", "1", "--log-every", "1", "--quiet"]


def polgs(*args, env=None, process=False):
    """`polgs ARGS` -> CompletedProcess: main in this process (tests/cli_runner.py), or with `process` or an
    `env` a `python -m polgs.cli` subprocess with those variables set."""
    if not (process or env):
        return polgs_here(*args)
    e = dict(os.environ, **(env or {}))
    e.pop("POLGS_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "polgs.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env=e)


def one_line_error(r, rc: int, *needles: str) -> str:
    """rc as expected, exactly one error line on stderr holding every needle (that line), no traceback."""
    assert r.returncode == rc, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def strict_json(path: Path):
    def refuse(c):
        raise ValueError(f"non-standard JSON constant {c} in {path}")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A: the sphere; B: other cameras; C: A's cameras and masks, other Stokes; D: 3 views; E: 1 view;
    F: 40x40."""
    root = tmp_path_factory.mktemp("io")
    make_sphere_dataset(root / "A", n_views=4, size=32)
    make_sphere_dataset(root / "B", n_views=4, size=32, seed=1)
    make_sphere_dataset(root / "C", n_views=4, size=32, spec_weight=0.3)
    make_sphere_dataset(root / "D", n_views=3, size=32)
    make_sphere_dataset(root / "E", n_views=1, size=32)
    make_sphere_dataset(root / "F", n_views=4, size=40)
    return root


@pytest.fixture(scope="module")
def run_a(data):
    """A finished 2-iteration fit of A (copy it before changing it)."""
    r = polgs("fit", data / "A", "-o", data / "run_a", *TINY, "--lambda-pol", "0.5")
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and "polgs fit: done" in r.stderr  # status on stderr
    return data / "run_a"


def copy_run(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return dst


# ---------------------------------------------------------------------------- used folders (item 3)
def test_fit_into_a_used_folder_is_refused_and_force_clears_it(data, run_a, tmp_path):
    run = copy_run(run_a, tmp_path)
    before = (run / "checkpoint.npz").read_bytes()
    r = polgs("fit", data / "A", "-o", run, *TINY)
    one_line_error(r, 1, str(run), "not empty", "--resume", "--force")
    assert (run / "checkpoint.npz").read_bytes() == before
    (run / "renders" / "stale.exr").write_bytes(b"left over")
    r = polgs("fit", data / "A", "-o", run, *TINY, "--force")
    assert r.returncode == 0, r.stderr
    assert not (run / "renders" / "stale.exr").exists()
    assert [json.loads(ln)["iteration"] for ln in (run / "log.jsonl").read_text().splitlines()] == [1, 2]
    rec = strict_json(run / "run.json")
    assert rec["finished"] and sorted(rec["renders"]) == ["000", "001", "002", "003"]


def test_force_never_empties_the_dataset_or_a_file(data, tmp_path):
    r = polgs("fit", data / "A", "-o", data / "A", *TINY, "--force")
    one_line_error(r, 1, "--force would empty")
    assert (data / "A" / "dataset.json").is_file()
    (tmp_path / "f").write_text("x")
    one_line_error(polgs("fit", data / "A", "-o", tmp_path / "f", *TINY), 1, "exists and is not a folder")
    one_line_error(polgs("fit", data / "A", "-o", tmp_path / "f" / "run", *TINY), 1, "cannot write")


# ----------------------------------------------------------------------- checkpoints (item 2, 10)
@pytest.mark.parametrize("other, needle", [("B", "other cameras"), ("D", "4 views, the dataset has 3"),
                                           ("C", "other Stokes images")])
def test_resume_refuses_a_checkpoint_of_another_dataset(data, run_a, tmp_path, other, needle):
    run = copy_run(run_a, tmp_path)
    before = {p: (run / p).read_bytes() for p in ("checkpoint.npz", "run.json", "log.jsonl")}
    r = polgs("fit", data / other, "-o", run, *TINY, "--iterations", "4", "--resume")
    one_line_error(r, 1, "checkpoint.npz was made on another dataset", needle)
    for p, b in before.items():
        assert (run / p).read_bytes() == b, p


def test_resume_uses_the_checkpoint_config_and_log_has_no_repeats(data, run_a, tmp_path):
    run = copy_run(run_a, tmp_path)
    (run / "config.json").unlink()
    with open(run / "log.jsonl", "a") as f:  # a line written after the checkpoint (killed run)
        f.write(json.dumps({"iteration": 3, "loss": 1.0}) + "\n" + '{"iteration": 4, "lo')
    debris = run / ".checkpoint.x1y2.npz.part"  # a checkpoint write the kill cut short
    debris.write_bytes(b"PK")
    # the run settings are not in the checkpoint: --log-every is given again (the default would log at 4 only);
    # a config flag (--iterations) and a hidden key (--set) change the checkpoint's config, as on a new fit
    r = polgs("fit", data / "A", "-o", run, "--iterations", "4", "--quiet", "--resume", "--log-every", "1",
              "--set", "objective.lambda_curv=0.004")
    assert r.returncode == 0, r.stderr
    assert not debris.exists()
    cfg = strict_json(run / "config.json")
    assert cfg["objective"]["lambda_pol"] == 0.5 and cfg["model"]["n_init"] == 500
    assert cfg["outputs"]["mesh"] == "none" and cfg["iterations"] == 4 and cfg["objective"]["lambda_curv"] == 0.004
    assert set(cfg) == {f.name for f in fields(FitConfig)}  # the model config only: no run settings
    its = [json.loads(ln)["iteration"] for ln in (run / "log.jsonl").read_text().splitlines()]
    assert its == [1, 2, 3, 4]


def test_truncated_checkpoint_is_one_line(data, run_a, tmp_path):
    run = copy_run(run_a, tmp_path)
    ck = run / "checkpoint.npz"
    ck.write_bytes(ck.read_bytes()[: ck.stat().st_size // 2])
    one_line_error(polgs("fit", data / "A", "-o", run, "--resume", "--quiet"), 1, str(ck), "truncated or corrupt")
    one_line_error(polgs("fit", data / "A", "-o", tmp_path / "new", "--resume"), 1, "no checkpoint")


@pytest.mark.parametrize("version", [None, 1, 3])
def test_a_checkpoint_of_another_version_is_one_line(data, run_a, tmp_path, version):
    """Only this polgs's checkpoint layout resumes: one written by polgs 0.1 (no version, or version 1) or a
    newer one is refused in one line naming the file and the version, and the run folder stays as it was."""
    from polgs.atomic import save_npz_atomic

    run = copy_run(run_a, tmp_path)
    ck = run / "checkpoint.npz"
    arrays = dict(np.load(ck))
    meta = json.loads(bytes(arrays["meta"]).decode())
    meta.pop("version")
    if version is not None:
        meta["version"] = version
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    save_npz_atomic(ck, arrays)
    before = {p: (run / p).read_bytes() for p in ("checkpoint.npz", "run.json", "log.jsonl")}
    line = one_line_error(polgs("fit", data / "A", "-o", run, "--resume", "--quiet"), 1, str(ck),
                          f"version {version or 1} checkpoint", "resumes version 2 only")
    assert ("an older polgs" in line) == (version != 3), line
    for p, b in before.items():
        assert (run / p).read_bytes() == b, p


@pytest.mark.parametrize("case", ["no_config", "flat_layout"])
def test_resume_reads_the_checkpoint_config_only(data, run_a, tmp_path, case):
    """--resume takes the config from the checkpoint, never from config.json: a checkpoint of an older polgs
    (no config in it, or the flat config layout) is one error line, even with a good config.json beside it."""
    from polgs.atomic import save_npz_atomic
    from polgs.checkpoint import open_checkpoint

    run = copy_run(run_a, tmp_path)
    ck = run / "checkpoint.npz"
    arrays, meta = open_checkpoint(ck)
    if case == "no_config":
        meta.pop("config")
    else:
        meta["config"] = {"iterations": 4, "lambda_pol": 0.3, "n_init": 500}
    arrays = dict(arrays)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    save_npz_atomic(ck, arrays)
    assert (run / "config.json").is_file()
    needle = "holds no config" if case == "no_config" else "flat layout of an older polgs"
    one_line_error(polgs("fit", data / "A", "-o", run, "--resume", "--quiet"), 1, str(ck), needle)


# ---------------------------------------------------------------------------------- eval (item 3, 9)
def test_eval_writes_strict_json_and_refuses_another_dataset(data, run_a):
    r = polgs("eval", run_a, "--gt", data / "A", "--points", "1000")
    assert r.returncode == 0, r.stderr
    m = strict_json(run_a / "metrics.json")
    assert m["views"] == 4 and 0 <= m["normal_mae_deg"] <= 90
    for other, needle in (("B", "other cameras"), ("C", "other Stokes images"), ("D", "4 views"),
                          ("F", "32x32 images, the dataset's are 40x40")):
        one_line_error(polgs("eval", run_a, "--gt", data / other), 1, "was fitted on another dataset", needle)


def test_eval_refuses_stale_or_foreign_renders(data, run_a, tmp_path):
    run = copy_run(run_a, tmp_path)
    shutil.copy(run / "renders" / "001.exr", run / "renders" / "000.exr")  # a render its fit did not write
    one_line_error(polgs("eval", run, "--gt", data / "A"), 1, "000.exr is not the render its fit wrote")
    (run / "run.json").unlink()
    one_line_error(polgs("eval", run, "--gt", data / "A"), 1, "has no run.json")
    one_line_error(polgs("eval", tmp_path / "nope", "--gt", data / "A"), 1, "no run folder")


def test_eval_into_an_unwritable_place_is_one_line(data, run_a, tmp_path):
    """(Tests run as root, where permissions do not bite: an eval/ that is a file stands for an unwritable run.)"""
    run = copy_run(run_a, tmp_path)
    shutil.rmtree(run / "eval", ignore_errors=True)  # an earlier test may have evaluated run_a
    (run / "eval").write_text("")
    one_line_error(polgs("eval", run, "--gt", data / "A", "--points", "100"), 1, str(run / "eval"))


def test_eval_with_nan_gt_normals_is_refused(data, run_a, tmp_path):
    from polgs.exr import read_exr, write_exr

    gt = tmp_path / "gt"
    shutil.copytree(data / "A", gt)
    ch = read_exr(gt / "normals" / "002.exr")
    ch["N.X"][5, 7] = np.nan
    write_exr(gt / "normals" / "002.exr", ch)
    metrics = run_a / "metrics.json"
    before = metrics.read_bytes() if metrics.exists() else None
    # the changed file fails its recorded SHA-256; unchecked, its NaN is found
    one_line_error(polgs("eval", run_a, "--gt", gt), 1, "normals/002.exr", "is not the file recorded")
    one_line_error(polgs("eval", run_a, "--gt", gt, "--no-verify"), 1, "normals/002.exr", "NaN or inf")
    assert (metrics.read_bytes() if metrics.exists() else None) == before


def test_nan_gt_depth_is_refused_naming_the_file(data, tmp_path):
    from polgs.dataset import DatasetError, load_dataset
    from polgs.exr import read_exr, write_exr

    gt = tmp_path / "gt"
    shutil.copytree(data / "A", gt)
    ch = read_exr(gt / "depth" / "001.exr")
    ch["Z"][3, 3] = np.inf
    write_exr(gt / "depth" / "001.exr", ch)
    with pytest.raises(DatasetError, match=r"depth/001.exr: 1 ground-truth depth values are NaN or inf"):
        load_dataset(gt, verify=False).depth(1)


def test_perfect_s0_gives_null_psnr_in_strict_json(data, run_a, tmp_path):
    """PSNR of an exact s0 is +inf: metrics.json says null (strict JSON), not Infinity."""
    from polgs.dataset import load_dataset
    from polgs.runrecord import render_hashes, write_run_record
    from polgs.exr import read_exr, write_exr

    run = copy_run(run_a, tmp_path)
    ds = load_dataset(data / "A")
    for i, v in enumerate(ds.views):
        p = run / "renders" / f"{v.name}.exr"
        ch = read_exr(p)
        s0 = ds.stokes(i)[0] * ds.mask(i)[..., None]
        ch.update({f"S0.{c}": s0[..., j] for j, c in enumerate("RGB")})
        write_exr(p, ch)
    rec = json.loads((run / "run.json").read_text())
    write_run_record(run, rec["dataset"], render_hashes(run, [v.name for v in ds.views]))
    r = polgs("eval", run, "--gt", data / "A", "--points", "1000")
    assert r.returncode == 0, r.stderr
    m = strict_json(run / "metrics.json")
    assert m["psnr_s0"] is None and all(p["psnr_s0"] is None for p in m["per_view"])


# ------------------------------------------------------------------------------------ convert (item 1)
def test_convert_refuses_a_non_empty_target_and_itself(data, tmp_path):
    from polgs.dataset import load_dataset

    out = tmp_path / "X"
    assert polgs("convert", data / "A", out, "--to", "polgs").returncode == 0
    x = load_dataset(out)  # depth and the GT mesh go along
    assert x.mesh_path.is_file() and (x.depth(1) == load_dataset(data / "A").depth(1)).all()
    one_line_error(polgs("convert", data / "B", out, "--to", "polgs"), 1, str(out), "not empty")
    for to in ("nersp", "pandora"):
        one_line_error(polgs("convert", data / "B", out, "--to", to), 1, "not empty")
    (out / "stale.txt").write_text("x")
    r = polgs("convert", data / "B", out, "--to", "nersp", "--force")
    assert r.returncode == 0, r.stderr
    assert not (out / "stale.txt").exists() and not (out / "dataset.json").exists()
    one_line_error(polgs("convert", data / "A", data / "A", "--to", "polgs", "--force"), 2, "is the input folder")
    assert (data / "A" / "depth").is_dir()
    one_line_error(polgs("convert", data / "A", tmp_path / "Y", "--to", "nersp", "--exposure", "0"), 2, "--exposure")


def test_polsynth_render_refuses_a_folder_it_did_not_write(data, tmp_path):
    from polsynth_helpers import DIFFUSE_PPLASTIC, sphere_scene

    out = tmp_path / "X"
    assert polgs("convert", data / "A", out, "--to", "polgs").returncode == 0
    scene = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    r = subprocess.run([sys.executable, "-m", "polsynth.cli", "render", str(scene), "-o", str(out), "--views", "2",
                        "--width", "16", "--height", "16", "--spp", "1"], capture_output=True, text=True, cwd=ROOT)
    one_line_error(r, 1, str(out), "not a polsynth render")  # the folder, not the command line: 1 as polgs
    assert json.loads((out / "dataset.json").read_text())["views"][0]["name"] == "000"  # untouched


def test_convert_pandora_round_trip_at_width_256(tmp_path):
    """RGBE run-length scanlines at width >= 256 (every real PANDORA image) read back through the CLI."""
    from polgs.dataset import load_dataset

    make_sphere_dataset(tmp_path / "A", n_views=2, size=256)
    assert polgs("convert", tmp_path / "A", tmp_path / "P", "--to", "pandora").returncode == 0
    r = polgs("convert", tmp_path / "P", tmp_path / "Q", "--to", "polgs")
    assert r.returncode == 0, r.stderr
    a, q = load_dataset(tmp_path / "A"), load_dataset(tmp_path / "Q")
    assert (q.width, q.height) == (256, 256)
    sa, sq = a.stokes(1)[0], q.stokes(1)[0]
    m = a.mask(1)
    assert (np.abs(sq - sa)[m] <= 2.0**-7 * sa[m].max(-1, keepdims=True) + 1e-6).all()


# ------------------------------------------------------------------------------- options (item 6, 7)
@pytest.mark.parametrize("flag, value, needle", [
    ("--n-init", "0", "--n-init (model.n_init) must be at least"),
    ("--lambda-dssim", "2", "--lambda-dssim (objective.lambda_dssim) must be at most 1"),
    ("--threads", "-1", "--threads (threads) must be at least 0"),
    ("--densify.stop", "-3", "--densify.stop (densify.stop) must be at least 0"),
    ("--checkpoint-every", "0", "--checkpoint-every"),
    ("--iterations", "-5", "--iterations (iterations) must be at least 0"),
    ("--lr-means", "-1", "--lr-means (optim.lr_means) must be greater than 0"),
    ("--eta", "nan", "--eta"),
    ("--densify.interval", "0", "--densify.interval"),
])
def test_bad_fit_settings_exit_2_before_reading_the_dataset(tmp_path, flag, value, needle):
    r = polgs("fit", tmp_path / "no-dataset", "-o", tmp_path / "run", flag, value)
    one_line_error(r, 2, needle)
    assert not (tmp_path / "run").exists()


def test_usage_version_and_one_view(data, tmp_path):
    one_line_error(polgs("fit"), 2, "required")
    one_line_error(polgs("fit", data / "A", "-o", tmp_path / "r", "--iterations", "x"), 2, "--iterations")
    one_line_error(polgs("fit", data / "A", "-o", tmp_path / "r", "--resume", "--force"), 2, "contradict")
    r = polgs("--version")
    assert r.returncode == 0 and r.stdout.strip().startswith("polgs ")
    one_line_error(polgs("fit", data / "E", "-o", tmp_path / "r", *TINY), 1, "at least 2")


def test_missing_open3d_is_found_before_training(data, tmp_path):
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "open3d.py").write_text("raise ImportError('libusb-1.0.so.0: cannot open shared object file')\n")
    r = polgs("fit", data / "A", "-o", tmp_path / "run", *TINY[:-3], "--mesh", "tsdf", "--quiet",
              env={"PYTHONPATH": str(fake)})
    one_line_error(r, 2, "needs open3d", "--mesh none")
    assert not (tmp_path / "run" / "log.jsonl").exists()


# ------------------------------------------------------------------------------ bad files (item 6, 8)
def _damage(root: Path, case: str) -> str:
    """Damage a copy of dataset A; returns the text the error line must hold."""
    if case == "empty_exr":
        (root / "stokes" / "001.exr").write_bytes(b"")
        return "stokes/001.exr is not a readable EXR image (empty file)"
    if case == "garbage_exr":
        (root / "stokes" / "001.exr").write_bytes(b"v/1\x01" + os.urandom(200))
        return "stokes/001.exr is not a readable EXR image"
    if case == "truncated_exr":
        p = root / "stokes" / "001.exr"
        p.write_bytes(p.read_bytes()[:400])
        return "stokes/001.exr is not a readable EXR image"
    if case == "truncated_png":
        p = root / "masks" / "002.png"
        p.write_bytes(p.read_bytes()[:60])
        return "masks/002.png is not a readable PNG image"
    meta = json.loads((root / "dataset.json").read_text())
    if case == "json_list":
        meta = [meta]
        msg = "dataset.json must hold a JSON object"
    elif case == "bad_width":
        meta["views"][1]["width"] = "abc"
        msg = "dataset.json: view 001: field 'width' must be an integer"
    elif case == "bad_K":
        meta["views"][0]["K"] = [[1, 2], [3]]
        msg = "dataset.json: view 000: field 'K' must be a 3x3 matrix"
    else:
        raise AssertionError(case)
    (root / "dataset.json").write_text(json.dumps(meta))
    return msg


@pytest.mark.parametrize("case", ["empty_exr", "garbage_exr", "truncated_exr", "truncated_png", "json_list",
                                  "bad_width", "bad_K"])
def test_bad_dataset_files_are_one_line_naming_the_file(data, tmp_path, case):
    ds = tmp_path / "ds"
    shutil.copytree(data / "A", ds)
    msg = _damage(ds, case)
    one_line_error(polgs("fit", ds, "-o", tmp_path / "run", *TINY), 1, msg)


def test_full_disk_message_names_the_file_and_the_space_needed(monkeypatch, capsys, tmp_path):
    """ENOSPC cannot be provoked portably in a subprocess; the top level is called in-process instead."""
    import errno

    from polgs import cli

    def full(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "checkpoint.npz"))

    monkeypatch.setattr(cli, "cmd_fit", full)
    monkeypatch.delenv("POLGS_DEBUG", raising=False)
    assert cli.main(["fit", str(tmp_path), "-o", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "checkpoint.npz: No space left on device" in err and "twice its size" in err
