"""The AoP azimuth loss: the rendered normal against the measured angle of polarization.

Why: the AoP pins the azimuth of the surface normal up to the 90° diffuse/specular ambiguity (and the
180° one, which does not matter for a line). With e(a) = cos a x_m + sin a y_m the 3D direction at angle
a in the pixel's Stokes frame (x_m, y_m: docs/dataset-format.md), light reflected specularly is polarized
perpendicular to the plane of incidence, so the normal lies in the plane spanned by the ray and
e(AoP + 90°): n · e(AoP) = 0; light leaving the body diffusely is polarized in the plane of incidence:
n · e(AoP + 90°) = 0 (docs/method.md, "The polarimetric model and terms beyond the official code"). The loss per pixel is

    specular branch: (n̂ · e)²,   diffuse branch: (n̂ · e⊥)²,   e = e(AoP), e⊥ = e(AoP + 90°),

with branch "min" taking the smaller of the two (ambiguity-aware, as PolGS++'s tangent-space
consistency), "pbrdf" the branch the model predicts (the sign of ρ_d C − ρ_s L_r) and "specular" always
the specular one. Since (n̂·e)² + (n̂·e⊥)² = sin²θ, pixels seen head-on (where the AoP is noise) weigh
little by themselves; on top, each pixel is weighted by a DoP confidence w = min(DoP / 0.1, 1) where the
GT DoP exceeds `dop_min` (0 elsewhere and outside the mask), and the loss is Σ w·err / Σ w.

The GT AoP and DoP are taken from the channel sums of s0, s1, s2 (one AoP per pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from . import backend
from ._xp import safe_normalize
from .camera import stokes_frame

DOP_FULL = 0.1  # DoP at which a pixel's AoP gets full confidence


@dataclass
class AopTarget:
    """One view's azimuth targets on the device: e, e⊥ (Array3f [H*W], world) and weights (Float [H*W])."""

    e: object
    e_perp: object
    weight: object
    weight_sum: float


def target_arrays(s: np.ndarray, mask: np.ndarray, ray_d: np.ndarray, up: np.ndarray,
                  dop_min: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e, e⊥, w) on the host: [H, W, 3], [H, W, 3], [H, W] float64 from Stokes s [3, H, W, C], mask [H, W],
    world ray directions [H, W, 3] and the camera's world up [3]."""
    s0, s1, s2 = (np.asarray(s[k], np.float64).sum(-1) for k in range(3))
    lin = np.hypot(s1, s2)
    dop = np.where(s0 > 1e-8, lin / np.maximum(s0, 1e-8), 0.0)
    a = 0.5 * np.arctan2(s2, s1)
    x_m, y_m = stokes_frame(np.asarray(ray_d, np.float64), np.asarray(up, np.float64))
    ca, sa = np.cos(a)[..., None], np.sin(a)[..., None]
    e = ca * x_m + sa * y_m
    e_perp = -sa * x_m + ca * y_m
    w = np.where(mask & (dop > dop_min), np.minimum(dop / DOP_FULL, 1.0), 0.0)
    return e, e_perp, w


def make_target(view, dop_min: float = 0.02) -> AopTarget:
    """AopTarget of a polgs.views.TrainView (its Stokes images, mask and camera)."""
    m = backend.ad()
    _, d = view.camera.pixel_rays()
    e, ep, w = target_arrays(view.s, view.mask, d, view.camera.up_world, dop_min)

    def vec(x):
        x = x.reshape(-1, 3).astype(np.float32)
        return m.Array3f(*(np.ascontiguousarray(x[:, k]) for k in range(3)))

    return AopTarget(vec(e), vec(ep), m.Float(np.ascontiguousarray(w.reshape(-1).astype(np.float32))),
                     float(w.sum()))


def azimuth_error(n, e, e_perp, branch: str = "min", specular_dominant=None):
    """Per-pixel error (Float [N]) of unit normals n (Array3f [N]) against the AoP directions e, e⊥.

    branch "min" | "specular" | "pbrdf" (then `specular_dominant`, a Bool [N], picks the specular branch)."""
    es = dr.square(dr.dot(n, e))  # zero when the AoP is the specular one
    ed = dr.square(dr.dot(n, e_perp))  # zero when the AoP is the diffuse one
    if branch == "min":
        return dr.minimum(es, ed)
    if branch == "specular":
        return es
    if branch == "pbrdf":
        if specular_dominant is None:
            raise ValueError("azimuth_error: branch 'pbrdf' needs specular_dominant")
        return dr.select(specular_dominant, es, ed)
    raise ValueError(f"unknown AoP branch {branch!r} (min, specular, pbrdf)")


def azimuth_loss(normal, target: AopTarget, branch: str = "min", specular_dominant=None):
    """Σ w · azimuth_error / Σ w for a rendered normal (Array3f [H*W], any length; normalized here)."""
    if target.weight_sum <= 0:
        return dr.zeros(type(target.weight), 1)
    err = azimuth_error(safe_normalize(normal), target.e, target.e_perp, branch, specular_dominant)
    return dr.sum(err * target.weight, axis=None) / target.weight_sum
