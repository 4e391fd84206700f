"""How good is the silhouette band's hull prior: its normals against the dataset's GT normals on the band.

    python bench/band_prior.py DATASET [DATASET ...] [--band-px 1.5] [--json OUT.json]

For each dataset the visual hull is carved and seeded as `polgs fit` does (its defaults, seed 0), and the
band prior (polgs/hullprior.py, docs/method.md "The silhouette band") is rendered into every view three
ways: at objective.band_lowpass's 0.3 px² alone, at 0.01 px² alone, and gated (the 0.3 px² render, with
the 0.01 px² render's normal where that render covers the pixel whole and agrees within AGREE_DEG:
objective.band_sharp_lowpass 0.01, the default). Per way it prints the mean angular error (°) over the band
pixels the prior covers and the share of them off by more than 45°. No training: seconds per dataset.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WAYS = {"0.3 px²": dict(band_lowpass=0.3, band_sharp_lowpass=None),
        "0.01 px²": dict(band_lowpass=0.01, band_sharp_lowpass=None),
        "gated": dict(band_lowpass=0.3, band_sharp_lowpass=0.01)}


def prior_errors(dataset, band_px: float = 1.5) -> dict[str, dict[str, float]]:
    """way -> {"mean_deg", "over_45", "covered"} of the band prior on every view of `dataset` (a Dataset)."""
    from polgs.config import FitConfig, RunSettings, replace
    from polgs.fit import Trainer
    from polgs.hullprior import band_weight
    from polgs.metrics import angular_error_deg

    out = {}
    for way, kw in WAYS.items():
        cfg = replace(FitConfig(), iterations=0, band_px=band_px, **kw)
        with tempfile.TemporaryDirectory() as tmp:
            t = Trainer(dataset, Path(tmp) / "run", cfg, RunSettings(threads=1), progress=False)
            errs, n_band = [], 0
            for i, dv in enumerate(t.dev):
                weight, prior = t.band_prior(dv)
                H, W = dv.camera.height, dv.camera.width
                band = band_weight(t.views[i].mask, band_px).reshape(-1) > 0
                sel = band & (np.asarray(weight) > 0)
                n = np.stack([np.asarray(prior[k]) for k in range(3)], 1)
                errs.append(angular_error_deg(n, dataset.normal(i).reshape(H * W, 3))[sel])
                n_band += int(band.sum())
        e = np.concatenate(errs)
        out[way] = {"mean_deg": float(e.mean()), "over_45": float((e > 45).mean()), "covered": len(e) / n_band}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="+", type=Path)
    ap.add_argument("--band-px", type=float, default=1.5)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    from polgs.dataset import load_dataset

    rows = {}
    print("| dataset | " + " | ".join(f"{w}: mean (°), > 45°" for w in WAYS) + " |")
    print("|---|" + "---|" * len(WAYS))
    for d in a.datasets:
        r = rows[str(d)] = prior_errors(load_dataset(d), a.band_px)
        print(f"| {d.name} | " + " | ".join(f"{r[w]['mean_deg']:.2f}, {100 * r[w]['over_45']:.1f} %" for w in WAYS)
              + " |", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
