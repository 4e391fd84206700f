"""Round trip: render a built-in scene with polsynth, fit it with polgs, evaluate against its GT.

The fast test runs at 64² with a short schedule and asserts that training beats a stated bound and the
opaque visual hull it starts from (diffuse only, untrained: the honest baseline). The full-size version is bench/roundtrip.py.
"""

import json
import shutil
from pathlib import Path

import pytest

from roundtrip_helpers import cli, fit_eval_all

ROOT = Path(__file__).resolve().parents[1]
AOP_BOUND = 20.0  # degrees, at 64² / 600 iterations (measured figures beside the assertions)


@pytest.fixture(scope="module")
def blob_small(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("blob")
    shutil.copy(ROOT / "scenes" / "blob.xml", tmp / "blob.xml")
    cli("polsynth.cli", "render", tmp / "blob.xml", "-o", tmp / "ds", "--views", 12, "--width", 64,
        "--height", 64, "--spp", 32)
    return tmp


HULL = ("--init-opacity", "0.99", "--lobe", "diffuse")  # the honest baseline: an opaque visual hull, diffuse only


@pytest.fixture(scope="module")
def blob_fits(blob_small):
    """Every fit of this module, run at once (tests/roundtrip_helpers.py): the untrained hull; the default fit
    and --no-pol, 600 iterations, one thread each (bit-reproducible); the default fit on the mirrored-AoP copy."""
    ds = blob_small / "ds"
    _flip_s2(ds, blob_small / "ds_flip")
    fits = fit_eval_all({
        "hull": (ds, ds, blob_small / "hull", 0, *HULL),
        "pol": (ds, ds, blob_small / "pol", 600, "--threads", "1"),
        "nopol": (ds, ds, blob_small / "nopol", 600, "--threads", "1", "--no-pol"),
        "flipped": (blob_small / "ds_flip", blob_small / "ds_flip", blob_small / "flip", 600, "--threads", "1"),
    })
    for k, m in fits.items():
        print(f"{k}: MAE {m['normal_mae_deg']:.2f} chamfer_rel {m['chamfer_rel']:.4f} psnr {m['psnr_s0']:.2f} "
              f"AoP {m['aop_err_deg']:.1f} flip {m['aop_flip_frac']:.3f}")
    return fits


def test_blob_round_trip_beats_the_visual_hull(blob_fits):
    """Training must beat the opaque visual hull it starts from (diffuse only, no training) in normals,
    appearance and polarization: the honest baseline (the official-style opacity-0.1 seeds with an
    untrained environment are far weaker and would prove little)."""
    hull, fit = blob_fits["hull"], blob_fits["pol"]
    # measured (the default fit of 600 iterations, one thread; both at 0.01 px²): hull MAE 6.03°, chamfer_rel
    # 0.0058, PSNR 16.4, AoP 47.8°; fit MAE 3.66°, chamfer_rel 0.0056, PSNR 28.6, AoP 4.1° (3.68°, 0.0057, 28.3
    # without --occlusion; 4.28°, 4.8° with the opacity regularizer, objective.lambda_opacity 0.01; 4.54°, 6.5°
    # with it at --lambda-pol 0.1; 4.85°, 0.0055 with
    # the band prior at 0.3 px² alone, objective.band_sharp_lowpass none; at 0.3 px²: hull 6.72°, 0.0062;
    # fit 4.38°, 0.0100, and 4.79°, 0.0109 without --lambda-band)
    assert fit["normal_mae_deg"] < 15.0
    assert fit["normal_mae_deg"] < 0.9 * hull["normal_mae_deg"]
    assert fit["chamfer_rel"] < 0.03
    assert fit["psnr_s0"] > hull["psnr_s0"] + 5
    assert fit["aop_err_deg"] < hull["aop_err_deg"] - 10


def test_blob_fit_surface_is_no_worse_than_the_visual_hull(blob_fits):
    """The trained surface is no farther from the GT than the hull it starts from (docs/roundtrip.md "The fit
    at 0.01 px², the prior at 0.3"; at 0.3 px² it was, 0.0100 against 0.0062)."""
    hull, fit = blob_fits["hull"], blob_fits["pol"]
    assert fit["chamfer_rel"] <= hull["chamfer_rel"]  # 0.0056 against 0.0058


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


def test_polarization_pays_and_a_mirrored_aop_is_caught(blob_fits):
    """The default fit (with the polarimetric terms) against --no-pol on the same data and seed, one thread
    each (bit-reproducible): polarization must lower the AoP error and the flip share and must not cost
    normal accuracy. Negative control: on data with s2 negated the AoP cannot be fitted (the error against
    that data stays large), so the AoP bounds test the physics, not the optimizer."""
    pol, nopol, bad = blob_fits["pol"], blob_fits["nopol"], blob_fits["flipped"]
    # measured (one thread each, roughness and occlusion on): default MAE 3.66°, AoP 4.1°, flip 0.026; --no-pol
    # 5.65°, AoP 22.2°, flip 0.216; mirrored data: AoP 28.3° against that data, MAE 16.1° (without occlusion:
    # 3.68°, 4.1°, 0.026 against 5.72°, 22.6°, 0.220; mirrored 29.5°, 15.9°; with the opacity regularizer: 4.28°,
    # 4.8°, 0.033 against 6.31°, 26.7°, 0.271; and --lambda-pol 0.1: 4.54°, 6.5°, 0.053; band prior at 0.3 px²
    # alone: 4.85°, 6.9°, 0.058 against 7.10°, 30.8°, 0.319; at 0.3 px²: 4.38°, 6.6°, 0.051 against 6.81°, 22.3°,
    # 0.208); mirrored data with the opacity regularizer: 31.6°, 18.0°; with it at --lambda-pol 0.1: 36.7°, 17.9°
    assert pol["aop_err_deg"] < AOP_BOUND and bad["aop_err_deg"] > AOP_BOUND
    assert pol["aop_err_deg"] < nopol["aop_err_deg"] - 5.0 and pol["aop_flip_frac"] < 0.5 * nopol["aop_flip_frac"]
    assert pol["normal_mae_deg"] < nopol["normal_mae_deg"] - 1.0


@pytest.mark.slow
def test_blob_full_size_round_trip(tmp_path):
    """bench/roundtrip's blob setting (256², 36 views, 256 spp, default schedule): ~12 minutes on 2 cores.

    Bounds are the measured figures (docs/roundtrip.md) with a margin, not the issue's targets."""
    shutil.copy(ROOT / "scenes" / "blob.xml", tmp_path / "blob.xml")
    cli("polsynth.cli", "render", tmp_path / "blob.xml", "-o", tmp_path / "ds", "--views", 36, "--width", 256,
         "--height", 256, "--spp", 256)
    cli("polgs.cli", "fit", tmp_path / "ds", "-o", tmp_path / "run", "--quiet")
    cli("polgs.cli", "eval", tmp_path / "run", "--gt", tmp_path / "ds")
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["normal_mae_deg"] < 14.0
    assert m["chamfer_rel"] < 0.012
