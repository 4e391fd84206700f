"""The knobs of the depth-bias probes (docs/roundtrip.md, "Depth bias"): the rasterizer's low-pass
dilation reaches the projected covariance and the fit; the opacity-entropy term reaches the objective."""

from __future__ import annotations

import numpy as np
import pytest

from polgs import backend as B
from polgs.raster import LOWPASS, render


def _one_surfel(lowpass):
    from polgs.camera import Camera

    m = B.ad()
    cam = Camera(K=np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]), w2c=np.eye(4), width=32, height=32)
    one = lambda v: m.Float(np.array([v], np.float32))  # noqa: E731
    out = render(cam, m.Array3f(one(0.1), one(-0.05), one(2.0)), m.Array4f(one(0.9), one(0.3), one(0.1), one(0.0)),
                 m.Array2f(one(0.03), one(0.05)), one(0.8), m.TensorXf(np.zeros((1, 3), np.float32)), lowpass=lowpass)
    c = out.meta.projected.conic
    Q = np.array([[c.x[0], c.y[0]], [c.y[0], c.z[0]]], np.float64)
    return np.linalg.inv(Q), out


def test_lowpass_is_the_covariance_dilation():
    """Σ2D(a) - Σ2D(b) = (a - b) I: the argument is the px² on the projected covariance's diagonal, the
    default is 3DGS's 0.3, and a smaller one gives a smaller footprint (less alpha summed over the image)."""
    assert LOWPASS == 0.3
    s3, o3 = _one_surfel(0.3)
    s0, o0 = _one_surfel(0.05)
    np.testing.assert_allclose(s3 - s0, 0.25 * np.eye(2), atol=2e-4)
    assert float(np.asarray(o3.alpha.array).sum()) > float(np.asarray(o0.alpha.array).sum())


def test_fit_config_carries_the_lowpass_and_the_entropy_term():
    from polgs.config import FitConfig, validate

    with pytest.raises(ValueError, match="raster_lowpass|raster-lowpass"):
        validate(FitConfig(raster_lowpass=0.0))
    with pytest.raises(ValueError, match="opacity_entropy|opacity-entropy"):
        validate(FitConfig(lambda_opacity_entropy=-1.0))
    validate(FitConfig(raster_lowpass=0.05, lambda_opacity_entropy=0.01))


def test_the_trainer_renders_with_the_configured_lowpass(sphere, tmp_path):
    """Trainer.render_view passes FitConfig.raster_lowpass to the rasterizer: the same initial surfels
    cover less of the image with a smaller dilation."""
    import drjit as dr

    from polgs.config import FitConfig
    from polgs.fit import Trainer

    cover = []
    for lp in (0.3, 0.05):
        cfg = FitConfig(iterations=1, n_init=300, hull_grid=32, env_resolution=8, raster_lowpass=lp)
        tr = Trainer(sphere, tmp_path / f"run{lp}", cfg, progress=False)
        with dr.suspend_grad():
            cover.append(float(np.asarray(tr.render_view(tr.dev[0], 0).raster.alpha.array).sum()))
    assert cover[0] > cover[1] > 0
