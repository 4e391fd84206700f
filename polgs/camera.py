"""Pinhole cameras in the OpenCV convention (x right, y down, z forward) and the per-pixel Stokes frame.

K is 3x3 with a 0-based pixel index: the centre of pixel (u, v) is at (u + 0.5, v + 0.5) in continuous
image coordinates, so an ideal centred camera has cx = W/2 - 0.5 when K maps to pixel indices.
world_to_camera (w2c) is 4x4, camera = R @ world + t.

Binning by an integer factor f (`Camera.binned`, `bin_image`; used by the raw mosaics' 'bin' demosaic and
the coarse-to-fine levels of `polgs fit`): output pixel (u', v') is the area average of the f x f input
pixels u = f u' .. f u' + f - 1 (the last W % f columns and H % f rows are dropped), so continuous
coordinates scale by 1/f and K's pixel-index form becomes fx' = fx / f, cx' = (cx - (f - 1) / 2) / f.

A window (`Camera.window`: rows y0..y1-1, columns x0..x1-1) is the camera whose pixel (u', v') is pixel
(x0 + u', y0 + v') of this one: the same rays, K's principal point moved by (-x0, -y0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._xp import xp


@dataclass(frozen=True)
class Camera:
    """One view's intrinsics and extrinsics (numpy, float64)."""

    K: np.ndarray  # [3, 3] pixel-index intrinsics
    w2c: np.ndarray  # [4, 4] world-to-camera, OpenCV axes
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        w2c = np.asarray(self.w2c, dtype=np.float64)
        if K.shape != (3, 3) or w2c.shape != (4, 4):
            raise ValueError(f"camera needs K [3,3] and w2c [4,4], got {K.shape} and {w2c.shape}")
        if not (np.isfinite(K).all() and np.isfinite(w2c).all()):
            raise ValueError("camera matrices contain NaN or inf")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera focal lengths must be positive, got fx={K[0,0]}, fy={K[1,1]}")
        R = w2c[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise ValueError("camera rotation is not a proper rotation (degenerate camera)")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "w2c", w2c)

    @property
    def c2w(self) -> np.ndarray:
        """Camera-to-world 4x4."""
        return np.linalg.inv(self.w2c)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates [3]."""
        R, t = self.w2c[:3, :3], self.w2c[:3, 3]
        return -R.T @ t

    @property
    def focal_px(self) -> float:
        """sqrt(fx fy): pixels per unit of x/z; a pixel at camera depth z is z / focal_px wide (the pixel
        footprint the depth-bias metrics and the distortion loss measure in)."""
        return float(np.sqrt(self.K[0, 0] * self.K[1, 1]))

    @property
    def up_world(self) -> np.ndarray:
        """The camera's up vector in world coordinates (-y of the OpenCV camera) [3]."""
        return -self.w2c[1, :3]

    def binned(self, f: int) -> "Camera":
        """The camera of this view's images binned f x f (module docstring): the same rays through each
        output pixel's centre as through the centre of its f x f block."""
        f = int(f)
        if f < 1:
            raise ValueError(f"binning factor must be a positive integer, got {f}")
        if f == 1:
            return self
        if self.width < f or self.height < f:
            raise ValueError(f"a {self.width}x{self.height} camera cannot be binned {f}x{f}")
        K = self.K.copy()
        K[:2, :] /= f
        K[0, 2] = (self.K[0, 2] - (f - 1) / 2) / f
        K[1, 2] = (self.K[1, 2] - (f - 1) / 2) / f
        return Camera(K, self.w2c, self.width // f, self.height // f)

    def window(self, y0: int, y1: int, x0: int, x1: int) -> "Camera":
        """The camera of the pixel window rows y0..y1-1, columns x0..x1-1 (module docstring): every one of
        its pixels sees the ray of the pixel it is in this camera."""
        y0, y1, x0, x1 = (int(c) for c in (y0, y1, x0, x1))
        if not (0 <= y0 < y1 <= self.height and 0 <= x0 < x1 <= self.width):
            raise ValueError(f"window rows {y0}:{y1}, columns {x0}:{x1} is not inside a {self.width}x{self.height} camera")
        if (y0, y1, x0, x1) == (0, self.height, 0, self.width):
            return self
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return Camera(K, self.w2c, x1 - x0, y1 - y0)

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space ray origins [3] and unit directions [H, W, 3] through every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width) + 0.0, np.arange(self.height) + 0.0)
        pix = np.stack([u, v, np.ones_like(u)], -1)
        d_cam = pix @ np.linalg.inv(self.K).T
        d = d_cam @ self.w2c[:3, :3]  # R^T d_cam, row form
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return self.center, d

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates [N, 2] (0-based index units) and camera z [N] of world points [N, 3]."""
        pc = points @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = pc[:, 2]
        uv = (pc @ self.K.T)[:, :2] / z[:, None]
        return uv, z


def bin_image(img: np.ndarray, fy: int, fx: int | None = None) -> np.ndarray:
    """img [H, W, ...] binned fy x fx (fx: fy when None): each output pixel the mean of its block, the
    remainder rows and columns dropped (module docstring). Linear, so the Stokes of binned images are the
    binned Stokes, and a binned coverage mask is each output pixel's covered fraction."""
    fx = fy if fx is None else fx
    fy, fx = int(fy), int(fx)
    if fy < 1 or fx < 1:
        raise ValueError(f"binning factors must be positive integers, got {fy}x{fx}")
    a = np.asarray(img)
    if fy == 1 and fx == 1:
        return a
    h, w = a.shape[0] // fy, a.shape[1] // fx
    if h < 1 or w < 1:
        raise ValueError(f"a {a.shape[1]}x{a.shape[0]} image cannot be binned {fx}x{fy}")
    blocks = a[:h * fy, :w * fx].reshape(h, fy, w, fx, *a.shape[2:])
    return blocks.mean(axis=(1, 3), dtype=np.float64 if a.dtype.kind != "f" else a.dtype)


def stokes_frame(d, up):
    """Per-pixel Stokes reference frame of Mitsuba's stokes integrator (docs/conventions.md, "Stokes frame").

    x_m = normalize(d x up), y_m = (-d) x x_m, with d the ray direction and up the camera's up vector:
    numpy rows (d [..., 3], up [3] or [..., 3]) or Dr.Jit 3-vectors (d Array3f [N], up Array3f [1 or N];
    the normalization is then polgs._xp.safe_normalize, 0 for a zero cross product, finite gradients).
    At the image centre x_m is image right and y_m image up.
    """
    ops = xp(d)
    x = ops.unit(ops.cross(d, up))
    return x, ops.cross(-d, x)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera 4x4 (OpenCV axes) for a camera at `eye` looking at `target` with zero roll."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError("look_at: view direction is parallel to the up vector")
    x /= n
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def intrinsics_from_fov(width: int, height: int, fov_x_deg: float) -> np.ndarray:
    """Pixel-index K for a centred pinhole with horizontal field of view fov_x (Mitsuba's `fov_axis x`)."""
    fx = 0.5 * width / np.tan(np.radians(fov_x_deg) / 2)
    return np.array([[fx, 0, width / 2 - 0.5], [0, fx, height / 2 - 0.5], [0, 0, 1.0]])


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a 3x4 projection P = K [R | t] into K (positive diagonal, K[2,2]=1), R (det +1) and t."""
    M = P[:, :3]
    # RQ decomposition via QR of the flipped transpose.
    flip = np.flipud(np.eye(3))
    Q, U = np.linalg.qr((flip @ M).T)
    K = flip @ U.T @ flip
    R = flip @ Q.T
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    if np.linalg.det(R) < 0:
        R, K = -R, -K
    t = np.linalg.solve(K, P[:, 3])
    scale = K[2, 2]
    return K / scale, R, t
