"""AoP error of each demosaicing method of polgs.interop.raw against the ideal Stokes of a known scene
(docs/interop.md, "Raw polarization-camera frames"). Deterministic (fixed seed); no timing.

Scene (analytic, no renderer): a diffuse dielectric sphere (radius 0.4 of the image, normal from the
sphere; s0 = albedo (0.2 + 0.6 n_z) with an 8-pixel checker albedo 0.35 / 0.65, so intensity edges cross
the polarization field, or a uniform albedo 0.5 (edges at the silhouette only); diffuse Fresnel DoP for η = 1.5, low: at most ~0.15, ~0.02 over the centre; AoP
the image azimuth of the normal) on an unpolarized background s0 = 0.3. Camera: polsynth's sensor model
(12-bit, 10000 e- full well, exposure = full well, 2 e- read noise), its mosaic, back to radiance.
Error: |ΔAoP| (degrees, 180° periodic) over the sphere's pixels with ideal DoP > 0.02, median and mean;
'bin' is compared with the ideal Stokes averaged over each 2x2 cell.

    python bench/demosaic.py [--size 128] [--seed 0] [--dataset DS]

DS: a rendered mono sensor dataset, e.g. the one of tests/test_roundtrip_mono.py:
    polsynth render scenes/blob.xml -o DS --views 12 --width 64 --height 64 --spp 32 \
        --variant llvm_ad_mono_polarized --camera sensor --mosaic
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from polgs.fresnel import rho_d_cos  # noqa: E402
from polgs.interop.raw import DEMOSAIC_METHODS, mosaic, raw_to_stokes  # noqa: E402
from polgs.stokes import angle_diff, aop, dop  # noqa: E402


def sphere_scene(size: int = 128, eta: float = 1.5, checker: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(ideal Stokes [4, H, W, 1], sphere mask [H, W]) of the scene above."""
    v, u = np.mgrid[0:size, 0:size] + 0.5
    x, y = (u - size / 2) / (0.4 * size), -(v - size / 2) / (0.4 * size)  # y up
    r2 = x * x + y * y
    m = r2 < 1.0
    nz = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    albedo = np.where(((u // 8 + v // 8) % 2) == 0, 0.35, 0.65) if checker else 0.5
    s0 = np.where(m, albedo * (0.2 + 0.6 * nz), 0.3)
    p = np.where(m, rho_d_cos(nz, eta), 0.0)
    phi = np.arctan2(y, x)
    s = np.stack([s0, s0 * p * np.cos(2 * phi), s0 * p * np.sin(2 * phi), np.zeros_like(s0)])
    return s[..., None].astype(np.float64), m


def aop_errors(size: int = 128, seed: int = 0, checker: bool = True) -> dict[str, dict[str, float]]:
    """{method: {"median_deg", "mean_deg", "pixels"}} for every method of DEMOSAIC_METHODS."""
    from polsynth.sensor import SensorModel, simulate

    ideal, m = sphere_scene(size, checker=checker)
    model = SensorModel()
    dn, _ = simulate(ideal.astype(np.float32), model, np.random.default_rng(seed))
    raw = model.to_radiance(mosaic(dn))
    out = {}
    for method in DEMOSAIC_METHODS:
        s = raw_to_stokes(raw, method=method)[..., 0]
        g, mm = ideal[..., 0], m
        if method == "bin":
            g = g.reshape(4, size // 2, 2, size // 2, 2).mean((2, 4))
            mm = m.reshape(size // 2, 2, size // 2, 2).all((1, 3))
        sel = mm & (dop(g[0], g[1], g[2]) > 0.02)
        err = np.abs(np.degrees(angle_diff(aop(s[1], s[2]), aop(g[1], g[2]))))[sel]
        out[method] = {"median_deg": float(np.median(err)), "mean_deg": float(err.mean()), "pixels": int(sel.sum())}
    return out


def dataset_errors(root: str | Path) -> dict[str, dict[str, float]]:
    """The same errors on a `polsynth render --camera sensor --mosaic` dataset of a mono variant: each
    method on its mosaics (12-bit codes / 4095, as the sensor model's default exposure makes them radiance)
    against its noise-free `stokes_ideal`, over the mask with ideal DoP > 0.02; 'sensor' is the per-pixel
    four-image Stokes polsynth stored (no mosaic: the noise floor)."""
    from polgs.dataset import load_dataset
    from polgs.exr import read_exr

    ds = load_dataset(root)
    errs: dict[str, list] = {m: [] for m in (*DEMOSAIC_METHODS, "sensor")}
    for i, v in enumerate(ds.views):
        ch = read_exr(Path(root) / "stokes_ideal" / f"{v.name}.exr")
        g = np.stack([ch[f"S{k}.Y"] for k in range(3)]).astype(np.float64)
        m = ds.mask(i)
        raw = ds.png(i, "mosaic").astype(np.float64) / 4095
        for method in errs:
            s = ds.stokes(i)[..., 0] if method == "sensor" else raw_to_stokes(raw, method=method)[..., 0]
            gg, mm = g, m
            if method == "bin":
                H, W = m.shape
                gg = g.reshape(3, H // 2, 2, W // 2, 2).mean((2, 4))
                mm = m.reshape(H // 2, 2, W // 2, 2).all((1, 3))
            sel = mm & (dop(gg[0], gg[1], gg[2]) > 0.02)
            errs[method].append(np.abs(np.degrees(angle_diff(aop(s[1], s[2]), aop(gg[1], gg[2]))))[sel])
    return {k: {"median_deg": float(np.median(np.concatenate(e))), "mean_deg": float(np.concatenate(e).mean()),
                "pixels": int(sum(len(x) for x in e))} for k, e in errs.items()}


def _print(res: dict) -> None:
    for k, v in res.items():
        print(f"  {k:9s} median {v['median_deg']:5.2f}°  mean {v['mean_deg']:5.2f}°  ({v['pixels']} px)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dataset", default=None, help="also measure a mono polsynth --camera sensor --mosaic dataset")
    a = ap.parse_args()
    for checker in (True, False):
        print("sphere, checker albedo" if checker else "sphere, uniform albedo")
        _print(aop_errors(a.size, a.seed, checker))
    if a.dataset:
        print(a.dataset)
        _print(dataset_errors(a.dataset))


if __name__ == "__main__":
    main()
