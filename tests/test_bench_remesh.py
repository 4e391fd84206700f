"""bench/remesh.py re-meshes a run from its renders with each depth they carry and scores the meshes as
`polgs eval` does: the row of the run's own mesh depth is its metrics.json's Chamfer, the other depths give
other meshes, and bad input is one line.

Everything runs in child processes: in this pytest process a fit, eval and re-mesh left Mitsuba's bundled
OpenEXR thread pool unable to read an EXR afterwards (tests/test_interop_outputs.py's scene load hung in
IlmThread's semaphore; not understood yet), so this file keeps its work out of the shared worker."""

import json
import subprocess
import sys

import pytest

from bench_scripts import ROOT, sphere_dataset

FLAGS = ["--iterations", "6", "--threads", "1", "--n-init", "300", "--hull-grid", "32", "--mesh-resolution", "32"]


def _py(*args, check=True):
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert not check or r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    ds = sphere_dataset(tmp_path_factory, "sphere-remesh")
    run = tmp_path_factory.mktemp("remesh") / "fit"
    _py("-m", "polgs.cli", "fit", str(ds), "-o", str(run), *FLAGS)
    _py("-m", "polgs.cli", "eval", str(run), "--gt", str(ds))
    return ds, run


def test_the_runs_own_depth_scores_its_metrics_chamfer(fitted, tmp_path):
    ds, run = fitted
    r = _py("bench/remesh.py", str(run), str(ds), "--json", str(tmp_path / "r.json"))
    res = json.loads((tmp_path / "r.json").read_text())
    m = json.loads((run / "metrics.json").read_text())
    assert set(res) == {"depth", "median_depth", "front_depth", "first_depth"}
    # mesh.ply stores float32 vertices, the re-mesh scores float64 ones: the same mesh up to that rounding
    assert res["front_depth"]["chamfer_rel"] == pytest.approx(m["chamfer_rel"], rel=1e-4)
    assert res["front_depth"]["chamfer_protocol"] == m["chamfer_protocol"]
    assert res["depth"]["chamfer_rel"] != pytest.approx(m["chamfer_rel"], rel=1e-4)  # another depth, another mesh
    assert [ln.split()[0] for ln in r.stdout.splitlines()[1:]] == list(res)  # a printed row per depth


def test_bad_input_is_one_line(fitted, tmp_path):
    ds, run = fitted
    r = _py("bench/remesh.py", str(run), str(ds), "--depths", "front", check=False)
    assert r.returncode == 2 and "--depths: unknown front" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _py("bench/remesh.py", str(tmp_path), str(ds), check=False)
    assert r.returncode == 2 and "config.json: missing" in r.stderr and len(r.stderr.strip().splitlines()) == 1
