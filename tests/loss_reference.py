"""Reference implementations of image losses for the tests, in Dr.Jit: the obviously-correct forms that the
trainer's fused or precomputed ones are checked against (as tests/raster_reference.py for the rasterizer).

`ssim` (five blurs through a self-adjoint `dr.CustomOp`, Dr.Jit's AD) is the reference of
polgs.imageops.ssim_fused; `rgb_loss` the plain (1 - λ) L1 + λ DSSIM; `mask_loss` the official dilated-mask
term that polgs.objective evaluates with the dilation precomputed per view (polgs/views.py);
`depth_to_normal` the normal image of polgs.imageops.normals_from_depth.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from polgs.imageops import SSIM_C1, SSIM_C2, array_module, blur_many, gaussian_window, normals_from_depth, \
    pixel_broadcast, shape3, shifted
from polgs.losses import l1


def _mean(x):
    import drjit as dr

    return dr.mean(x, axis=None)


def _blur_primal(x, H, W, C, taps):
    return blur_many([x], H, W, C, taps)[0]

def _make_blur_op():
    import drjit as dr

    class _SeparableBlur(dr.CustomOp):
        """Zero-padded separable blur with a symmetric kernel: its own adjoint."""

        def eval(self, x, H, W, C, taps):
            self.args = (H, W, C, taps)
            return _blur_primal(x, H, W, C, taps)

        def forward(self):
            self.set_grad_out(_blur_primal(self.grad_in("x"), *self.args))

        def backward(self):
            self.set_grad_in("x", _blur_primal(self.grad_out(), *self.args))

        def name(self):
            return "SeparableBlur"

    return _SeparableBlur

_BLUR_OP = None

def gaussian_blur(img, size: int = 11, sigma: float = 1.5):
    """Zero-padded Gaussian blur of TensorXf [H, W, C] per channel (same shape), differentiable."""
    import drjit as dr

    global _BLUR_OP
    H, W, C = shape3(img, "img")
    taps = tuple(float(t) for t in gaussian_window(size, sigma))
    if _BLUR_OP is None:
        _BLUR_OP = _make_blur_op()
    out = dr.custom(_BLUR_OP, img.array, H, W, C, taps)
    return type(img)(out, shape=(H, W, C))

def ssim(pred, gt, size: int = 11, sigma: float = 1.5):
    """Mean SSIM of two TensorXf [H, W, C] (3DGS definition: Gaussian window, zero padding)."""
    H, W, C = shape3(pred, "pred")
    if tuple(pred.shape) != tuple(gt.shape):
        raise ValueError(f"ssim: shapes differ {pred.shape} vs {gt.shape}")
    T = type(pred)
    x, y = pred.array, gt.array

    def blur(a):
        return gaussian_blur(T(a, shape=(H, W, C)), size, sigma).array

    mu1, mu2 = blur(x), blur(y)
    mu1_sq, mu2_sq, mu12 = mu1 * mu1, mu2 * mu2, mu1 * mu2
    s11 = blur(x * x) - mu1_sq
    s22 = blur(y * y) - mu2_sq
    s12 = blur(x * y) - mu12
    C1, C2 = SSIM_C1, SSIM_C2
    num = (2.0 * mu12 + C1) * (2.0 * s12 + C2)
    den = (mu1_sq + mu2_sq + C1) * (s11 + s22 + C2)
    return _mean(num / den)

def dssim(pred, gt):
    """1 - SSIM (3DGS/PolGS convention; 0 for identical images)."""
    return 1.0 - ssim(pred, gt)

def rgb_loss(pred, gt, lambda_dssim: float = 0.2):
    """(1 - lambda) L1 + lambda (1 - SSIM) on s0 (TensorXf [H, W, 3]), as 3DGS and PolGS."""
    return (1.0 - lambda_dssim) * l1(pred, gt) + lambda_dssim * dssim(pred, gt)

def max_filter(img, size: int = 9):
    """size x size max filter (stride 1, 'same', borders ignore the outside) of TensorXf [H, W, C]; no gradient."""
    import drjit as dr

    H, W, C = shape3(img, "img")
    r = size // 2
    with dr.suspend_grad():
        src = dr.detach(img.array)
        for axis in (1, 0):
            acc = src
            for off in range(-r, r + 1):
                if off == 0:
                    continue
                sh = shifted(src, H, W, C, off if axis == 0 else 0, off if axis == 1 else 0, mode="replicate")
                acc = dr.maximum(acc, sh)
            dr.eval(acc)
            src = acc
    return type(img)(src, shape=(H, W, C))

def mask_loss(opacity, mask, pool: int = 9):
    """mean(opacity * (1 - maxpool_pool(mask))): opacity rendered outside the dilated GT mask.

    opacity, mask: TensorXf [H, W, 1]. Official weight 0.1, pool 9 (MaxPool2d(9, 1, 4)).
    """
    H, W, C = shape3(opacity, "opacity")
    dil = max_filter(mask, pool)
    return _mean(opacity.array * (1.0 - pixel_broadcast(dil, H, W, C)))

def _join3(v, H: int, W: int, like):
    """Array3f [H*W] -> TensorXf [H, W, 3] (type of `like`)."""
    import drjit as dr

    m = array_module(like)
    F = type(like.array)
    out = dr.zeros(F, H * W * 3)
    i3 = dr.arange(m.UInt32, H * W) * 3
    for k in range(3):
        dr.scatter(out, v[k], i3 + k)
    return type(like)(out, shape=(H, W, 3))

def depth_to_normal(depth, K: np.ndarray, mask=None, kind: Literal["z", "distance"] = "z"):
    """Normals [H, W, 3] (OpenCV camera frame, facing the camera) from depth [H, W, 1], differentiable.

    n = normalize(e_u x e_l + e_r x e_u + e_d x e_r + e_l x e_d), e_* = neighbour - centre (replicate
    padding), differences to neighbours outside `mask` [H, W, 1] dropped; 0 outside the mask.
    K: [3, 3] pixel-index intrinsics (polgs.camera); kind: depth is camera z or ray distance.
    """
    H, W, _ = shape3(depth, "depth")
    return _join3(normals_from_depth(depth, K, mask, kind), H, W, depth)
