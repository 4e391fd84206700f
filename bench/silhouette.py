"""Where the masks want a surface of surfels: the silhouette of surfels placed *on* the GT surface.

    python bench/silhouette.py DATASET [--surfels 20000 80000] [--lowpass 0.3 0.05 0.01] [--opacity 0.99]
                                       [--views 6] [--json OUT.json]

Opaque round surfels are sampled evenly on the dataset's GT mesh (area-uniform, face normals, each
standard deviation the mean spacing sqrt(area / N)), then moved by delta pixel footprints along their
normals (a footprint: the median camera distance to the origin / the focal length, the unit of
`polgs eval`'s depth bias) and rendered by polgs.raster into the first `views` views. Per setting it
prints: the mean alpha of the first ring of pixels outside the mask and of the first ring inside it
(delta 0), the silhouette error sum |alpha - mask| per view in pixels at delta 0, and the delta that
minimizes it (the minimum of a 0.25-footprint grid refined by a parabola). A negative best delta means that
a model whose silhouettes match the masks must sit that far *inside* the true surface: the fit's depth
bias (docs/roundtrip.md, "Depth bias: the cause"). Needs the dataset's GT mesh (polsynth datasets have it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

OFFSETS = np.arange(-2.5, 1.01, 0.25)  # footprints along the normal


def surfels_on_mesh(mesh, n: int, seed: int = 0):
    """(points [n', 3], unit outward normals, spacing): n area-uniform points of a trimesh (n' <= n)."""
    import trimesh

    pts, face = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    return pts, mesh.face_normals[face], float(np.sqrt(mesh.area / len(pts)))


def footprint(cameras) -> float:
    """The median over the cameras of (distance of the camera centre to the origin) / focal length (px),
    `polgs eval`'s pixel footprint (polgs/metrics.py) at the object's centre."""
    return float(np.median([np.linalg.norm(c.center) / c.focal_px for c in cameras]))


def silhouette(cameras, masks, points, normals, spacing: float, delta: float, lowpass: float,
               opacity: float = 0.99) -> tuple[float, np.ndarray]:
    """(mean over the views of sum |alpha - mask| in pixels, the alphas [V, H, W]) of opaque round surfels
    at points + delta * normals (world units)."""
    from polgs.contribution import render_constant
    from polgs.rotation import quat_from_normals

    n = len(points)
    surfels = {"means": points + delta * normals, "quats": quat_from_normals(normals),
               "scales": np.full((n, 2), spacing), "opacities": np.full(n, opacity)}
    alphas = np.stack([render_constant(c, surfels, lowpass)[0].alpha.numpy() for c in cameras])
    err = float(np.mean([np.abs(a - mk).sum() for a, mk in zip(alphas, masks)]))
    return err, alphas


def rings(alpha: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(mean alpha on the first pixel ring outside the mask, on the first ring inside it)."""
    from scipy.ndimage import binary_dilation, binary_erosion

    out1 = binary_dilation(mask) & ~mask
    in1 = mask & ~binary_erosion(mask)
    return float(alpha[out1].mean()), float(alpha[in1].mean())


def best_offset(offsets: np.ndarray, errors: np.ndarray) -> float:
    """The minimum of errors over offsets, refined by the parabola through it and its neighbours."""
    k = int(np.argmin(errors))
    if k == 0 or k == len(errors) - 1:
        return float(offsets[k])
    e0, e1, e2 = errors[k - 1], errors[k], errors[k + 1]
    den = e0 - 2 * e1 + e2
    h = offsets[1] - offsets[0]
    return float(offsets[k] + (0.5 * h * (e0 - e2) / den if den > 0 else 0.0))


def measure(cameras, masks, points, normals, spacing: float, lowpass: float, fp: float,
            opacity: float = 0.99, offsets: np.ndarray = OFFSETS) -> dict:
    """The row of one setting: rings and error at delta 0, the error per offset, the best offset (footprints)."""
    errs = []
    for d in offsets:
        e, alphas = silhouette(cameras, masks, points, normals, spacing, d * fp, lowpass, opacity)
        errs.append(e)
        if d == 0:
            r = np.array([rings(a, mk) for a, mk in zip(alphas, masks)]).mean(0)
            at0 = e
    return {"lowpass": lowpass, "surfels": len(points), "spacing_fp": spacing / fp, "opacity": opacity,
            "ring_out": float(r[0]), "ring_in": float(r[1]), "error_px_at_0": at0,
            "errors_px": dict(zip(map(float, offsets), errs)), "best_offset_fp": best_offset(offsets, np.array(errs))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--surfels", type=int, nargs="+", default=[20000, 80000])
    ap.add_argument("--lowpass", type=float, nargs="+", default=[0.3, 0.05, 0.01])
    ap.add_argument("--opacity", type=float, default=0.99)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    import trimesh

    from polgs import backend
    from polgs.dataset import load_dataset

    backend.set_backend("auto")
    ds = load_dataset(a.dataset)
    if ds.mesh_path is None or not ds.mesh_path.is_file():
        print(f"silhouette.py: {a.dataset} has no GT mesh", file=sys.stderr)
        return 2
    idx = range(min(a.views, len(ds.views)))
    cams, masks = [ds.views[i].camera for i in idx], [ds.mask(i) for i in idx]
    fp = footprint(cams)
    mesh = trimesh.load(ds.mesh_path, force="mesh", process=False)
    rows = []
    print("| surfels | spacing (fp) | lowpass (px²) | alpha, ring outside | alpha, ring inside | "
          "sum abs(alpha - mask) at 0 (px/view) | best offset (fp) |")
    print("|---|---|---|---|---|---|---|")
    for n in a.surfels:
        pts, nrm, spacing = surfels_on_mesh(mesh, n)
        for lp in a.lowpass:
            r = measure(cams, masks, pts, nrm, spacing, lp, fp, a.opacity)
            rows.append(r)
            print(f"| {r['surfels']} | {r['spacing_fp']:.2f} | {lp} | {r['ring_out']:.2f} | {r['ring_in']:.2f} | "
                  f"{r['error_px_at_0']:.0f} | {r['best_offset_fp']:+.2f} |", flush=True)
    if a.json:
        a.json.write_text(json.dumps({"dataset": str(a.dataset), "footprint": fp, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
