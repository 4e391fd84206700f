"""The honest baseline's pieces: --init-opacity seeds the hull's opacity, --lobe diffuse has no specular lobe."""

from __future__ import annotations

import drjit as dr
import numpy as np
import pytest

from polgs.config import validate
from fit_settings import settings
from polgs.fit import Trainer


def _cfg(**kw):
    return settings(**dict(dict(iterations=2, n_init=500, hull_grid=32, warmup=1, env_resolution=8,
                                 mesh="none"), **kw))


def test_init_opacity_and_the_diffuse_lobe(sphere, tmp_path):
    tr = Trainer(sphere, tmp_path / "a", *_cfg(init_opacity=0.99, lobe="diffuse"), progress=False)
    np.testing.assert_allclose(tr.model.host_activated()["opacities"], 0.99, rtol=1e-5)
    r = tr.render_view(tr.dev[0], None)  # None: everything on, as the outputs are rendered
    assert float(dr.max(dr.abs(r.specular.array))[0]) == 0.0  # no specular lobe at all
    np.testing.assert_allclose(np.asarray(r.s0.array), np.asarray(r.diffuse.array), rtol=1e-6)
    cov = np.asarray(r.raster.alpha.array) > 0.5
    assert cov.mean() > 0.1  # the opaque hull covers the object
    tr2 = Trainer(sphere, tmp_path / "b", *_cfg(), progress=False)
    np.testing.assert_allclose(tr2.model.host_activated()["opacities"], 0.1, rtol=1e-5)  # official default
    assert float(dr.max(tr2.render_view(tr2.dev[0], None).specular.array)[0]) > 0.0


@pytest.mark.parametrize("bad", [0.0, 1.5, -0.1])
def test_init_opacity_is_validated(bad):
    with pytest.raises(ValueError, match="--init-opacity"):
        validate(_cfg(init_opacity=bad)[0])
