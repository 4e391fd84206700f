"""The loss terms of the PolGS objective, differentiable in Dr.Jit (images are TensorXf [H, W, C]).

Why: the solver needs the photometric, polarimetric and geometric terms of PolGS as small,
separately tested functions, all in Dr.Jit so a training step never leaves the JIT. Each loss
returns a Dr.Jit Float of width 1 (read it with `float(loss[0])`). The image operations under them
(shifts, blurs, the fused SSIM) are in polgs/imageops.py; polgs/objective.py weights and sums the terms
of one step; the test references (`ssim`, `rgb_loss`, `mask_loss`, `depth_to_normal`, ...) are in
tests/loss_reference.py.

What the official PolGS train.py does (read, not copied), per term, with its weight and warm-up
(FitConfig holds the weights, `polgs.objective.objective` sums the terms of one step):

| term | code | weight | active | here |
| --- | --- | --- | --- | --- |
| rgb | 0.8 L1 + 0.2 (1 - SSIM) on s0 | 1 | always | `l1` and `imageops.ssim_fused` in `objective.windowed_losses` (D-SSIM = 1 - SSIM, 3DGS's convention, not (1 - SSIM)/2) |
| Stokes | L1(s1) + L1(s2), mean over all pixels | `stokes_l` 0.1 in run.bash (arguments default 0, the paper 1; docs/conventions.md, "The official PolGS code") | iteration > 1000 (`initial_iterations`) | `stokes_loss` |
| mask | mean(opacity (1 - maxpool9(mask))) | 0.1 | always | `objective` (the dilation precomputed per view; reference `mask_loss` in tests/loss_reference.py) |
| depth-normal | mean(1 - n . n(depth)) | (0.01 + 0.1 it/N) * 5 | always, ramps up | `depth_normal_loss` |
| curvature | mean(L1 of the 4-neighbour Laplacian of n) | 0.005 | always | `curvature_loss` |
| opacity | mean(exp(-20 (a - 0.5)^2) w(a)) over Gaussians | 0.01 | always | `opacity_loss` |

Before iteration 1000 the official rgb term compares the *diffuse* rasterized colour (no specular,
no cube map) with s0; afterwards it compares C + L_r (pbrdf's s0). That stage switch is the
renderer's business (Trainer.shade_view); `objective` applies the warm-up to L_pol and the AoP term.

Differences between the official code and this module (the paper names the terms but does not
spell out these details):
- Stokes: the official ground truth s1/s2 are composited with the (random, per-iteration)
  background colour outside the mask, like s0, although a background has no polarization; and
  the loss is a plain mean over all pixels. `masked_l1` restricts it to the mask instead;
  `denominator="all"` keeps the official normalization (sum over the mask / all elements), so the
  official weights still apply, `denominator="mask"` is the mean over masked elements.
- depth-normal and curvature: the official mean over all H*W pixels also counts masked-out pixels
  (as constant 1 for depth-normal); `denominator="all"` gives the same gradients (the official
  value differs by a constant), `denominator="mask"` the mean over valid pixels.
- depth-normal: the official normal from depth is the normalized sum of the four cross products
  of the neighbour differences (up, left, down, right; replicate padding; differences to masked
  neighbours dropped); `imageops.normals_from_depth` does the same in the OpenCV camera frame, from
  z-depth (or from ray distance). Their validity mask is opacity > 1e-5 (`visibility_mask`).
- SSIM: 11x11 Gaussian window, sigma 1.5, zero padding, C1 = 0.01^2, C2 = 0.03^2, mean over all
  pixels and channels, exactly as 3DGS. The blur is a separable Dr.Jit gather kernel wrapped in
  a `dr.CustomOp` whose backward is the same blur (a symmetric zero-padded blur is self-adjoint),
  so the backward pass needs no scatter-adds (tests/loss_reference.py `ssim`). The trainer uses
  `imageops.ssim_fused` (the target's blurs cached per view, a hand-written backward: docs/method.md,
  "Fused SSIM"), checked against that reference.
"""

from __future__ import annotations

from typing import Literal

import drjit as dr
import numpy as np

from ._xp import TINY, safe_normalize
from .imageops import mask_flat, normal_field, normals_from_depth, pixel_broadcast, shape3, shifted, vshift

Denominator = Literal["all", "mask"]


def _mean(x):
    return dr.mean(x, axis=None)


# ---------------------------------------------------------------------------------- simple terms
def l1(pred, gt):
    """mean |pred - gt| over all elements; pred, gt TensorXf of equal shape."""
    if tuple(pred.shape) != tuple(gt.shape):
        raise ValueError(f"l1: shapes differ {pred.shape} vs {gt.shape}")
    return _mean(dr.abs(pred.array - gt.array))

def masked_l1(pred, gt, mask=None, denominator: Denominator = "all"):
    """L1 of pred - gt (TensorXf [H, W, C]) restricted to mask [H, W, 1|C] (values in [0, 1]).

    denominator "all": sum(mask |d|) / (H W C) (official normalization); "mask": / sum(mask) C.
    """
    H, W, C = shape3(pred, "pred")
    if tuple(pred.shape) != tuple(gt.shape):
        raise ValueError(f"masked_l1: shapes differ {pred.shape} vs {gt.shape}")
    d = dr.abs(pred.array - gt.array)
    if mask is None:
        return _mean(d)
    w = pixel_broadcast(mask, H, W, C)
    if denominator == "all":
        return _mean(d * w)
    return dr.sum(d * w, axis=None) / dr.maximum(dr.sum(w, axis=None), TINY)

def stokes_loss(s1, s2, gt_s1, gt_s2, mask=None, denominator: Denominator = "all"):
    """L_pol = L1(s1) + L1(s2) on the object mask (TensorXf [H, W, 3], mask [H, W, 1])."""
    return masked_l1(s1, gt_s1, mask, denominator) + masked_l1(s2, gt_s2, mask, denominator)

def normalized_stokes_loss(s1, s2, gt_s1, gt_s2, gt_s0, mask, s0_floor: float = 0.02):
    """L_pol on the DoP scale: Σ_mask (|s1 - g1| + |s2 - g2|) / max(g0, floor), / (#mask pixels · C).

    On objects whose polarized parts are ~1/30 of s0 the plain L1 is noise in the total; dividing by the
    GT s0 compares s1/s0, s2/s0 (DoP cos 2·AoP, DoP sin 2·AoP) without the 0/0 of a predicted s0 near zero.
    All TensorXf [H, W, 3] except mask [H, W, 1]."""
    H, W, C = shape3(s1, "s1")
    w = pixel_broadcast(mask, H, W, C) / dr.maximum(gt_s0.array, s0_floor)
    d = dr.abs(s1.array - gt_s1.array) + dr.abs(s2.array - gt_s2.array)
    return dr.sum(d * w, axis=None) / dr.maximum(dr.sum(pixel_broadcast(mask, H, W, C), axis=None), 1.0)

def alpha_bce(alpha, mask, eps: float = 1e-4):
    """Binary cross-entropy of the rendered alpha (Float [H*W]) against the undilated GT mask (Float [H*W]),
    mean over pixels: unlike the dilated mask term it also empties the narrow gaps between thin parts."""
    a = dr.clip(alpha, eps, 1.0 - eps)
    return -_mean(mask * dr.log(a) + (1.0 - mask) * dr.log(1.0 - a))

def visibility_mask(opacity, threshold: float = 1e-5):
    """Detached {0, 1} mask [H, W, 1] of pixels with rendered opacity > threshold (official 1e-5)."""
    a = dr.detach(opacity.array)
    return type(opacity)(dr.select(a > threshold, 1.0, 0.0), shape=tuple(opacity.shape))


# -------------------------------------------------------------------------------- geometry terms
def depth_normal_loss(
    depth,  # TensorXf [H, W, 1], camera z (or ray distance with kind="distance")
    normal,  # TensorXf [H, W, 3], rendered normal (camera frame, or world with world_to_camera)
    K: np.ndarray,  # [3, 3]
    mask=None,  # TensorXf [H, W, 1] validity (official: visibility_mask(opacity))
    world_to_camera: np.ndarray | None = None,  # [3, 3] or [4, 4]: rotate world normals to camera
    kind: Literal["z", "distance"] = "z",
    denominator: Denominator = "all",
):
    """Depth-normal consistency: sum over valid pixels of (1 - n . n_depth), / H W or / #valid."""
    H, W, _ = shape3(depth, "depth")
    nd = normals_from_depth(depth, K, mask, kind)
    n = normal_field(normal, world_to_camera)
    mf = mask_flat(mask, H, W, depth)
    err = (1.0 - dr.dot(n, nd)) * mf
    if denominator == "all":
        return _mean(err)
    return dr.sum(err, axis=None) / dr.maximum(dr.sum(mf, axis=None), TINY)

def curvature_loss(normal, mask=None, world_to_camera=None, denominator: Denominator = "all"):
    """mean over pixels of |sum of the 4 neighbour differences of n|_1 (official 'normal2curv').

    normal: TensorXf [H, W, 3] (normalized here), mask [H, W, 1]; replicate padding at borders.
    """
    H, W, _ = shape3(normal, "normal")
    n = normal_field(normal, world_to_camera)
    mf = mask_flat(mask, H, W, normal)
    c = n * mf
    lap = None
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        e = (vshift(n, H, W, dy, dx) - c) * shifted(mf, H, W, 1, dy, dx, "replicate")
        lap = e if lap is None else lap + e
    lap = lap * mf
    err = dr.abs(lap[0]) + dr.abs(lap[1]) + dr.abs(lap[2])
    if denominator == "all":
        return _mean(err)
    return dr.sum(err, axis=None) / dr.maximum(dr.sum(mf, axis=None), TINY)

def opacity_loss(opacity):
    """Per-Gaussian opacity regularizer of the official code: mean(exp(-20 (a - 0.5)^2) w(a)).

    opacity: Float [N] (activated). w = 1 on (0.2, 0.8], 0.01 on (0.01, 0.2] and (0.8, 0.99], else 0:
    pushes mid opacities to 0 or 1. Official weight 0.01.
    """
    a = opacity
    w = dr.select((a > 0.2) & (a <= 0.8), 1.0, dr.select(((a > 0.01) & (a <= 0.2)) | ((a > 0.8) & (a <= 0.99)), 0.01, 0.0))
    return _mean(dr.exp(-20.0 * (a - 0.5) * (a - 0.5)) * w)


def opacity_entropy_loss(opacity, eps: float = 1e-6):
    """mean over surfels of the binary entropy -(a ln a + (1 - a) ln(1 - a)) of the opacities a (Float [N],
    activated, clamped to [eps, 1 - eps]). Its gradient ln((1 - a) / a) pushes every opacity below ½ toward
    0 and every one above toward 1, so a stack of translucent layers that the photometric terms need to
    sum to an opaque surface concentrates onto fewer, opaque surfels (docs/roundtrip.md, "Depth bias")."""
    a = dr.clip(opacity, eps, 1.0 - eps)
    return _mean(-(a * dr.log(a) + (1.0 - a) * dr.log(1.0 - a)))


def depth_distortion_loss(alpha, depth, depth2, focal):
    """2DGS's depth distortion in its squared form, in pixel footprints²: per pixel
    sum_ij w_i w_j (z_i - z_j)² / 2 = alpha depth2 - depth² (alpha = sum w, depth = sum w z, depth2 =
    sum w z², the rasterizer's outputs, flat Float [H*W]), divided by the squared pixel footprint
    (z̄ / focal)² at the pixel's expected depth z̄ = depth / alpha (detached), mean over all pixels. Zero
    when every ray's weight sits at one depth; a stack of translucent layers spread over k footprints
    costs ~alpha² k² / 4 (docs/roundtrip.md, "Depth bias")."""
    zbar = dr.detach(depth / dr.maximum(alpha, 1e-4))
    var = dr.maximum(alpha * depth2 - depth * depth, 0.0)
    return _mean(var * (focal * focal) / dr.maximum(zbar * zbar, 1e-4))


def band_normal_loss(normal, prior, weight):
    """mean over all pixels of weight |n| (1 - n̂ · prior), |n| detached: the rendered normal n (Array3f
    [H*W], blended, of length up to the pixel's alpha; n̂ its direction) turned toward a unit prior normal
    (Array3f [H*W]) where weight (Float [H*W]) is set (polgs.hullprior: the visual hull's normals on the
    silhouette band). The detached length keeps the gradient on n at most weight (that of 1 - n̂ · prior
    alone grows as 1/|n| on a barely covered pixel), and the loss cannot fall by uncovering the pixel; an
    uncovered pixel (n = 0) costs nothing."""
    return _mean(weight * dr.detach(dr.norm(normal)) * (1.0 - dr.dot(safe_normalize(normal), prior)))
