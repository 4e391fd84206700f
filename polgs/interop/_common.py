"""Helpers the layout modules share: atomic .npy/.json writes, previews, azimuth maps, view stems."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import Camera, stokes_frame
from ..atomic import save_json_atomic as save_json  # noqa: F401  (re-exported for the layouts)
from ..atomic import save_npz_atomic, write_atomic


def save_npy(path: Path, array: np.ndarray) -> None:
    def _write(tmp):
        with open(tmp, "wb") as f:
            np.save(f, array)

    write_atomic(path, _write)


def save_npz(path: Path, arrays: dict) -> None:
    save_npz_atomic(path, arrays)


def to_rgb3(img: np.ndarray) -> np.ndarray:
    """[H, W, C] with C in {1, 3} -> [H, W, 3] (mono replicated: the foreign loaders expect RGB)."""
    if img.shape[-1] == 3:
        return img
    if img.shape[-1] == 1:
        return np.repeat(img, 3, axis=-1)
    raise ValueError(f"expected 1 or 3 colour channels, got {img.shape[-1]}")


def preview_u8(s0: np.ndarray, white: float) -> np.ndarray:
    """8-bit RGB preview of s0 [H, W, C]: s0 / white, gamma 1/2.2 (the loaders only need its size/count)."""
    x = np.clip(to_rgb3(s0) / max(white, 1e-12), 0, 1) ** (1 / 2.2)
    return np.round(x * 255).astype(np.uint8)


def image_azimuth(camera: Camera, vec: np.ndarray) -> np.ndarray:
    """Azimuth in [0, π) of world vectors [H, W, 3] projected on the camera's image plane, clockwise from
    image right as displayed (OpenCV x right, y down) — NeRSP/MVAS's `input_azimuth_maps` convention."""
    r1, r2 = camera.w2c[0, :3], camera.w2c[1, :3]
    return np.mod(np.arctan2(vec @ r2, vec @ r1), np.pi)


def aop_direction(camera: Camera, aop: np.ndarray) -> np.ndarray:
    """World 3D direction [H, W, 3] of a linear polarization with AoP `aop` [H, W] in our frame."""
    _, d = camera.pixel_rays()
    x, y = stokes_frame(d, camera.up_world)
    return np.cos(aop)[..., None] * x + np.sin(aop)[..., None] * y


def int_stems(folder: Path, suffix: str) -> list[str]:
    """File stems in `folder` with `suffix`, ordered by integer value when all are integers."""
    stems = [p.name[: -len(suffix)] for p in folder.iterdir() if p.name.endswith(suffix) and not p.name.startswith(".")]
    if stems and all(s.isdigit() for s in stems):
        return sorted(stems, key=int)
    return sorted(stems)
