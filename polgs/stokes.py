"""Linear Stokes algebra in the dataset's per-pixel camera frame (see docs/dataset-format.md).

A polarizer at angle a (counter-clockwise from image right, as displayed) transmits
I_a = ½(s0 + s1 cos 2a + s2 sin 2a). All functions take numpy arrays with Stokes on the last axis
or as separate arrays; none of them knows about Dr.Jit.
"""

from __future__ import annotations

import numpy as np

POLARIZER_ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)


def polarizer_intensity(s0, s1, s2, angle_rad):
    """Intensity behind an ideal linear polarizer at `angle_rad`."""
    return 0.5 * (s0 + s1 * np.cos(2 * angle_rad) + s2 * np.sin(2 * angle_rad))


def stokes_to_polarizer_images(s0, s1, s2, angles_deg=POLARIZER_ANGLES_DEG) -> list[np.ndarray]:
    """I_a for each angle (default 0, 45, 90, 135 degrees)."""
    return [polarizer_intensity(s0, s1, s2, np.radians(a)) for a in angles_deg]


def polarizer_images_to_stokes(i0, i45, i90, i135):
    """The four-angle estimate a polarization camera pipeline computes: s0=(ΣI)/2, s1=I0-I90, s2=I45-I135."""
    s0 = 0.5 * (i0 + i45 + i90 + i135)
    return s0, i0 - i90, i45 - i135


def stokes_from_polarizer_lsq(images, angles_deg):
    """Least-squares (s0, s1, s2) from any set of >= 3 polarizer images at known angles."""
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    if a.size < 3:
        raise ValueError("need at least three polarizer angles to recover s0, s1, s2")
    A = 0.5 * np.stack([np.ones_like(a), np.cos(2 * a), np.sin(2 * a)], axis=1)  # [M, 3]
    I = np.stack([np.asarray(im, dtype=np.float64) for im in images], axis=-1)  # [..., M]
    pinv = np.linalg.pinv(A)  # [3, M]
    s = I @ pinv.T
    return s[..., 0], s[..., 1], s[..., 2]


def aop(s1, s2):
    """Angle of linear polarization in radians, in [-π/2, π/2]."""
    return 0.5 * np.arctan2(s2, s1)


def dop(s0, s1, s2, eps: float = 1e-8):
    """Degree of linear polarization sqrt(s1²+s2²)/s0 (0 where s0 ≤ eps)."""
    s0 = np.asarray(s0)
    lin = np.sqrt(np.square(s1) + np.square(s2))
    return np.where(s0 > eps, lin / np.maximum(s0, eps), 0.0)


def rotate_stokes(s1, s2, theta):
    """Express (s1, s2) in a frame rotated by θ (counter-clockwise) from the current one.

    s1' = cos2θ s1 + sin2θ s2, s2' = -sin2θ s1 + cos2θ s2 (docs/conventions.md, "Changing frames").
    """
    c, s = np.cos(2 * theta), np.sin(2 * theta)
    return c * s1 + s * s2, -s * s1 + c * s2


def frame_rotation_angle(x_from, x_to, o):
    """θ = atan2(o·(x_from × x_to), x_from·x_to): the angle from frame axis x_from to x_to about o = -d."""
    cross = np.cross(x_from, x_to)
    return np.arctan2(np.sum(o * cross, axis=-1), np.sum(x_from * x_to, axis=-1))


def angle_diff(a, b, period=np.pi):
    """Signed difference a - b wrapped to (-period/2, period/2]; AoP has period π."""
    d = np.mod(np.asarray(a) - np.asarray(b) + period / 2, period) - period / 2
    return d
