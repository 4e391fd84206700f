"""Quaternion maths on the numpy side, once: polgs's quaternions are (w, x, y, z) (scalar first, as 3DGS
stores them and the rasterizer reads them); scipy's Rotation does the work (it is scalar last).

A surfel's rotation R has its two tangent axes in columns 0 and 1 and its normal in column 2.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) [N, 4] of any non-zero norm to rotation matrices [N, 3, 3]."""
    q = np.asarray(q, np.float64).reshape(-1, 4)
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix().reshape(-1, 3, 3)


def matrix_to_quat(Rm: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] to unit quaternions (w, x, y, z) [N, 4] with w >= 0."""
    q = Rotation.from_matrix(np.asarray(Rm, np.float64).reshape(-1, 3, 3)).as_quat(canonical=True)
    return q[:, [3, 0, 1, 2]]


def quat_from_normals(n: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """Quaternions (w, x, y, z) [N, 4] whose rotation's third column is the unit normal n [N, 3].

    The in-plane angle is random when rng is given, else fixed: only the normal matters for a round surfel.
    """
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(helper, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    if rng is not None:
        a = rng.uniform(0, 2 * np.pi, len(n))[:, None]
        t2 = np.cross(n, t1)
        t1 = np.cos(a) * t1 + np.sin(a) * t2
    t2 = np.cross(n, t1)
    return matrix_to_quat(np.stack([t1, t2, n], axis=-1))  # columns


def quat_normals(q: np.ndarray) -> np.ndarray:
    """Unit normals [N, 3] (the rotation's third column) of quaternions (w, x, y, z) [N, 4]."""
    return quat_to_matrix(q)[:, :, 2]
