"""The training objective (polgs.objective.objective): named weighted terms, their sum, the log."""

from __future__ import annotations

import json

import drjit as dr
import pytest

import loss_reference as ref_losses
from polgs import objective as Lo
from fit_settings import settings
from polgs.densify import DensifyConfig
from polgs.fit import Trainer


def _cfg(**kw):
    base = dict(iterations=8, n_init=500, hull_grid=32, warmup=2, env_resolution=8, log_every=1,
                checkpoint_every=100, mesh="none", threads=1,
                lambda_opacity=0.01,  # the official opacity regularizer (off by default): every term on here
                densify=DensifyConfig(start=2, stop=8, interval=1, grad_threshold=0.0, opacity_reset_every=6,
                                         budget_per_pixel=0.0))
    base.update(kw)
    return settings(**base)


def _f(x):
    return float(x.array[0]) if hasattr(x, "array") else float(x[0])


def test_terms_sum_to_the_total_and_follow_the_schedule(sphere, tmp_path, restore_threads):
    tr = Trainer(sphere, tmp_path / "run", *_cfg(), progress=False)
    dv = tr.dev[0]
    with dr.suspend_grad():
        before, t0 = Lo.objective(tr.cfg, 0, tr.render_view(dv, 0), dv, tr.aop_targets[0])
        r = tr.render_view(dv, 5)
        total, terms = Lo.objective(tr.cfg, 5, r, dv, tr.aop_targets[0])
    assert set(t0) == {"rgb", "depth_normal", "curvature", "mask", "opacity"}  # warm-up: no pol, no AoP
    assert set(terms) == set(t0) | {"pol", "aop"}
    assert _f(total) == pytest.approx(sum(_f(v) for v in terms.values()), rel=1e-6)
    # the official mask term, its dilation precomputed per view, equals the reference mask_loss
    m = type(r.raster.alpha)
    H, W = r.raster.alpha.shape
    ref = ref_losses.mask_loss(m(r.raster.alpha.array, shape=(H, W, 1)), m(dv.mask.array, shape=(H, W, 1)))
    assert _f(terms["mask"]) == pytest.approx(tr.cfg.objective.lambda_mask * _f(ref), rel=1e-5, abs=1e-9)
    # weights: a term scales with its weight, and weight 0 leaves it out
    cfg2, _ = _cfg(lambda_pol=2 * tr.cfg.objective.lambda_pol, lambda_curv=0.0)
    with dr.suspend_grad():
        _, t2 = Lo.objective(cfg2, 5, r, dv, tr.aop_targets[0])
    assert "curvature" not in t2
    assert _f(t2["pol"]) == pytest.approx(2 * _f(terms["pol"]), rel=1e-5)


def test_the_log_has_every_term_and_the_density_counts(sphere, tmp_path, restore_threads):
    Trainer(sphere, tmp_path / "run", *_cfg(), progress=False).run()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 8
    last = log[-1]
    for k in ("l_rgb", "l_depth_normal", "l_curvature", "l_mask", "l_opacity", "l_pol", "l_aop"):
        assert k in last, k
    terms = sum(v for k, v in last.items() if k.startswith("l_"))
    assert last["loss"] == pytest.approx(terms, rel=1e-5)
    assert "l_pol" not in log[0]  # before the warm-up
    assert sum(r["cloned"] + r["split"] for r in log) > 0  # densification happened and was logged
    assert sum(r["opacity_resets"] for r in log) == 1  # the reset at iteration 6
