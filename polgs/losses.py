"""Image-space losses of the PolGS objective, differentiable in Dr.Jit (images are TensorXf [H, W, C]).

Why: the solver needs the photometric, polarimetric and geometric terms of PolGS as small,
separately tested functions, all in Dr.Jit so a training step never leaves the JIT. Each loss
returns a Dr.Jit Float of width 1 (read it with `float(loss[0])`).

What the official PolGS train.py does (read, not copied), per term, with its weight and warm-up
(FitConfig holds the weights, `objective` sums the terms of one step):

| term | code | weight | active | here |
| --- | --- | --- | --- | --- |
| rgb | 0.8 L1 + 0.2 (1 - SSIM) on s0 | 1 | always | `rgb_loss` (`dssim` = 1 - SSIM, 3DGS's convention, not (1 - SSIM)/2) |
| Stokes | L1(s1) + L1(s2), mean over all pixels | `stokes_l` 0.1 in run.bash (arguments default 0, the paper 1; docs/conventions.md, "The official PolGS code") | iteration > 1000 (`initial_iterations`) | `stokes_loss` |
| mask | mean(opacity (1 - maxpool9(mask))) | 0.1 | always | `mask_loss` |
| depth-normal | mean(1 - n . n(depth)) | (0.01 + 0.1 it/N) * 5 | always, ramps up | `depth_normal_loss` |
| curvature | mean(L1 of the 4-neighbour Laplacian of n) | 0.005 | always | `curvature_loss` |
| opacity | mean(exp(-20 (a - 0.5)^2) w(a)) over Gaussians | 0.01 | always | `opacity_loss` |

Before iteration 1000 the official rgb term compares the *diffuse* rasterized colour (no specular,
no cube map) with s0; afterwards it compares C + L_r (pbrdf's s0). That stage switch is the
renderer's business (Trainer.render_view); `objective` applies the warm-up to L_pol and the AoP term.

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
  neighbours dropped); `depth_to_normal` does the same in the OpenCV camera frame, from z-depth
  (or from ray distance). Their validity mask is opacity > 1e-5 (`visibility_mask`).
- SSIM: 11x11 Gaussian window, sigma 1.5, zero padding, C1 = 0.01^2, C2 = 0.03^2, mean over all
  pixels and channels, exactly as 3DGS. The blur is a separable Dr.Jit gather kernel wrapped in
  a `dr.CustomOp` whose backward is the same blur (a symmetric zero-padded blur is self-adjoint),
  so the backward pass needs no scatter-adds. The trainer uses `ssim_fused` (the target's blurs cached
  per view, a hand-written backward: docs/method.md, "Fused SSIM"); `ssim` is its reference.
"""

from __future__ import annotations

import importlib
from typing import Literal

import numpy as np

Denominator = Literal["all", "mask"]
_TINY = 1e-12


# ------------------------------------------------------------------------------------ plumbing
def _mod(x):
    return importlib.import_module(type(x).__module__)


def _shape3(t, name: str) -> tuple[int, int, int]:
    if len(t.shape) != 3:
        raise ValueError(f"{name} must be a tensor [H, W, C], got shape {t.shape}")
    return t.shape  # type: ignore[return-value]


def _float_type(t):
    m = _mod(t)
    return m.Float64 if "64" in type(t).__name__ else m.Float


def _coords(m, H: int, W: int, C: int):
    """Per-element (flat index, x, y) as Int32 arrays for an [H, W, C] image."""
    import drjit as dr

    idx = dr.arange(m.Int32, H * W * C)
    x = (idx // C) % W
    y = idx // (C * W)
    return idx, x, y


def _shifted(src, H, W, C, dy: int, dx: int, mode: Literal["zero", "replicate"] = "zero"):
    """src [H*W*C] flat, value at (y + dy, x + dx); zero (or the clamped border value) outside."""
    import drjit as dr

    m = _mod(src)
    idx, x, y = _coords(m, H, W, C)
    xs, ys = x + dx, y + dy
    if mode == "replicate":
        xs = dr.clip(xs, 0, W - 1)
        ys = dr.clip(ys, 0, H - 1)
        valid = True
    else:
        valid = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    c = idx % C
    j = (ys * W + xs) * C + c
    return dr.gather(type(src), src, m.UInt32(dr.maximum(j, 0)), valid)


def _pixel_broadcast(mask, H, W, C):
    """mask TensorXf [H, W, 1] or [H, W, C] -> flat [H*W*C]."""
    import drjit as dr

    if mask.shape[0] != H or mask.shape[1] != W or mask.shape[2] not in (1, C):
        raise ValueError(f"mask shape {mask.shape} does not fit an image [{H}, {W}, {C}]")
    if mask.shape[2] == C:
        return mask.array
    m = _mod(mask)
    idx = dr.arange(m.UInt32, H * W * C)
    return dr.gather(type(mask.array), mask.array, idx // C)


def _mean(x):
    import drjit as dr

    return dr.mean(x, axis=None)


# ---------------------------------------------------------------------------------- simple terms
def l1(pred, gt):
    """mean |pred - gt| over all elements; pred, gt TensorXf of equal shape."""
    import drjit as dr

    if tuple(pred.shape) != tuple(gt.shape):
        raise ValueError(f"l1: shapes differ {pred.shape} vs {gt.shape}")
    return _mean(dr.abs(pred.array - gt.array))


def masked_l1(pred, gt, mask=None, denominator: Denominator = "all"):
    """L1 of pred - gt (TensorXf [H, W, C]) restricted to mask [H, W, 1|C] (values in [0, 1]).

    denominator "all": sum(mask |d|) / (H W C) (official normalization); "mask": / sum(mask) C.
    """
    import drjit as dr

    H, W, C = _shape3(pred, "pred")
    if tuple(pred.shape) != tuple(gt.shape):
        raise ValueError(f"masked_l1: shapes differ {pred.shape} vs {gt.shape}")
    d = dr.abs(pred.array - gt.array)
    if mask is None:
        return _mean(d)
    w = _pixel_broadcast(mask, H, W, C)
    if denominator == "all":
        return _mean(d * w)
    return dr.sum(d * w, axis=None) / dr.maximum(dr.sum(w, axis=None), _TINY)


def stokes_loss(s1, s2, gt_s1, gt_s2, mask=None, denominator: Denominator = "all"):
    """L_pol = L1(s1) + L1(s2) on the object mask (TensorXf [H, W, 3], mask [H, W, 1])."""
    return masked_l1(s1, gt_s1, mask, denominator) + masked_l1(s2, gt_s2, mask, denominator)


def normalized_stokes_loss(s1, s2, gt_s1, gt_s2, gt_s0, mask, s0_floor: float = 0.02):
    """L_pol on the DoP scale: Σ_mask (|s1 - g1| + |s2 - g2|) / max(g0, floor), / (#mask pixels · C).

    On objects whose polarized parts are ~1/30 of s0 the plain L1 is noise in the total; dividing by the
    GT s0 compares s1/s0, s2/s0 (DoP cos 2·AoP, DoP sin 2·AoP) without the 0/0 of a predicted s0 near zero.
    All TensorXf [H, W, 3] except mask [H, W, 1]."""
    import drjit as dr

    H, W, C = _shape3(s1, "s1")
    w = _pixel_broadcast(mask, H, W, C) / dr.maximum(gt_s0.array, s0_floor)
    d = dr.abs(s1.array - gt_s1.array) + dr.abs(s2.array - gt_s2.array)
    return dr.sum(d * w, axis=None) / dr.maximum(dr.sum(_pixel_broadcast(mask, H, W, C), axis=None), 1.0)


def alpha_bce(alpha, mask, eps: float = 1e-4):
    """Binary cross-entropy of the rendered alpha (Float [H*W]) against the undilated GT mask (Float [H*W]),
    mean over pixels: unlike the dilated mask term it also empties the narrow gaps between thin parts."""
    import drjit as dr

    a = dr.clip(alpha, eps, 1.0 - eps)
    return -_mean(mask * dr.log(a) + (1.0 - mask) * dr.log(1.0 - a))


# ------------------------------------------------------------------------------------------ SSIM
def gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    """Normalized 1-D Gaussian taps [size] (float64), centred, as 3DGS's `gaussian()`."""
    x = np.arange(size) - size // 2
    g = np.exp(-(x**2) / (2.0 * sigma**2))
    return g / g.sum()


def _blur_pass(src, H, W, C, taps, axis: int):
    r = len(taps) // 2
    acc = None
    for k, w in enumerate(taps):
        off = k - r
        sh = _shifted(src, H, W, C, off if axis == 0 else 0, off if axis == 1 else 0)
        acc = sh * float(w) if acc is None else acc + sh * float(w)
    return acc


def _blur_many(srcs, H, W, C, taps):
    """Zero-padded separable blur of several flat [H*W*C] arrays: one kernel per pass for all of them
    (the vertical pass is left unevaluated, to fuse with what uses it)."""
    import drjit as dr

    hs = [_blur_pass(s, H, W, C, taps, axis=1) for s in srcs]
    dr.eval(*hs)
    return [_blur_pass(h, H, W, C, taps, axis=0) for h in hs]


_SSIM_C1, _SSIM_C2 = 0.01**2, 0.03**2  # 3DGS's SSIM constants


def _blur_primal(x, H, W, C, taps):
    return _blur_many([x], H, W, C, taps)[0]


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
    H, W, C = _shape3(img, "img")
    taps = tuple(float(t) for t in gaussian_window(size, sigma))
    if _BLUR_OP is None:
        _BLUR_OP = _make_blur_op()
    out = dr.custom(_BLUR_OP, img.array, H, W, C, taps)
    return type(img)(out, shape=(H, W, C))


def ssim(pred, gt, size: int = 11, sigma: float = 1.5):
    """Mean SSIM of two TensorXf [H, W, C] (3DGS definition: Gaussian window, zero padding)."""
    H, W, C = _shape3(pred, "pred")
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
    C1, C2 = _SSIM_C1, _SSIM_C2
    num = (2.0 * mu12 + C1) * (2.0 * s12 + C2)
    den = (mu1_sq + mu2_sq + C1) * (s11 + s22 + C2)
    return _mean(num / den)


def dssim(pred, gt):
    """1 - SSIM (3DGS/PolGS convention; 0 for identical images)."""
    return 1.0 - ssim(pred, gt)


# Fused SSIM against a fixed target. `ssim` above is the obviously-correct form (five blurs, Dr.Jit's AD
# through them); the trainer's target never changes, so its two blurs are computed once per view
# (`SSIMTarget`) and the prediction's three blurs run as one kernel per pass, with a backward written
# out (docs/method.md, "Fused SSIM"): with S the SSIM map of mu1 = B x, e11 = B x^2, e12 = B (x y),
# dL/dx = B(g dS/dmu1) + 2 x B(g dS/de11) + y B(g dS/de12), B self-adjoint. tests/test_losses.py
# compares value and gradients with `ssim`.
class SSIMTarget:
    """A fixed SSIM target image y (TensorXf [H, W, C]) with its blurred mean and second moment."""

    def __init__(self, gt, size: int = 11, sigma: float = 1.5):
        import drjit as dr

        self.H, self.W, self.C = _shape3(gt, "gt")
        self.taps = tuple(float(t) for t in gaussian_window(size, sigma))
        y = dr.detach(gt.array)
        self.y = y
        self.mu, self.e2 = _blur_many([y, y * y], self.H, self.W, self.C, self.taps)
        dr.eval(self.mu, self.e2)


def _make_fused_ssim_op():
    import drjit as dr

    class _FusedSSIM(dr.CustomOp):
        def eval(self, x, tgt):
            self.x, self.tgt = x, tgt
            H, W, C, taps = tgt.H, tgt.W, tgt.C, tgt.taps
            y, mu2, e22 = tgt.y, tgt.mu, tgt.e2
            # horizontal pass of x, x^2 and x y from the taps of x and y (two gathers a tap, not three)
            r = len(taps) // 2
            hx = hxx = hxy = 0.0
            for k, w in enumerate(taps):
                xs, ys = (_shifted(a, H, W, C, 0, k - r) for a in (x, y))
                hx, hxx, hxy = hx + w * xs, hxx + w * (xs * xs), hxy + w * (xs * ys)
            dr.eval(hx, hxx, hxy)
            mu1, e11, e12 = (_blur_pass(h, H, W, C, taps, axis=0) for h in (hx, hxx, hxy))
            A1 = 2.0 * mu1 * mu2 + _SSIM_C1
            A2 = 2.0 * (e12 - mu1 * mu2) + _SSIM_C2
            B1 = mu1 * mu1 + mu2 * mu2 + _SSIM_C1
            B2 = (e11 - mu1 * mu1) + (e22 - mu2 * mu2) + _SSIM_C2
            inv = 1.0 / (B1 * B2)
            S = A1 * A2 * inv
            n = float(H * W * C)
            # dS/dmu1, dS/de11, dS/de12, each / n (the mean), kept for backward/forward
            self.d = [(2.0 * mu2 * (A2 - A1) * inv - 2.0 * mu1 * S * (1.0 / B1 - 1.0 / B2)) / n,
                      -S / (B2 * n), 2.0 * A1 * inv / n]
            dr.schedule(*self.d)  # before the reduction: one kernel computes S and the derivatives
            return dr.sum(S, axis=None) / n

        def backward(self):
            t = self.tgt
            g = self.grad_out()
            b1, b2, b3 = _blur_many(self.d, t.H, t.W, t.C, t.taps)
            self.set_grad_in("x", g * (b1 + 2.0 * self.x * b2 + t.y * b3))

        def forward(self):
            t = self.tgt
            dx = self.grad_in("x")
            b1, b2, b3 = _blur_many([dx, 2.0 * self.x * dx, t.y * dx], t.H, t.W, t.C, t.taps)
            self.set_grad_out(dr.sum(self.d[0] * b1 + self.d[1] * b2 + self.d[2] * b3, axis=None))

        def name(self):
            return "FusedSSIM"

    return _FusedSSIM


_SSIM_OP = None


def ssim_fused(pred, target: SSIMTarget):
    """Mean SSIM of TensorXf [H, W, C] `pred` against a fixed `target` (equal to `ssim(pred, gt)`)."""
    import drjit as dr

    global _SSIM_OP
    H, W, C = _shape3(pred, "pred")
    if (H, W, C) != (target.H, target.W, target.C):
        raise ValueError(f"ssim: shapes differ {pred.shape} vs {(target.H, target.W, target.C)}")
    if _SSIM_OP is None:
        _SSIM_OP = _make_fused_ssim_op()
    return dr.custom(_SSIM_OP, pred.array, target)


def rgb_loss(pred, gt, lambda_dssim: float = 0.2):
    """(1 - lambda) L1 + lambda (1 - SSIM) on s0 (TensorXf [H, W, 3]), as 3DGS and PolGS."""
    return (1.0 - lambda_dssim) * l1(pred, gt) + lambda_dssim * dssim(pred, gt)


# ------------------------------------------------------------------------------------------- mask
def max_filter(img, size: int = 9):
    """size x size max filter (stride 1, 'same', borders ignore the outside) of TensorXf [H, W, C]; no gradient."""
    import drjit as dr

    H, W, C = _shape3(img, "img")
    r = size // 2
    with dr.suspend_grad():
        src = dr.detach(img.array)
        for axis in (1, 0):
            acc = src
            for off in range(-r, r + 1):
                if off == 0:
                    continue
                sh = _shifted(src, H, W, C, off if axis == 0 else 0, off if axis == 1 else 0, mode="replicate")
                acc = dr.maximum(acc, sh)
            dr.eval(acc)
            src = acc
    return type(img)(src, shape=(H, W, C))


def mask_loss(opacity, mask, pool: int = 9):
    """mean(opacity * (1 - maxpool_pool(mask))): opacity rendered outside the dilated GT mask.

    opacity, mask: TensorXf [H, W, 1]. Official weight 0.1, pool 9 (MaxPool2d(9, 1, 4)).
    """
    H, W, C = _shape3(opacity, "opacity")
    dil = max_filter(mask, pool)
    return _mean(opacity.array * (1.0 - _pixel_broadcast(dil, H, W, C)))


def visibility_mask(opacity, threshold: float = 1e-5):
    """Detached {0, 1} mask [H, W, 1] of pixels with rendered opacity > threshold (official 1e-5)."""
    import drjit as dr

    a = dr.detach(opacity.array)
    return type(opacity)(dr.select(a > threshold, 1.0, 0.0), shape=tuple(opacity.shape))


# -------------------------------------------------------------------------------- geometry terms
# Vector fields are kept as structure-of-arrays (one flat Float [H*W] per component) and shifted per
# component. Gathering neighbours from a dr.ravel()-ed field and dr.unravel()-ing the result gave
# intermittently wrong gradients on Dr.Jit 1.5 LLVM (an asynchronous-launch race: correct with
# JitFlag.LaunchBlocking); the per-component form below is correct in repeated runs.
def _vtype(x):
    m = _mod(x)
    return m.Array3f64 if "64" in type(x).__name__ else m.Array3f


def _split3(img):
    """TensorXf [H, W, 3] -> Array3f [H*W] via one strided gather per component."""
    import drjit as dr

    H, W, C = _shape3(img, "image")
    if C != 3:
        raise ValueError(f"expected [H, W, 3], got {img.shape}")
    m = _mod(img)
    i3 = dr.arange(m.UInt32, H * W) * 3
    F = type(img.array)
    return _vtype(img)(*(dr.gather(F, img.array, i3 + k) for k in range(3)))


def _join3(v, H: int, W: int, like):
    """Array3f [H*W] -> TensorXf [H, W, 3] (type of `like`)."""
    import drjit as dr

    m = _mod(like)
    F = type(like.array)
    out = dr.zeros(F, H * W * 3)
    i3 = dr.arange(m.UInt32, H * W) * 3
    for k in range(3):
        dr.scatter(out, v[k], i3 + k)
    return type(like)(out, shape=(H, W, 3))


def _vshift(v, H, W, dy, dx):
    """Replicate-padded neighbour (y + dy, x + dx) of a per-pixel 3-vector field Array3f [H*W]."""
    return type(v)(*(_shifted(v[k], H, W, 1, dy, dx, "replicate") for k in range(3)))


def _backproject(depth, K: np.ndarray, kind: Literal["z", "distance"]):
    """Camera-space points Array3f [H*W] (OpenCV) from depth TensorXf [H, W, 1]."""
    H, W, C = _shape3(depth, "depth")
    if C != 1:
        raise ValueError(f"depth must be [H, W, 1], got {depth.shape}")
    if kind not in ("z", "distance"):
        raise ValueError(f"unknown depth kind {kind!r}")
    return _pixel_rays(_vtype(depth), H, W, np.asarray(K, np.float64).tobytes(), kind) * depth.array


_RAYS: dict = {}


def _pixel_rays(V, H: int, W: int, K_bytes: bytes, kind: str):
    """Camera-space rays through the pixel centres, Array3f [H*W], cached per (type, size, K, kind):
    building them on the host every step cost more than the whole loss."""
    key = (V, H, W, K_bytes, kind)
    r = _RAYS.get(key)
    if r is None:
        Kinv = np.linalg.inv(np.frombuffer(K_bytes, np.float64).reshape(3, 3))
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        x = (u * Kinv[0, 0] + v * Kinv[0, 1] + Kinv[0, 2]).reshape(-1)
        y = (u * Kinv[1, 0] + v * Kinv[1, 1] + Kinv[1, 2]).reshape(-1)
        z = (u * Kinv[2, 0] + v * Kinv[2, 1] + Kinv[2, 2]).reshape(-1)
        if kind == "distance":
            nrm = np.sqrt(x * x + y * y + z * z)
            x, y, z = x / nrm, y / nrm, z / nrm
        if len(_RAYS) > 64:
            _RAYS.clear()
        r = _RAYS[key] = V(np.ascontiguousarray(x), np.ascontiguousarray(y), np.ascontiguousarray(z))
    return r


def _mask_flat(mask, H, W, like):
    import drjit as dr

    if mask is None:
        return dr.full(_float_type(like), 1.0, H * W)
    if tuple(mask.shape) != (H, W, 1):
        raise ValueError(f"mask must be [{H}, {W}, 1], got {mask.shape}")
    return mask.array


def _normals_from_depth(depth, K, mask, kind):
    import drjit as dr

    H, W, _ = _shape3(depth, "depth")
    P = _backproject(depth, K, kind)
    mf = _mask_flat(mask, H, W, depth)
    c = P * mf

    def edge(dy, dx):
        return (_vshift(P, H, W, dy, dx) - c) * _shifted(mf, H, W, 1, dy, dx, "replicate")

    e_u, e_d, e_l, e_r = edge(-1, 0), edge(1, 0), edge(0, -1), edge(0, 1)
    n = dr.cross(e_u, e_l) + dr.cross(e_r, e_u) + dr.cross(e_d, e_r) + dr.cross(e_l, e_d)
    return n * dr.rsqrt(dr.maximum(dr.squared_norm(n), _TINY)) * mf


def depth_to_normal(depth, K: np.ndarray, mask=None, kind: Literal["z", "distance"] = "z"):
    """Normals [H, W, 3] (OpenCV camera frame, facing the camera) from depth [H, W, 1], differentiable.

    n = normalize(e_u x e_l + e_r x e_u + e_d x e_r + e_l x e_d), e_* = neighbour - centre (replicate
    padding), differences to neighbours outside `mask` [H, W, 1] dropped; 0 outside the mask.
    K: [3, 3] pixel-index intrinsics (polgs.camera); kind: depth is camera z or ray distance.
    """
    H, W, _ = _shape3(depth, "depth")
    return _join3(_normals_from_depth(depth, K, mask, kind), H, W, depth)


def _normal_field(normal, world_to_camera):
    import drjit as dr

    n = _split3(normal)
    if world_to_camera is not None:
        R = np.asarray(world_to_camera, np.float64)[:3, :3]
        F = type(n[0])
        # opaque: a camera's rotation baked in as literals would compile one kernel per view
        r = [[dr.opaque(F, float(R[i, j])) for j in range(3)] for i in range(3)]
        n = type(n)(*(r[i][0] * n[0] + r[i][1] * n[1] + r[i][2] * n[2] for i in range(3)))
    return n * dr.rsqrt(dr.maximum(dr.squared_norm(n), _TINY))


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
    import drjit as dr

    H, W, _ = _shape3(depth, "depth")
    nd = _normals_from_depth(depth, K, mask, kind)
    n = _normal_field(normal, world_to_camera)
    mf = _mask_flat(mask, H, W, depth)
    err = (1.0 - dr.dot(n, nd)) * mf
    if denominator == "all":
        return _mean(err)
    return dr.sum(err, axis=None) / dr.maximum(dr.sum(mf, axis=None), _TINY)


def curvature_loss(normal, mask=None, world_to_camera=None, denominator: Denominator = "all"):
    """mean over pixels of |sum of the 4 neighbour differences of n|_1 (official 'normal2curv').

    normal: TensorXf [H, W, 3] (normalized here), mask [H, W, 1]; replicate padding at borders.
    """
    import drjit as dr

    H, W, _ = _shape3(normal, "normal")
    n = _normal_field(normal, world_to_camera)
    mf = _mask_flat(mask, H, W, normal)
    c = n * mf
    lap = None
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        e = (_vshift(n, H, W, dy, dx) - c) * _shifted(mf, H, W, 1, dy, dx, "replicate")
        lap = e if lap is None else lap + e
    lap = lap * mf
    err = dr.abs(lap[0]) + dr.abs(lap[1]) + dr.abs(lap[2])
    if denominator == "all":
        return _mean(err)
    return dr.sum(err, axis=None) / dr.maximum(dr.sum(mf, axis=None), _TINY)


def opacity_loss(opacity):
    """Per-Gaussian opacity regularizer of the official code: mean(exp(-20 (a - 0.5)^2) w(a)).

    opacity: Float [N] (activated). w = 1 on (0.2, 0.8], 0.01 on (0.01, 0.2] and (0.8, 0.99], else 0:
    pushes mid opacities to 0 or 1. Official weight 0.01.
    """
    import drjit as dr

    a = opacity
    w = dr.select((a > 0.2) & (a <= 0.8), 1.0, dr.select(((a > 0.01) & (a <= 0.2)) | ((a > 0.8) & (a <= 0.99)), 0.01, 0.0))
    return _mean(dr.exp(-20.0 * (a - 0.5) * (a - 0.5)) * w)


def opacity_entropy_loss(opacity, eps: float = 1e-6):
    """mean over surfels of the binary entropy -(a ln a + (1 - a) ln(1 - a)) of the opacities a (Float [N],
    activated, clamped to [eps, 1 - eps]). Its gradient ln((1 - a) / a) pushes every opacity below ½ toward
    0 and every one above toward 1, so a stack of translucent layers that the photometric terms need to
    sum to an opaque surface concentrates onto fewer, opaque surfels (docs/roundtrip.md, "Depth bias")."""
    import drjit as dr

    a = dr.clip(opacity, eps, 1.0 - eps)
    return _mean(-(a * dr.log(a) + (1.0 - a) * dr.log(1.0 - a)))


# -------------------------------------------------------------------------------- the objective
def windowed_losses(cfg, it: int, s0, gt0, normal, depth, alpha, camera, crop, ssim_target=None) -> dict:
    """{"rgb", "depth_normal", "curvature"} (weighted) with the windowed terms evaluated on `crop` only.

    SSIM, depth-normal and curvature are computed inside crop = (y0, y1, x0, x1) and rescaled to the
    full-image mean, so the official weights keep their meaning; where the rendered and GT images are zero
    outside the crop this equals the full-image computation (tests/test_fit.py checks it against
    `rgb_loss` and the full-image terms). cfg: FitConfig. s0, gt0, normal: TensorXf [H, W, C]; depth,
    alpha: TensorXf [H, W] (depth alpha-weighted, as rendered); ssim_target: the SSIMTarget of gt0's crop
    (built here when None; the trainer keeps one per view). A term whose weight is 0 is left out.
    """
    import drjit as dr

    m = _mod(s0)
    T = m.TensorXf
    H, W = alpha.shape[0], alpha.shape[1]
    y0, y1, x0, x1 = crop
    h, w = y1 - y0, x1 - x0
    area = h * w / float(H * W)
    l_rgb = (1 - cfg.lambda_dssim) * l1(s0, gt0)
    if cfg.lambda_dssim > 0:
        tgt = SSIMTarget(gt0[y0:y1, x0:x1]) if ssim_target is None else ssim_target
        l_rgb = l_rgb + cfg.lambda_dssim * area * (1.0 - ssim_fused(s0[y0:y1, x0:x1], tgt))
    terms = {"rgb": l_rgb}
    if cfg.lambda_dn > 0 or cfg.lambda_curv > 0:
        a_c = alpha[y0:y1, x0:x1]
        vis = visibility_mask(T(a_c.array, shape=(h, w, 1)))
        n_c = normal[y0:y1, x0:x1]
    if cfg.lambda_dn > 0:
        # opaque: a weight that changes every step must not be compiled into the kernel
        wdn = dr.opaque(m.Float, (0.01 + 0.1 * it / max(cfg.iterations, 1)) * cfg.lambda_dn * area)
        d_c = depth[y0:y1, x0:x1].array / dr.maximum(a_c.array, 1e-6)
        Kc = camera.K.copy()
        Kc[0, 2] -= x0
        Kc[1, 2] -= y0
        terms["depth_normal"] = wdn * depth_normal_loss(T(d_c, shape=(h, w, 1)), n_c, Kc, vis,
                                                        world_to_camera=camera.w2c)
    if cfg.lambda_curv > 0:
        terms["curvature"] = cfg.lambda_curv * area * curvature_loss(n_c, vis)
    return terms


def objective(cfg, it: int, r, dv, aop_target=None):
    """The training objective of one step: (total, {name: weighted term}), the terms summing to the total.

    cfg: FitConfig (weights and schedule: docs/method.md, "Losses and schedule"); r: the trainer's
    ViewRender of view dv (polgs.views.DeviceView); aop_target: that view's polgs.azimuth target (None: no
    AoP term). Terms: rgb, depth_normal, curvature (`windowed_losses`); after the warm-up with
    polarization on, pol (L_pol, `normalized_stokes_loss` or the official `stokes_loss`) and aop (the
    azimuth loss); mask_bce; mask (the official dilated-mask term: `mask_loss` with the dilation
    precomputed per view); opacity. Terms with weight 0 are left out.
    """
    import drjit as dr

    out = r.raster
    terms = windowed_losses(cfg, it, r.s0, dv.s0, out.normal, out.depth, out.alpha, dv.camera, dv.crop,
                            dv.ssim_target)
    pol_on = cfg.use_pol and it >= cfg.warmup
    if pol_on:
        if cfg.pol_loss == "normalized":
            l_pol = normalized_stokes_loss(r.s1, r.s2, dv.s1, dv.s2, dv.s0, dv.mask)
        else:
            l_pol = stokes_loss(r.s1, r.s2, dv.s1, dv.s2, dv.mask)
        terms["pol"] = cfg.lambda_pol * l_pol
    if pol_on and aop_target is not None and cfg.lambda_aop > 0:
        from .azimuth import azimuth_loss

        terms["aop"] = cfg.lambda_aop * azimuth_loss(r.normal, aop_target, cfg.aop_branch,
                                                     r.specular_dominant if cfg.aop_branch == "pbrdf" else None)
    if cfg.lambda_mask_bce > 0:
        terms["mask_bce"] = cfg.lambda_mask_bce * alpha_bce(out.alpha.array, dv.mask.array)
    if cfg.lambda_mask > 0:  # opacity rendered outside the 9x9-dilated GT mask (official)
        terms["mask"] = cfg.lambda_mask * dr.mean(out.alpha.array * dv.outside, axis=None)
    if cfg.lambda_opacity > 0:
        terms["opacity"] = cfg.lambda_opacity * opacity_loss(r.act.opacities)
    if cfg.lambda_opacity_entropy > 0:
        terms["opacity_entropy"] = cfg.lambda_opacity_entropy * opacity_entropy_loss(r.act.opacities)
    total = None
    for v in terms.values():
        total = v if total is None else total + v
    return total, terms


__all__ = [
    "objective",
    "windowed_losses",
    "curvature_loss",
    "depth_normal_loss",
    "depth_to_normal",
    "dssim",
    "gaussian_blur",
    "gaussian_window",
    "l1",
    "mask_loss",
    "normalized_stokes_loss",
    "alpha_bce",
    "masked_l1",
    "max_filter",
    "opacity_entropy_loss",
    "opacity_loss",
    "rgb_loss",
    "ssim",
    "ssim_fused",
    "SSIMTarget",
    "stokes_loss",
    "visibility_mask",
]
