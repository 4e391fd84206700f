"""The visual hull's normals as a prior on each view's silhouette band (objective.lambda_band;
docs/method.md "The silhouette band").

Why: on the pixels within 1.5 px of a view's silhouette the trained surfels render normals that are
1.2–2.5× worse than the untrained visual hull's (docs/roundtrip.md "Where the normals are lost"): those
normals are seen edge-on, so the photometric terms barely constrain them and the blend leans toward the
camera. The hull is cut by that very view's silhouette cone there, so its normals are right where the
fit's are weakest; and it needs nothing but the masks, which every dataset has.

`HullPrior` keeps the seeded hull as opaque surfels (the hull baseline's, `--iterations 0 --init-opacity
0.99`) and renders, once per training view (and per coarse level), the unit normals of the pixels of
the view's mask within `band_px` of its edge (polgs.init_hull.edge_distance), gated by a second, sharp
render where one is asked for (`HullPrior.at`'s sharp_lowpass: objective.band_sharp_lowpass);
`polgs.losses.band_normal_loss` pulls the fit's rendered normals there toward them.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from . import backend
from .init_hull import edge_distance

PRIOR_OPACITY = 0.99
"""The opacity of the hull's surfels when the prior is rendered: the opaque hull of the baseline."""

COVERED_ALPHA = 0.99
AGREE_DEG = 20.0
"""With a sharp second render (`HullPrior.at`'s `sharp_lowpass`), a band pixel takes the sharp render's
normal where that render's alpha reaches COVERED_ALPHA (the hull covers the pixel whole) and its normal is
within AGREE_DEG of the first render's (a single stray edge-on surfel is rejected); elsewhere the first
render's normal stays (docs/roundtrip.md "A coverage-gated sharp prior")."""


def band_weight(mask: np.ndarray, band_px: float) -> np.ndarray:
    """[H, W] float32: 1 on the mask pixels whose centre lies within band_px of the nearest background
    pixel centre, 0 elsewhere."""
    m = np.asarray(mask, bool)
    return (m & (edge_distance(m) <= band_px)).astype(np.float32)


class HullPrior:
    """The band prior of every view a fit trains on: `at(dv, **raster)` -> (weight Float [H*W], unit normals
    Array3f [H*W]), rendered from the hull surfels on first use with the rasterizer settings `raster`
    (polgs.raster.render's lowpass, antialiased, dilation: the fit's) and kept (the views live as long as
    the fit)."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, spacing: float, band_px: float, seed: int = 0):
        from .model import SurfelModel

        self.model = SurfelModel.from_points(points, normals, spacing, opacity=PRIOR_OPACITY, seed=seed)
        self.band_px = float(band_px)
        self._cache: dict[int, tuple] = {}  # id(dv) -> (dv, weight, normals); dv kept so its id stays its own

    def at(self, dv, sharp_lowpass: float | None = None, **raster):
        """sharp_lowpass (px²): the hull is rendered a second time with this dilation, and the band pixels
        that render covers whole (alpha >= COVERED_ALPHA) with a normal within AGREE_DEG of the first
        render's take its normal (docs/method.md "The silhouette band": a sharp render is the better normal
        where it covers, and a partly covered outer ring is the worse one)."""
        hit = self._cache.get(id(dv))
        if hit is None:
            hit = self._cache[id(dv)] = (dv, *self._render(dv, raster, sharp_lowpass))
        return hit[1], hit[2]

    def _normals(self, cam, raster: dict) -> tuple[np.ndarray, np.ndarray]:
        """(blended normals [H*W, 3] float64, alpha [H*W]) of the hull rendered with `raster`."""
        from .raster import render

        m = backend.ad()
        act = self.model.activated()
        with dr.suspend_grad():
            out = render(cam, act.means, act.quats, act.scales, act.opacities,
                         m.TensorXf(dr.ravel(m.ArrayXf(*act.colors)), shape=(self.model.n, 3)), **raster)
        return (np.asarray(out.normal.array, np.float64).reshape(-1, 3),
                np.asarray(out.alpha.array, np.float64).reshape(-1))

    def _render(self, dv, raster: dict, sharp_lowpass: float | None = None):
        m = backend.ad()
        cam = dv.camera
        H, W = cam.height, cam.width
        mask = np.asarray(dv.mask.array, np.float32).reshape(H, W) > 0.5
        w = band_weight(mask, self.band_px).reshape(-1)
        n, _ = self._normals(cam, raster)
        if sharp_lowpass is not None:
            n_sharp, alpha = self._normals(cam, {**raster, "lowpass": sharp_lowpass})
            cos = (n * n_sharp).sum(-1) / np.maximum(np.linalg.norm(n, axis=-1) * np.linalg.norm(n_sharp, axis=-1), 1e-12)
            take = (alpha >= COVERED_ALPHA) & (cos >= np.cos(np.radians(AGREE_DEG)))
            n = np.where(take[:, None], n_sharp, n)
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        w = np.where(length[:, 0] > 1e-6, w, 0.0).astype(np.float32)  # a band pixel the hull misses: no prior
        n = (n / np.maximum(length, 1e-6)).astype(np.float32)
        return m.Float(w), m.Array3f(*(m.Float(np.ascontiguousarray(n[:, k])) for k in range(3)))
