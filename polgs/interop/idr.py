"""IDR/NeuS `cameras.npz`, written once: the file every polgs dataset carries (`write_cameras_npz`) and
the foreign layouts' variants: key naming variants, scale_mat, and a fallback
object sphere when the dataset carries no bounding box.

world_mat_k = [K | 0] @ w2c (4x4) maps world_mat-world points to pixels; scale_mat_k maps the unit
sphere (the normalised coordinates NeRSP/PolGS/PANDORA reconstruct in: P = world_mat @ scale_mat) onto
the object's bounding sphere. Keys seen in the wild: `world_mat_0..` (NeRSP, IDR), `world_mat_01..`
(PolGS tries these first, 1-based), `world_mat_<image name>` (PANDORA). We order views by the integer
value of the key suffix (or by name when not all are integers).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import save_npz_atomic
from ..camera import Camera, decompose_projection
from ..commandline import one_line
from ..errors import DatasetError


def _suffix_order(keys: list[str], prefix: str) -> list[str]:
    sfx = [k[len(prefix) :] for k in keys if k.startswith(prefix)]
    if all(s.isdigit() for s in sfx):
        return sorted(sfx, key=int)
    return sorted(sfx)


def read_cameras_npz(
    path: str | os.PathLike, width: int, height: int
) -> tuple[list[str], list[Camera], list[np.ndarray]]:
    """(key suffixes in view order, cameras in the world_mat world, scale_mats) from a cameras.npz."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"missing camera file {path}")
    try:  # every member read here, so a truncated one is found now
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError (pickled member), OSError ...
        detail = "empty file" if path.stat().st_size == 0 else one_line(e)
        raise DatasetError(f"{path} is not a readable .npz camera file ({detail})") from None
    names = _suffix_order(list(data), "world_mat_")
    if not names:
        raise DatasetError(f"{path} holds no world_mat_* arrays (has {sorted(data)[:6]})")
    cams, scales = [], []
    for n in names:
        P = np.asarray(data[f"world_mat_{n}"])
        if P.dtype.kind not in "iuf":
            raise DatasetError(f"{path}: world_mat_{n} holds {P.dtype} values, expected numbers")
        P = P.astype(np.float64)
        if P.shape not in ((4, 4), (3, 4)):
            raise DatasetError(f"{path}: world_mat_{n} has shape {P.shape}, expected 4x4 or 3x4")
        K, R, t = decompose_projection(P[:3, :4])
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, t
        try:
            cams.append(Camera(K, w2c, width, height))
        except ValueError as e:
            raise DatasetError(f"{path}: world_mat_{n}: {e}") from None
        S = np.asarray(data.get(f"scale_mat_{n}", np.eye(4)))
        if S.shape != (4, 4) or S.dtype.kind not in "iuf":
            raise DatasetError(f"{path}: scale_mat_{n} must be a 4x4 array of numbers, got {S.dtype} {S.shape}")
        scales.append(S.astype(np.float64))
    return names, cams, scales


def scale_mat_for(cameras: list[Camera], bbox=None) -> np.ndarray:
    """scale_mat mapping the unit sphere onto the object: from bbox (as DatasetWriter does: centre and
    1.1 x half-diagonal) or, without one, a sphere around the point nearest to all optical axes that every
    camera sees whole (radius = 0.9 x the smallest distance x sin(half the narrower field of view))."""
    if bbox is not None:
        return bbox_scale_mat(bbox)
    else:
        A, b = np.zeros((3, 3)), np.zeros(3)
        for c in cameras:
            z = c.w2c[2, :3]
            M = np.eye(3) - np.outer(z, z)
            A += M
            b += M @ c.center
        centre = np.linalg.lstsq(A, b, rcond=None)[0]
        radius = np.inf
        for c in cameras:
            dist = np.linalg.norm(c.center - centre)
            half = min(np.arctan2(c.width / 2, c.K[0, 0]), np.arctan2(c.height / 2, c.K[1, 1]))
            radius = min(radius, 0.9 * dist * np.sin(half))
    return _sphere_mat(centre, radius)


def _sphere_mat(centre, radius) -> np.ndarray:
    S = np.eye(4)
    S[:3, :3] *= radius
    S[:3, 3] = centre
    return S


def bbox_scale_mat(bbox) -> np.ndarray:
    """scale_mat of a bounding box [lo, hi]: the sphere at its centre with 1.1 x its half-diagonal."""
    lo, hi = np.asarray(bbox[0], float), np.asarray(bbox[1], float)
    return _sphere_mat((lo + hi) / 2, np.linalg.norm(hi - lo) / 2 * 1.1)


def world_mat(camera: Camera) -> np.ndarray:
    """world_mat = [K | 0] @ w2c (4x4)."""
    K4 = np.eye(4)
    K4[:3, :3] = camera.K
    return K4 @ camera.w2c


def write_cameras_npz(path: str | os.PathLike, cameras: list[Camera], bbox=None) -> None:
    """A polgs dataset's cameras.npz, atomically: world_mat_i and scale_mat_i (from bbox as
    `bbox_scale_mat`, identity when no bbox is known), i = 0.. in view order."""
    S = bbox_scale_mat(bbox) if bbox is not None else np.eye(4)
    arrays = {}
    for i, cam in enumerate(cameras):
        arrays[f"world_mat_{i}"] = world_mat(cam)
        arrays[f"scale_mat_{i}"] = S
    save_npz_atomic(path, arrays)
