"""A fit that diverges stops with the likely cause named (docs/guarantees.md, "The limits it
enforces").

Divergence is a non-finite loss (polgs.fit's step reads the loss every step) or surfels far outside the
scene: a mean farther than FAR × the scene's extent (views.scene_extent, the camera rig's radius) from its
centre. The surfels are looked at where the training loop logs (every --log-every iterations), so the check
adds no host read per step. The cause named is, in order: Stokes values far outside what PolGS is built
for (s0 of order 1: the data's scale, not the learning rate), a learning rate far above its default (that
flag), else the learning rates in general.
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from .config import FitConfig, flag

FAR = 10.0  # surfels this many scene extents from the centre have left every view
S0_USUAL = 1e3  # |Stokes| above this in the masks: the data's scale is off (PolGS expects s0 of order 1)
S0_TINY = 1e-6  # a masked s0 whose largest value is below this carries no signal
LR_FACTOR = 10.0  # a learning rate this many times its default is named as the cause


def data_scale(views) -> float:
    """The largest |s0|, |s1|, |s2| inside the views' masks (host arrays; inf when one is not finite)."""
    top = 0.0
    for v in views:
        vals = np.abs(np.asarray(v.s[:3])[:, v.mask])
        if vals.size:
            top = max(top, float(vals.max()) if np.isfinite(vals).all() else math.inf)
    return top


def likely_cause(cfg: FitConfig, views) -> str:
    """Why a fit of `views` with `cfg` most likely diverged, as the end of an error line."""
    top = data_scale(views)
    if not top <= S0_USUAL:
        return (f"the dataset's Stokes values reach {top:.3g} inside the masks (PolGS expects s0 of order 1), so "
                "the data's scale is the likely cause, not the learning rate: rescale the dataset's Stokes")
    if top < S0_TINY:
        return (f"the dataset's Stokes values are at most {top:.3g} inside the masks (PolGS expects s0 of order "
                "1): rescale the dataset's Stokes")
    default, lrs = FitConfig().optim, cfg.optim
    high = [(getattr(lrs, f) / getattr(default, f), f) for f in (f.name for f in fields(lrs))
            if getattr(default, f) > 0 and getattr(lrs, f) > LR_FACTOR * getattr(default, f)]
    if high:
        ratio, f = max(high)
        return (f"{flag(f)} {getattr(lrs, f):g} is {ratio:.3g}x its default {getattr(default, f):g}: "
                "the learning rate is the likely cause; lower it")
    return "the data looks in range (s0 of order 1): try a lower --lr-means"


def diverged(cfg: FitConfig, views, what: str, it: int) -> str:
    """The error line of a fit that diverged at iteration `it` (`what` happened)."""
    return f"training diverged at iteration {it}: {what}; {likely_cause(cfg, views)}"


def check_surfels(cfg: FitConfig, views, means: np.ndarray, centre: np.ndarray, extent: float, it: int
                  ) -> str | None:
    """The error line when the surfel means [N, 3] have diverged (not finite, or one farther than
    FAR × extent from the scene's centre), else None."""
    if not np.isfinite(means).all():
        return diverged(cfg, views, "surfel positions became NaN/inf", it)
    if len(means):
        far = float(np.linalg.norm(means - centre, axis=1).max()) / extent
        if far > FAR:
            return diverged(cfg, views, f"surfels left the scene (one is {far:.3g}x the scene's extent from its "
                            f"centre, the limit {FAR:g}x)", it)
    return None


def check(trainer, it: int) -> str | None:
    """check_surfels on a polgs.fit.Trainer after iteration `it`, and the error line when any other surfel
    group is not finite (one host read of the surfels; training renders without the rasterizer's NaN test,
    and a NaN surfel that projects nowhere leaves the loss finite)."""
    host = trainer.model.to_host()
    if (why := check_surfels(trainer.cfg, trainer.views, host["means"], trainer.centre, trainer.extent, it)):
        return why
    bad = [k for k, a in host.items() if not np.isfinite(a).all()]
    return diverged(trainer.cfg, trainer.views, f"surfel {', '.join(bad)} became NaN/inf", it) if bad else None
