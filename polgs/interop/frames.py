"""Stokes reference frames of the foreign layouts and the per-pixel conversion to and from ours.

Ours (docs/conventions.md, "Stokes frame"): x_m = normalize(d × u_c), y_m = o × x_m with o = -d, u_c the
camera's up vector; angles counter-clockwise from x_m toward y_m, i.e. about o.

world_z — the frame the official PANDORA, NeRSP and PolGS renderers build (`stokes_fac_from_normal` in
PANDORA's src/polarization.py, NeRSP's models/polarization.py and PolGS's utils/polarization_utils.py):
x_o = normalize((-o_y, o_x, 0)) = normalize(ẑ × o), y_o = x_o × o, φ_o = atan2(-n_o·x_o, n_o·y_o), diffuse
s = [1, ρ cos 2φ_o, -ρ sin 2φ_o] with ρ = T⁻/T⁺ < 0 (T∥ > T⊥ on exit), specular with R⁻/R⁺ > 0. The
diffuse AoP must lie along the projected normal n_o (Fresnel transmission); that holds exactly when their
(s1, s2) are measured from the axis a = -x_o toward b = y_o = o × a, a right-handed frame about o like
ours. a and -a give the same (s1, s2) (angles double), so we use a = normalize(ẑ × o). ẑ is world z of
the *normalised* coordinates (world_mat @ scale_mat); in the world_mat world it is scale_mat[:3,:3] ẑ.
It is undefined where o ∥ ẑ (a top-down camera's centre): those pixels get θ = 0 and are counted.

camera — the sensor's own axes, what a polarization camera measures before any 3D reasoning (PANDORA's
real captures: polanalyser on the raw mosaic): a = the camera's x axis (image right) projected
perpendicular to the ray, b = o × a (image up at the centre).

Conversion: with a the target frame's first axis, θ = atan2(o·(x_m × a), x_m·a) is the angle from x_m
to a about o, and (s1', s2') = rotate_stokes(s1, s2, θ) = (cos2θ s1 + sin2θ s2, -sin2θ s1 + cos2θ s2)
expresses ours in the target frame (docs/conventions.md, "Changing frames"; tests check it against AoPs of a known
3D polarization direction and against the diffuse model above).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from ..camera import Camera, stokes_frame
from ..stokes import frame_rotation_angle, rotate_stokes

Frame = Literal["world_z", "camera", "ours"]
FRAMES = ("world_z", "camera", "ours")


def check_frame(frame: str) -> Frame:
    """`frame` if it is one of FRAMES, else ValueError naming the option (every reader and writer checks here)."""
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    return frame

_DEGENERATE = 1e-6


def world_z_axis(scale_mat: np.ndarray | None = None) -> np.ndarray:
    """The foreign frame's z axis in world_mat coordinates: scale_mat[:3,:3] @ ẑ, normalised [3]."""
    z = np.array([0.0, 0.0, 1.0])
    if scale_mat is not None:
        z = np.asarray(scale_mat, float)[:3, :3] @ z
    n = np.linalg.norm(z)
    if n < 1e-12:
        raise ValueError("scale_mat maps world z to zero")
    return z / n


def frame_axis(camera: Camera, frame: Frame, z_axis=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """First axis a [H, W, 3] of `frame` at every pixel of `camera`, and a bool [H, W] of degenerate pixels."""
    check_frame(frame)
    _, d = camera.pixel_rays()
    o = -d
    if frame == "ours":
        x, _ = stokes_frame(d, camera.up_world)
        return x, np.zeros(d.shape[:2], bool)
    if frame == "world_z":
        a = np.cross(np.asarray(z_axis, float), o)
    else:  # camera
        r1 = camera.w2c[0, :3]
        a = r1 - np.sum(r1 * o, -1, keepdims=True) * o
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    bad = n[..., 0] < _DEGENERATE
    a = np.where(bad[..., None], 0.0, a / np.maximum(n, _DEGENERATE))
    return a, bad


def rotation_to_frame(camera: Camera, frame: Frame, z_axis=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """θ [H, W] from our x_m to `frame`'s first axis about o, and the degenerate-pixel mask (θ = 0 there)."""
    _, d = camera.pixel_rays()
    x_m, _ = stokes_frame(d, camera.up_world)
    a, bad = frame_axis(camera, frame, z_axis)
    theta = frame_rotation_angle(x_m, a, -d)
    return np.where(bad, 0.0, theta), bad


def _rotate(stokes: np.ndarray, theta: np.ndarray) -> np.ndarray:
    s = np.array(stokes, dtype=np.float32, copy=True)
    if s.ndim != 4 or s.shape[0] < 3:
        raise ValueError(f"stokes must be [3|4, H, W, C], got {s.shape}")
    t = theta[..., None]
    s1, s2 = rotate_stokes(s[1].astype(np.float64), s[2].astype(np.float64), t)
    s[1], s[2] = s1, s2
    return s


def to_frame(stokes: np.ndarray, camera: Camera, frame: Frame, z_axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Our Stokes [4|3, H, W, C] expressed in `frame` (s0, s3 unchanged)."""
    if frame == "ours":
        return np.asarray(stokes, np.float32).copy()
    theta, _ = rotation_to_frame(camera, frame, z_axis)
    return _rotate(stokes, theta)


def from_frame(stokes: np.ndarray, camera: Camera, frame: Frame, z_axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Stokes [4|3, H, W, C] given in `frame` expressed in ours."""
    if frame == "ours":
        return np.asarray(stokes, np.float32).copy()
    theta, _ = rotation_to_frame(camera, frame, z_axis)
    return _rotate(stokes, -theta)
