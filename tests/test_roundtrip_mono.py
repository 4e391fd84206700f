"""Round trip of a mono polarization camera (issue 22): render the blob in a mono variant through the sensor
model (12-bit, shot and read noise) to a 90/45/135/0 mosaic; fit the noise-free one-channel Stokes and the
mosaics (handed to `polgs fit` as a raw layout), evaluate against the rendered ground truth, and export the
one-channel dataset for NeRSP / PANDORA.

As tests/test_roundtrip.py for colour: 64², a short schedule, and the opaque untrained visual hull as the
baseline that training must beat (normals and AoP)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from roundtrip_helpers import cli, fit_eval_all

ROOT = Path(__file__).resolve().parents[1]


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


def ideal_dataset_from_sensor(ds_root: Path, out: Path) -> Path:
    """A one-channel polgs dataset of a sensor dataset's noise-free `stokes_ideal` (same views, masks, GT)."""
    from polgs.dataset import MONO, DatasetWriter, load_dataset
    from polgs.exr import read_exr

    ds = load_dataset(ds_root)
    w = DatasetWriter(out, colors=MONO)
    for i, v in enumerate(ds.views):
        ch = read_exr(ds_root / "stokes_ideal" / f"{v.name}.exr")
        w.write_view(v.name, v.camera, np.stack([ch[f"S{k}.Y"] for k in range(4)])[..., None], ds.mask(i),
                     ds.normal(i), ds.depth(i))
    shutil.copy(ds.mesh_path, out / "mesh.ply")
    w.finalize([v.name for v in ds.views], {"material": ds.meta.get("material", {}), "mesh": "mesh.ply"})
    return out


@pytest.fixture(scope="module")
def mono_camera(tmp_path_factory):
    """The blob through a mono camera at 64²: the sensor dataset (ds), its mosaics as a raw folder (raw) and
    its noise-free Stokes as a one-channel dataset (ideal)."""
    tmp = tmp_path_factory.mktemp("mono")
    shutil.copy(ROOT / "scenes" / "blob.xml", tmp / "blob.xml")
    cli("polsynth.cli", "render", tmp / "blob.xml", "-o", tmp / "ds", "--views", 12, "--width", 64,
         "--height", 64, "--spp", 32, "--variant", "llvm_ad_mono_polarized", "--camera", "sensor", "--mosaic")
    raw_folder_from_dataset(tmp / "ds", tmp / "raw")
    ideal_dataset_from_sensor(tmp / "ds", tmp / "ideal")
    return tmp


def _line(name, m):
    return f"{name}: MAE {m['normal_mae_deg']:.2f} AoP {m['aop_err_deg']:.1f} psnr {m['psnr_s0']:.2f}"


def test_mono_round_trip_beats_the_visual_hull(mono_camera):
    """One-channel data through fit and eval: the noise-free mono Stokes must be fitted as well as colour
    (tests/test_roundtrip.py's bounds), and the camera's 12-bit mosaics, read as a raw layout with the guided
    demosaic, must still beat the hull in AoP and s0 against the ideal Stokes (normals bounded: at 64² the
    mosaic's AoP error, ~19° per pixel before fitting (docs/interop.md), costs normal accuracy)."""
    tmp = mono_camera
    from polgs.interop import read_raw

    raw = read_raw(tmp / "raw")
    assert raw.colors == ("Y",) and raw.stokes(0).shape == (4, 64, 64, 1)
    fits = fit_eval_all({  # at once, one thread each (tests/roundtrip_helpers.py)
        "hull": (tmp / "ideal", tmp / "ideal", tmp / "hull", 0, "--init-opacity", "0.99", "--lobe", "diffuse"),
        "fit": (tmp / "ideal", tmp / "ideal", tmp / "fit", 400, "--threads", "1"),
        "cam": (tmp / "raw", tmp / "ideal", tmp / "cam", 400, "--threads", "1", "--demosaic", "guided"),
    })
    hull, fit, cam = fits["hull"], fits["fit"], fits["cam"]
    print(_line("hull", hull), _line("fit", fit), _line("mosaic", cam), sep="\n")
    # measured (one thread each, 0.01 px², today's defaults, --occlusion on): hull MAE 6.03°, AoP 50°, PSNR 15.7;
    # ideal mono fit MAE 4.07°, AoP 4.8°, PSNR 27.1; mosaic fit MAE 10.8°, AoP 20.4° against the ideal Stokes, PSNR
    # 20.6 (without occlusion: fit 4.09°, 4.7°, 27.6; mosaic 10.7°, 20.6°; with the opacity regularizer: fit
    # 4.64°, 5.5°; mosaic 11.2°, 21.5°; and --lambda-pol 0.1: fit 4.88°, 7.2°; mosaic 11.7°, 27.3°; the band prior
    # at 0.3 px² alone: fit 5.30°, mosaic 12.4°; at 0.3 px²: hull 6.72°; fit 4.47°, 7.4°; mosaic 11.0°, 23.1°: at
    # 64² the sharp splats cost normals, docs/roundtrip.md)
    assert fit["normal_mae_deg"] < 0.9 * hull["normal_mae_deg"] and fit["normal_mae_deg"] < 15.0
    assert fit["aop_err_deg"] < 15.0 and fit["psnr_s0"] > hull["psnr_s0"] + 5
    assert cam["aop_err_deg"] < hull["aop_err_deg"] - 10 and cam["aop_err_deg"] < 32.0
    assert cam["psnr_s0"] > hull["psnr_s0"] + 2 and cam["normal_mae_deg"] < 18.0
    # the renders are RGB; the model's grey is what eval compared: the three channels stay close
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
        cli("polgs.cli", "convert", mono_camera / "ds", tmp_path / to, "--to", to)
        back = open_any(tmp_path / to)
        s, want = back.stokes(0), ds.stokes(0)
        assert s.shape == (4, 64, 64, 3)
        m = ds.mask(0)
        np.testing.assert_array_equal(s[0][..., 0], s[0][..., 2])
        tol = 1e-5 if to == "nersp" else 0.02 * float(want[0][m].max())  # RGBE keeps 8 bits
        np.testing.assert_allclose(s[0][m][:, 0], want[0][m][:, 0], atol=tol)
