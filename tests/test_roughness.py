"""Learned per-surfel roughness in the trainer: the blended roughness picks the cube map's level."""

from __future__ import annotations

import numpy as np
import pytest

from fit_settings import settings
from polgs.fit import Trainer
from polgs.model import ROUGHNESS_INIT, SurfelModel


def _cfg(**kw):
    base = dict(iterations=6, n_init=500, hull_grid=32, warmup=1, env_resolution=8, log_every=1,
                checkpoint_every=3, mesh="none", roughness=True, threads=1)
    base.update(kw)
    return settings(**base)


def _rough(tr):
    return tr.model.host_activated()["roughness"]


def test_roughness_is_learned_and_steers_the_specular_level(sphere, tmp_path, restore_threads):
    tr = Trainer(sphere, tmp_path / "run", *_cfg(), progress=False)
    np.testing.assert_allclose(_rough(tr), ROUGHNESS_INIT, rtol=1e-5)
    # one shared roughness r: the blended roughness is r wherever the surface covers the pixel, and the
    # specular lobe changes with it
    dv = tr.dev[0]
    spec = {}
    for r in (1e-6, 0.3):
        h = tr.model.to_host()
        h["roughness_logit"][:] = np.log(r / (1 - r))
        tr.model.load_host(h)
        out = tr.render_view(dv, None)
        cov = np.asarray(out.raster.alpha.array) > 0.5
        assert cov.sum() > 50
        np.testing.assert_allclose(np.asarray(out.roughness)[cov], r, rtol=1e-3, atol=1e-5)
        spec[r] = np.asarray(out.specular.array).reshape(-1, 3)[cov]
    assert np.abs(spec[0.3] - spec[1e-6]).max() > 1e-3
    tr.run()
    moved = np.abs(_rough(tr) - 0.3)
    assert moved.max() > 1e-4  # the roughness logits get gradients and move
    # the checkpoint carries the roughness
    tr2 = Trainer(sphere, tmp_path / "run", *_cfg(resume=True), progress=False)
    tr2.load_checkpoint()
    np.testing.assert_array_equal(_rough(tr2), _rough(tr))


def test_without_the_flag_roughness_has_no_effect(sphere, tmp_path, restore_threads):
    tr = Trainer(sphere, tmp_path / "run", *_cfg(roughness=False, iterations=3), progress=False).run()
    np.testing.assert_allclose(_rough(tr), ROUGHNESS_INIT, rtol=1e-5)  # no gradient reached it


def test_models_without_roughness_are_refused():
    m = SurfelModel.from_points(np.zeros((3, 3)), np.tile([0, 0, 1.0], (3, 1)), 0.1)
    np.testing.assert_allclose(m.host_activated()["roughness"], ROUGHNESS_INIT, rtol=1e-5)
    h = m.to_host()
    del h["roughness_logit"]  # a state written before the roughness existed: no default filled in
    with pytest.raises(ValueError, match="the surfel state lacks roughness_logit"):
        SurfelModel(h)
