"""Round trip of a mono polarization camera (issue 22): render the blob in a mono variant through the sensor
model (12-bit, shot and read noise) to a 90/45/135/0 mosaic, hand the mosaics to `polgs fit` as a raw layout,
evaluate against the rendered ground truth, and export the one-channel dataset for NeRSP / PANDORA.

As tests/test_roundtrip.py for colour: 64², a short schedule, and the opaque untrained visual hull as the
baseline that training must beat (normals and AoP)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args):
    r = subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def raw_folder_from_dataset(ds: Path, out: Path, **raw_json) -> Path:
    """A raw layout (polgs/interop/raw.py) of a polsynth dataset's `--mosaic` PNGs: raw/<view>.png, its
    cameras.npz, the masks (full resolution: bilinear demosaicing keeps K) and raw.json (12-bit white)."""
    (out / "raw").mkdir(parents=True)
    (out / "mask").mkdir()
    for p in sorted((ds / "mosaic").glob("*.png")):
        shutil.copy(p, out / "raw" / p.name)
        shutil.copy(ds / "masks" / p.name, out / "mask" / p.name)
    shutil.copy(ds / "cameras.npz", out / "cameras.npz")
    (out / "raw.json").write_text(json.dumps({"white_level": 4095, **raw_json}))
    return out


@pytest.fixture(scope="module")
def mono_camera(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mono")
    shutil.copy(ROOT / "scenes" / "blob.xml", tmp / "blob.xml")
    _cli("polsynth.cli", "render", tmp / "blob.xml", "-o", tmp / "ds", "--views", 12, "--width", 64,
         "--height", 64, "--spp", 32, "--variant", "llvm_ad_mono_polarized", "--camera", "sensor", "--mosaic")
    raw_folder_from_dataset(tmp / "ds", tmp / "raw")
    return tmp


def _fit_eval(src, gt, run, iterations, *extra):
    _cli("polgs.cli", "fit", src, "-o", run, "--iterations", iterations, "--n-init", 4000, "--hull-grid", 64,
         "--warmup", min(150, iterations), "--env-resolution", 16, "--mesh-resolution", 128,
         "--densify.start", 50, "--densify.interval", 50, "--quiet", *extra)
    _cli("polgs.cli", "eval", run, "--gt", gt, "--points", 20000)
    return json.loads((run / "metrics.json").read_text())


def test_mono_mosaic_round_trip_beats_the_visual_hull(mono_camera):
    tmp = mono_camera
    from polgs.interop import read_raw

    raw = read_raw(tmp / "raw")
    assert raw.colors == ("Y",) and raw.stokes(0).shape == (4, 64, 64, 1)
    hull = _fit_eval(tmp / "raw", tmp / "ds", tmp / "hull", 0, "--init-opacity", "0.99", "--lobe", "diffuse")
    fit = _fit_eval(tmp / "raw", tmp / "ds", tmp / "fit", 400)
    print(f"hull: MAE {hull['normal_mae_deg']:.2f} AoP {hull['aop_err_deg']:.1f} psnr {hull['psnr_s0']:.2f}; "
          f"fit: MAE {fit['normal_mae_deg']:.2f} AoP {fit['aop_err_deg']:.1f} psnr {fit['psnr_s0']:.2f}")
    log = [json.loads(line) for line in (tmp / "fit" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["loss"] < 0.7 * log[0]["loss"]
    assert fit["normal_mae_deg"] < 0.9 * hull["normal_mae_deg"] and fit["normal_mae_deg"] < 15.0
    assert fit["aop_err_deg"] < hull["aop_err_deg"] - 10 and fit["aop_err_deg"] < 25.0
    assert fit["psnr_s0"] > hull["psnr_s0"] + 3
    # the renders are RGB; the model's grey is what was compared (three near-equal channels)
    from polgs.exr import read_exr

    r = read_exr(tmp / "fit" / "renders" / "0000.exr")
    m = r["A"] > 0.5
    assert np.abs(r["S0.R"] - r["S0.B"])[m].mean() < 0.1 * r["S0.G"][m].mean()


def test_mono_dataset_converts_for_nersp_and_pandora(mono_camera, tmp_path):
    """`polgs convert` of a one-channel dataset: the foreign layouts are RGB, written as three equal channels
    that read back as the mono Stokes."""
    from polgs.dataset import load_dataset
    from polgs.interop import open_any

    ds = load_dataset(mono_camera / "ds")
    for to in ("nersp", "pandora"):
        _cli("polgs.cli", "convert", mono_camera / "ds", tmp_path / to, "--to", to)
        back = open_any(tmp_path / to)
        s, want = back.stokes(0), ds.stokes(0)
        assert s.shape == (4, 64, 64, 3)
        m = ds.mask(0)
        np.testing.assert_array_equal(s[0][..., 0], s[0][..., 2])
        tol = 1e-5 if to == "nersp" else 0.02 * float(want[0][m].max())  # RGBE keeps 8 bits
        np.testing.assert_allclose(s[0][m][:, 0], want[0][m][:, 0], atol=tol)
