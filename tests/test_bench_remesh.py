"""bench/remesh.py re-meshes a run from its renders with each depth they carry and scores the meshes as
`polgs eval` does: the row of the run's own mesh depth is its metrics.json's Chamfer, the other depths give
other meshes, and bad input is one line."""

import json

import pytest

from bench_scripts import load, sphere_dataset
from cli_runner import run_main

FLAGS = ["--iterations", "6", "--threads", "1", "--n-init", "300", "--hull-grid", "32", "--mesh-resolution", "32"]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    from polgs.api import evaluate, fit
    from polgs.cli import _parse
    from polgs.dataset import load_dataset

    ds = sphere_dataset(tmp_path_factory, "sphere-remesh")
    run = tmp_path_factory.mktemp("remesh") / "fit"
    args = _parse("fit", [str(ds), "-o", str(run), *FLAGS])
    fit(ds, run, args.config, args.run)
    evaluate(run, load_dataset(ds))
    return ds, run


def test_the_runs_own_depth_scores_its_metrics_chamfer(fitted):
    ds, run = fitted
    bench = load("remesh")
    res = bench.remesh(run, ds, n_points=100_000)
    m = json.loads((run / "metrics.json").read_text())
    assert set(res) == set(bench.DEPTHS)
    # mesh.ply stores float32 vertices, the re-mesh scores float64 ones: the same mesh up to that rounding
    assert res["front_depth"]["chamfer_rel"] == pytest.approx(m["chamfer_rel"], rel=1e-4)
    assert res["front_depth"]["chamfer_protocol"] == m["chamfer_protocol"]
    assert res["depth"]["chamfer_rel"] != pytest.approx(m["chamfer_rel"], rel=1e-4)  # another depth, another mesh
    # the run's own alpha (outputs.mesh_alpha 0.5) reproduces it; fainter pixels fused: another mesh
    own = bench.remesh(run, ds, depths=("front_depth",), n_points=100_000, alpha=0.5)["front_depth"]
    faint = bench.remesh(run, ds, depths=("front_depth",), n_points=100_000, alpha=0.02)["front_depth"]
    assert own["chamfer_rel"] == res["front_depth"]["chamfer_rel"]
    assert faint["chamfer_rel"] != pytest.approx(own["chamfer_rel"], rel=1e-4)
    # ... and is the mesh a fit with that outputs.mesh_alpha writes (the same training, one thread)
    from polgs.api import evaluate, fit
    from polgs.cli import _parse
    from polgs.dataset import load_dataset

    run2 = run.parent / "fit-faint"
    args = _parse("fit", [str(ds), "-o", str(run2), *FLAGS, "--set", "outputs.mesh_alpha=0.02"])
    fit(ds, run2, args.config, args.run)
    evaluate(run2, load_dataset(ds))
    assert json.loads((run2 / "config.json").read_text())["outputs"]["mesh_alpha"] == 0.02
    assert json.loads((run2 / "metrics.json").read_text())["chamfer_rel"] == pytest.approx(faint["chamfer_rel"], rel=1e-4)


def test_the_cli_prints_a_row_per_depth_and_refuses_bad_input(fitted, tmp_path):
    ds, run = fitted
    main = load("remesh").main
    r = run_main(main, [str(run), str(ds), "--depths", "front_depth,median_depth"], prog="bench/remesh.py")
    assert r.returncode == 0, r.stderr
    assert [ln.split()[0] for ln in r.stdout.splitlines()[1:]] == ["front_depth", "median_depth"]
    r = run_main(main, [str(run), str(ds), "--depths", "front"], prog="bench/remesh.py")
    assert r.returncode == 2 and "--depths: unknown front" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_main(main, [str(run), str(ds), "--alpha", "1.5"], prog="bench/remesh.py")
    assert r.returncode == 2 and "--alpha:" in r.stderr and "must be less than 1" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_main(main, [str(run), str(ds), "--resolution", "2"], prog="bench/remesh.py")
    assert r.returncode == 2 and "--resolution:" in r.stderr and "must be at least 8" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_main(main, [str(tmp_path), str(ds)], prog="bench/remesh.py")
    assert r.returncode == 2 and "config.json: missing" in r.stderr and len(r.stderr.strip().splitlines()) == 1
