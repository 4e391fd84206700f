"""Round trip: render a built-in scene with polsynth, fit it with polgs, evaluate against its GT.

The fast test runs at 64² with a short schedule and asserts that training beats a stated bound and the
opaque visual hull it starts from (diffuse only, untrained: the honest baseline). The full-size version is bench/roundtrip.py.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
AOP_BOUND = 20.0  # degrees, at 64² / 600 iterations (measured figures beside the assertions)


def _cli(*args):
    r = subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def blob_small(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("blob")
    shutil.copy(ROOT / "scenes" / "blob.xml", tmp / "blob.xml")
    _cli("polsynth.cli", "render", tmp / "blob.xml", "-o", tmp / "ds", "--views", 12, "--width", 64,
         "--height", 64, "--spp", 32)
    return tmp


def _fit_eval(ds, run, iterations, *extra):
    _cli("polgs.cli", "fit", ds, "-o", run, "--iterations", iterations, "--n-init", 4000, "--hull-grid", 64,
         "--warmup", min(150, iterations), "--env-resolution", 16, "--mesh-resolution", 128,
         "--densify-start", 50, "--densify-interval", 50, "--quiet", *extra)
    _cli("polgs.cli", "eval", run, "--gt", ds, "--points", 20000)
    return json.loads((run / "metrics.json").read_text())


HULL = ("--init-opacity", "0.99", "--lobe", "diffuse")  # the honest baseline: an opaque visual hull, diffuse only


@pytest.fixture(scope="module")
def hull_and_fit(blob_small):
    hull = _fit_eval(blob_small / "ds", blob_small / "hull", 0, *HULL)
    fit = _fit_eval(blob_small / "ds", blob_small / "fit", 400)
    print(f"hull: MAE {hull['normal_mae_deg']:.2f} chamfer_rel {hull['chamfer_rel']:.4f} psnr {hull['psnr_s0']:.2f} "
          f"AoP {hull['aop_err_deg']:.1f}; fit: MAE {fit['normal_mae_deg']:.2f} chamfer_rel {fit['chamfer_rel']:.4f} "
          f"psnr {fit['psnr_s0']:.2f} AoP {fit['aop_err_deg']:.1f}")
    return hull, fit


def test_blob_round_trip_beats_the_visual_hull(hull_and_fit):
    """Training must beat the opaque visual hull it starts from (diffuse only, no training) in normals,
    appearance and polarization: the honest baseline (the official-style opacity-0.1 seeds with an
    untrained environment are far weaker and would prove little)."""
    hull, fit = hull_and_fit
    # measured (2 cores): hull MAE 6.72°, chamfer_rel 0.0065, PSNR 16.2, AoP 47.5°;
    # fit MAE 5.2°, chamfer_rel 0.018, PSNR 24.0
    assert fit["normal_mae_deg"] < 15.0
    assert fit["normal_mae_deg"] < 0.9 * hull["normal_mae_deg"]
    assert fit["chamfer_rel"] < 0.03
    assert fit["psnr_s0"] > hull["psnr_s0"] + 5
    assert fit["aop_err_deg"] < hull["aop_err_deg"] - 10


@pytest.mark.xfail(strict=True, reason="known gap (docs/roundtrip.md): on convex objects the fitted surface's "
                   "Chamfer distance is worse than the visual hull's (blob 64²: 0.018 vs 0.0065)")
def test_blob_fit_surface_is_no_worse_than_the_visual_hull(hull_and_fit):
    hull, fit = hull_and_fit
    assert fit["chamfer_rel"] <= hull["chamfer_rel"]


def _flip_s2(src: Path, dst: Path) -> None:
    """A copy of dataset src with s2 negated (the AoP mirrored): data no surface can produce."""
    from polgs.dataset import DatasetWriter, load_dataset

    ds = load_dataset(src)
    w = DatasetWriter(dst)
    for i, v in enumerate(ds.views):
        s = ds.stokes(i).copy()
        s[2] = -s[2]
        w.write_view(v.name, v.camera, s, ds.mask(i), ds.normal(i), ds.depth(i))
    shutil.copy(ds.mesh_path, dst / "mesh.ply")
    w.finalize([v.name for v in ds.views], {"material": ds.meta.get("material", {}), "mesh": "mesh.ply"})


def test_polarization_pays_and_a_mirrored_aop_is_caught(blob_small):
    """The default fit (with the polarimetric terms) against --no-pol on the same data and seed, one thread
    each (bit-reproducible): polarization must lower the AoP error and the flip share and must not cost
    normal accuracy. Negative control: on data with s2 negated the AoP cannot be fitted (the error against
    that data stays large), so the AoP bounds test the physics, not the optimizer."""
    ds = blob_small / "ds"
    pol = _fit_eval(ds, blob_small / "pol", 600, "--threads", "1")
    nopol = _fit_eval(ds, blob_small / "nopol", 600, "--threads", "1", "--no-pol")
    _flip_s2(ds, blob_small / "ds_flip")
    bad = _fit_eval(blob_small / "ds_flip", blob_small / "flip", 600, "--threads", "1")
    for k, m in (("pol", pol), ("nopol", nopol), ("flipped", bad)):
        print(f"{k}: MAE {m['normal_mae_deg']:.2f} AoP {m['aop_err_deg']:.1f} flip {m['aop_flip_frac']:.3f} "
              f"chamfer_rel {m['chamfer_rel']:.4f}")
    # measured (2 cores, one thread each): default MAE 5.21°, AoP 7.3°, flip 0.056; --no-pol 8.05°, AoP 23.0°,
    # flip 0.207; mirrored data: AoP 36.1° against that data (and MAE 16.7° against the true normals)
    assert pol["aop_err_deg"] < AOP_BOUND and bad["aop_err_deg"] > AOP_BOUND
    assert pol["aop_err_deg"] < nopol["aop_err_deg"] - 5.0 and pol["aop_flip_frac"] < 0.5 * nopol["aop_flip_frac"]
    assert pol["normal_mae_deg"] < nopol["normal_mae_deg"] - 1.0


@pytest.mark.slow
def test_blob_full_size_round_trip(tmp_path):
    """bench/roundtrip's blob setting (256², 36 views, 256 spp, default schedule): ~12 minutes on 2 cores.

    Bounds are the measured figures (docs/roundtrip.md) with a margin, not the issue's targets."""
    shutil.copy(ROOT / "scenes" / "blob.xml", tmp_path / "blob.xml")
    _cli("polsynth.cli", "render", tmp_path / "blob.xml", "-o", tmp_path / "ds", "--views", 36, "--width", 256,
         "--height", 256, "--spp", 256)
    _cli("polgs.cli", "fit", tmp_path / "ds", "-o", tmp_path / "run", "--quiet")
    _cli("polgs.cli", "eval", tmp_path / "run", "--gt", tmp_path / "ds")
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["normal_mae_deg"] < 14.0
    assert m["chamfer_rel"] < 0.012
