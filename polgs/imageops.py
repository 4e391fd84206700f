"""Image operations under the losses, in Dr.Jit (images are TensorXf [H, W, C], flat in (y, x, c) order).

Neighbour shifts (`shifted`, zero or replicate padding) as gathers; the mask broadcast; the separable
Gaussian blur (`blur_pass`, `blur_many`: one kernel per pass for several images); the fused SSIM against
a fixed target (`SSIMTarget`, `ssim_fused`: the target's blurs computed once per view, a hand-written
backward as one `dr.CustomOp`; docs/method.md, "Fused SSIM"); per-pixel 3-vector fields kept as
structure-of-arrays (`split3`, `vshift`) and the normals of a depth image (`normals_from_depth`).
The loss terms built on them are in polgs/losses.py; float64-checked references (the five-blur SSIM,
the dilated mask term, the normal image from depth) are in tests/loss_reference.py.
"""

from __future__ import annotations

from typing import Literal

import drjit as dr
import numpy as np

from ._xp import array_module, safe_normalize


# ------------------------------------------------------------------------------------ plumbing
def shape3(t, name: str) -> tuple[int, int, int]:
    if len(t.shape) != 3:
        raise ValueError(f"{name} must be a tensor [H, W, C], got shape {t.shape}")
    return t.shape  # type: ignore[return-value]

def _float_type(t):
    m = array_module(t)
    return m.Float64 if "64" in type(t).__name__ else m.Float

def _coords(m, H: int, W: int, C: int):
    """Per-element (flat index, x, y) as Int32 arrays for an [H, W, C] image."""
    idx = dr.arange(m.Int32, H * W * C)
    x = (idx // C) % W
    y = idx // (C * W)
    return idx, x, y

def shifted(src, H, W, C, dy: int, dx: int, mode: Literal["zero", "replicate"] = "zero"):
    """src [H*W*C] flat, value at (y + dy, x + dx); zero (or the clamped border value) outside."""
    m = array_module(src)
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

def pixel_broadcast(mask, H, W, C):
    """mask TensorXf [H, W, 1] or [H, W, C] -> flat [H*W*C]."""
    if mask.shape[0] != H or mask.shape[1] != W or mask.shape[2] not in (1, C):
        raise ValueError(f"mask shape {mask.shape} does not fit an image [{H}, {W}, {C}]")
    if mask.shape[2] == C:
        return mask.array
    m = array_module(mask)
    idx = dr.arange(m.UInt32, H * W * C)
    return dr.gather(type(mask.array), mask.array, idx // C)


# ------------------------------------------------------------------------------------------ blur
def gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    """Normalized 1-D Gaussian taps [size] (float64), centred, as 3DGS's `gaussian()`."""
    x = np.arange(size) - size // 2
    g = np.exp(-(x**2) / (2.0 * sigma**2))
    return g / g.sum()

def blur_pass(src, H, W, C, taps, axis: int):
    r = len(taps) // 2
    acc = None
    for k, w in enumerate(taps):
        off = k - r
        sh = shifted(src, H, W, C, off if axis == 0 else 0, off if axis == 1 else 0)
        acc = sh * float(w) if acc is None else acc + sh * float(w)
    return acc

def blur_many(srcs, H, W, C, taps):
    """Zero-padded separable blur of several flat [H*W*C] arrays: one kernel per pass for all of them
    (the vertical pass is left unevaluated, to fuse with what uses it)."""
    hs = [blur_pass(s, H, W, C, taps, axis=1) for s in srcs]
    dr.eval(*hs)
    return [blur_pass(h, H, W, C, taps, axis=0) for h in hs]

SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2  # 3DGS's SSIM constants


# Fused SSIM against a fixed target. The obviously-correct form (five blurs, Dr.Jit's AD through them,
# tests/loss_reference.py `ssim`) is the reference; the trainer's target never changes, so its two blurs are
# computed once per view (`SSIMTarget`) and the prediction's three blurs run as one kernel per pass, with a
# backward written out (docs/method.md, "Fused SSIM"): with S the SSIM map of mu1 = B x, e11 = B x^2,
# e12 = B (x y), dL/dx = B(g dS/dmu1) + 2 x B(g dS/de11) + y B(g dS/de12), B self-adjoint.
# tests/test_losses.py compares value and gradients with the reference.
class SSIMTarget:
    """A fixed SSIM target image y (TensorXf [H, W, C]) with its blurred mean and second moment."""

    def __init__(self, gt, size: int = 11, sigma: float = 1.5):
        self.H, self.W, self.C = shape3(gt, "gt")
        self.taps = tuple(float(t) for t in gaussian_window(size, sigma))
        y = dr.detach(gt.array)
        self.y = y
        self.mu, self.e2 = blur_many([y, y * y], self.H, self.W, self.C, self.taps)
        dr.eval(self.mu, self.e2)

def _make_fused_ssim_op():
    class _FusedSSIM(dr.CustomOp):
        def eval(self, x, tgt):
            self.x, self.tgt = x, tgt
            H, W, C, taps = tgt.H, tgt.W, tgt.C, tgt.taps
            y, mu2, e22 = tgt.y, tgt.mu, tgt.e2
            # horizontal pass of x, x^2 and x y from the taps of x and y (two gathers a tap, not three)
            r = len(taps) // 2
            hx = hxx = hxy = 0.0
            for k, w in enumerate(taps):
                xs, ys = (shifted(a, H, W, C, 0, k - r) for a in (x, y))
                hx, hxx, hxy = hx + w * xs, hxx + w * (xs * xs), hxy + w * (xs * ys)
            dr.eval(hx, hxx, hxy)
            mu1, e11, e12 = (blur_pass(h, H, W, C, taps, axis=0) for h in (hx, hxx, hxy))
            A1 = 2.0 * mu1 * mu2 + SSIM_C1
            A2 = 2.0 * (e12 - mu1 * mu2) + SSIM_C2
            B1 = mu1 * mu1 + mu2 * mu2 + SSIM_C1
            B2 = (e11 - mu1 * mu1) + (e22 - mu2 * mu2) + SSIM_C2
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
            b1, b2, b3 = blur_many(self.d, t.H, t.W, t.C, t.taps)
            self.set_grad_in("x", g * (b1 + 2.0 * self.x * b2 + t.y * b3))

        def forward(self):
            t = self.tgt
            dx = self.grad_in("x")
            b1, b2, b3 = blur_many([dx, 2.0 * self.x * dx, t.y * dx], t.H, t.W, t.C, t.taps)
            self.set_grad_out(dr.sum(self.d[0] * b1 + self.d[1] * b2 + self.d[2] * b3, axis=None))

        def name(self):
            return "FusedSSIM"

    return _FusedSSIM

_SSIM_OP = None

def ssim_fused(pred, target: SSIMTarget):
    """Mean SSIM of TensorXf [H, W, C] `pred` against a fixed `target` (equal to `ssim(pred, gt)`)."""
    global _SSIM_OP
    H, W, C = shape3(pred, "pred")
    if (H, W, C) != (target.H, target.W, target.C):
        raise ValueError(f"ssim: shapes differ {pred.shape} vs {(target.H, target.W, target.C)}")
    if _SSIM_OP is None:
        _SSIM_OP = _make_fused_ssim_op()
    return dr.custom(_SSIM_OP, pred.array, target)


# -------------------------------------------------------------------------------- vector fields
# Vector fields are kept as structure-of-arrays (one flat Float [H*W] per component) and shifted per
# component. Gathering neighbours from a dr.ravel()-ed field and dr.unravel()-ing the result gave
# intermittently wrong gradients on Dr.Jit 1.5 LLVM (an asynchronous-launch race: correct with
# JitFlag.LaunchBlocking); the per-component form below is correct in repeated runs.
def _vtype(x):
    m = array_module(x)
    return m.Array3f64 if "64" in type(x).__name__ else m.Array3f

def split3(img):
    """TensorXf [H, W, 3] -> Array3f [H*W] via one strided gather per component."""
    H, W, C = shape3(img, "image")
    if C != 3:
        raise ValueError(f"expected [H, W, 3], got {img.shape}")
    m = array_module(img)
    i3 = dr.arange(m.UInt32, H * W) * 3
    F = type(img.array)
    return _vtype(img)(*(dr.gather(F, img.array, i3 + k) for k in range(3)))

def vshift(v, H, W, dy, dx):
    """Replicate-padded neighbour (y + dy, x + dx) of a per-pixel 3-vector field Array3f [H*W]."""
    return type(v)(*(shifted(v[k], H, W, 1, dy, dx, "replicate") for k in range(3)))

def _backproject(depth, K: np.ndarray, kind: Literal["z", "distance"]):
    """Camera-space points Array3f [H*W] (OpenCV) from depth TensorXf [H, W, 1]."""
    H, W, C = shape3(depth, "depth")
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

def mask_flat(mask, H, W, like):
    if mask is None:
        return dr.full(_float_type(like), 1.0, H * W)
    if tuple(mask.shape) != (H, W, 1):
        raise ValueError(f"mask must be [{H}, {W}, 1], got {mask.shape}")
    return mask.array

def normals_from_depth(depth, K, mask, kind):
    H, W, _ = shape3(depth, "depth")
    P = _backproject(depth, K, kind)
    mf = mask_flat(mask, H, W, depth)
    c = P * mf

    def edge(dy, dx):
        return (vshift(P, H, W, dy, dx) - c) * shifted(mf, H, W, 1, dy, dx, "replicate")

    e_u, e_d, e_l, e_r = edge(-1, 0), edge(1, 0), edge(0, -1), edge(0, 1)
    n = dr.cross(e_u, e_l) + dr.cross(e_r, e_u) + dr.cross(e_d, e_r) + dr.cross(e_l, e_d)
    return safe_normalize(n) * mf


def normal_field(normal, world_to_camera):
    n = split3(normal)
    if world_to_camera is not None:
        R = np.asarray(world_to_camera, np.float64)[:3, :3]
        F = type(n[0])
        # opaque: a camera's rotation baked in as literals would compile one kernel per view
        r = [[dr.opaque(F, float(R[i, j])) for j in range(3)] for i in range(3)]
        n = type(n)(*(r[i][0] * n[0] + r[i][1] * n[1] + r[i][2] * n[2] for i in range(3)))
    return safe_normalize(n)
