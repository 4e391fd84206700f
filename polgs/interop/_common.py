"""Helpers the layout modules share: atomic .npy/.json writes, previews, azimuth maps, view stems."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..camera import Camera, stokes_frame
from ..commandline import one_line
from ..dataset import DatasetError
from ..names import safe_name
from ..atomic import save_json_atomic as save_json  # noqa: F401  (re-exported for the layouts)
from ..atomic import save_npz_atomic, write_atomic


def save_npy(path: Path, array: np.ndarray) -> None:
    def _write(tmp):
        with open(tmp, "wb") as f:
            np.save(f, array)

    write_atomic(path, _write)


def start_export(ds, out, frame: str, flavor: str, flavors, bbox=None, shared_k: bool = True
                 ) -> tuple[Path, np.ndarray, np.ndarray]:
    """The checks and set-up every foreign-layout writer starts with: (out folder, scale_mat, world z axis
    of the normalised world). `frame` must be one of frames.FRAMES and `flavor` one of `flavors`
    (ValueError naming the option); bbox (default: the dataset's meta bbox) sizes the scale_mat; with
    `shared_k` a warning says that the views' intrinsics differ (NeRSP's loader takes view 0's K)."""
    from .frames import check_frame, world_z_axis
    from .idr import scale_mat_for

    check_frame(frame)
    if flavor not in flavors:
        raise ValueError(f"flavor must be one of {tuple(flavors)}, got {flavor!r}")
    cams = [v.camera for v in ds.views]
    if shared_k and any(not np.allclose(c.K, cams[0].K) for c in cams):
        warnings.warn("views have different intrinsics; NeRSP's loader uses view 0's K for all views")
    S = scale_mat_for(cams, bbox if bbox is not None else ds.meta.get("bbox"))
    return Path(out), S, world_z_axis(S)


def export_view_camera(arrays: dict, key: str, camera: Camera, scale_mat: np.ndarray, frame: str, z, mask) -> int:
    """Add a view's world_mat_<key> / scale_mat_<key> to `arrays`; the number of masked pixels whose
    `frame` is undefined there (world_z frame looking along z; 0 for the other frames)."""
    from .frames import rotation_to_frame
    from .idr import world_mat

    arrays[f"world_mat_{key}"] = world_mat(camera)
    arrays[f"scale_mat_{key}"] = scale_mat
    return int(rotation_to_frame(camera, frame, z)[1][mask].sum()) if frame == "world_z" else 0


def write_azimuth_maps(paths, azimuth: np.ndarray, mask: np.ndarray) -> None:
    """NeRSP/MVAS `input_azimuth_maps` PNGs: 16-bit RGBA, RGB = azimuth·65535/π (0 off the mask),
    alpha = mask; the same image to every path."""
    from .codecs import write_png

    a16 = np.round(np.where(mask, azimuth, 0.0) / np.pi * 65535).astype(np.uint16)
    rgba = np.stack([a16, a16, a16, np.where(mask, 65535, 0).astype(np.uint16)], -1)
    for p in paths:
        write_png(p, rgba)


def preview_white(s0: np.ndarray, mask: np.ndarray) -> float:
    """The white point of the previews: the 99th percentile of s0 [H, W, C] inside the mask (1 if empty)."""
    inside = to_rgb3(s0)[mask]
    return float(np.percentile(inside, 99)) if inside.size else 1.0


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


def load_npy(path: Path, what: str = "array") -> np.ndarray:
    """A layout's .npy file (never pickles); DatasetError naming the file when it is missing, empty,
    truncated or no .npy at all."""
    if not path.is_file():
        raise DatasetError(f"missing {what} file {path}")
    try:
        return np.load(path, allow_pickle=False)
    except Exception as e:  # EOFError (empty), ValueError (truncated, not .npy, pickled), OSError
        detail = "empty file" if path.stat().st_size == 0 else one_line(e)
        raise DatasetError(f"{path} is not a readable .npy array ({detail})") from None


def view_stem(path: Path, suffix: str) -> str:
    """The view name a layout's file `path` (ending in `suffix`) stands for; DatasetError naming the file
    when it is no safe name (polgs/names.py: it becomes renders/<name>.exr and the like)."""
    return safe_name(path.name[: -len(suffix)], str(path), "view name", DatasetError)


def int_stems(folder: Path, suffix: str) -> list[str]:
    """File stems in `folder` with `suffix` (hidden files left out), ordered by integer value when all are
    integers; each a safe view name (`view_stem`)."""
    stems = [view_stem(p, suffix) for p in folder.iterdir() if p.name.endswith(suffix) and not p.name.startswith(".")]
    if stems and all(s.isdigit() for s in stems):
        return sorted(stems, key=int)
    return sorted(stems)
