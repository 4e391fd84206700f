"""NeRSP's SMVP3D / RMVP3D layout (also what the official PolGS loader reads for those datasets).

What the official loaders read (NeRSP models/dataio/ours_data.py, data_type ours_synthetic/ours_real;
PolGS scene/dataset_readers.py readSMVP3D/readREALWORLD, npy branch):

    image/0000.png ...              NeRSP: view count = len(os.listdir(image/)); 8-bit colour
    train/0000.png ...              PolGS: view count = number of png/jpg here; stems must be integers
    s0/0000.npy s1/ s2/             float [H, W, 3] each; 0-based, 4 digits (both)
    input_azimuth_maps/0000.png     NeRSP: 16-bit RGBA; RGB = azimuth·65535/π, alpha = mask (nonzero)
    train_input_azimuth_maps/*.png  PolGS: same images, matched by sorted order; alpha is the mask
    cameras.npz                     world_mat_k, scale_mat_k, k = 0.. (PolGS first tries 01.. 1-based)

Scaling: NeRSP multiplies s0, s1, s2 by 0.5 on load; PolGS uses them as stored. We read and write them as
the standard Stokes vector (s0 = total intensity), unscaled. NeRSP takes K from view 0 for every view.
The Stokes are in the `world_z` frame (see frames.py); the azimuth map is the image-plane azimuth of the
normal, clockwise from image right (defined by NeRSP models/dataio/ours_data.py: tangent r1 sin a - r2 cos a ⊥ n).
polgs extension (ignored by both loaders): normal/0000.npy world normals [H, W, 3]; polgs_export.json.

RMVP3D as released stores the Stokes as images_stokes/0000.npz with keys S0, S1, S2 (each [H, W, 3])
instead of s0/ s1/ s2/ (PolGS issue #3); the reader takes that too. Its maintainers state there that
RMVP3D's coordinate system is PANDORA's and that it is read with PolGS's readREALWORLD (no SMVP3D camera
rotation), so it gets the same Stokes frame as PANDORA data: `world_z` by default (docs/interop.md).
"""

from __future__ import annotations

import os
import warnings
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np

from ..dataset import RGB, DatasetError
from ..stokes import aop
from ._common import (
    aop_direction,
    export_view_camera,
    image_azimuth,
    int_stems,
    load_npy,
    preview_u8,
    preview_white,
    save_json,
    save_npy,
    save_npz,
    start_export,
    to_rgb3,
    write_azimuth_maps,
)
from .codecs import read_png, write_png
from .frames import check_frame, Frame, from_frame, to_frame, world_z_axis
from .idr import read_cameras_npz
from .memory import MemoryDataset, MemoryView, bbox_from_scale_mat, has_kind

LAYOUT = "nersp"

Flavor = Literal["both", "nersp", "polgs"]
FLAVORS = ("both", "nersp", "polgs")


RMVP3D_DIR = "images_stokes"  # RMVP3D: images_stokes/NNNN.npz with S0, S1, S2


def _npz_stems(root: Path) -> list[str]:
    d = root / RMVP3D_DIR
    if not d.is_dir():
        return []
    stems = int_stems(d, ".npz")
    return [s for s in stems if s.isdigit()]


def is_nersp(root: Path) -> bool:
    npy = (root / "s0").is_dir() and (root / "s1").is_dir() and (root / "s2").is_dir() and any(
        (root / "s0").glob("*.npy")
    )
    return npy or bool(_npz_stems(root))


def _load_npz_stokes(root: Path, stem: str) -> list[np.ndarray]:
    path = root / RMVP3D_DIR / f"{stem}.npz"
    try:
        with np.load(path) as z:
            missing = [k for k in ("S0", "S1", "S2") if k not in z.files]
            if missing:
                raise DatasetError(f"{path} lacks {missing} (has {sorted(z.files)})")
            comps = [z[k].astype(np.float32) for k in ("S0", "S1", "S2")]
    except DatasetError:
        raise
    except Exception as e:  # truncated or not an npz
        raise DatasetError(f"{path} is not a readable .npz ({type(e).__name__}: {e})") from None
    return [c[..., None] if c.ndim == 2 else c for c in comps]


def _load_npy(path: Path) -> np.ndarray:
    a = load_npy(path, "Stokes").astype(np.float32)
    if a.ndim not in (2, 3):
        raise DatasetError(f"{path} holds a {a.ndim}-d array, expected [H, W] or [H, W, C] Stokes")
    return a[..., None] if a.ndim == 2 else a


def _load_stokes(root: Path, stem: str, camera, frame: Frame, z_axis, scale: float, npz: bool = False) -> np.ndarray:
    comps = _load_npz_stokes(root, stem) if npz else [_load_npy(root / f"s{k}" / f"{stem}.npy") for k in range(3)]
    shapes = {c.shape for c in comps}
    if len(shapes) != 1:
        raise DatasetError(f"{root}: s0/s1/s2 of view {stem} differ in shape: {sorted(shapes)}")
    H, W, C = comps[0].shape
    if (H, W) != (camera.height, camera.width):
        raise DatasetError(f"{root}/s0/{stem}.npy is {W}x{H}, expected {camera.width}x{camera.height}")
    s = np.stack(comps + [np.zeros_like(comps[0])]) * np.float32(scale)
    return from_frame(s, camera, frame, z_axis)


def _load_alpha_mask(path: Path, H: int, W: int) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"missing mask image {path}")
    a = read_png(path)
    m = a[..., -1] if a.shape[-1] in (2, 4) else a[..., 0]
    if m.shape != (H, W):
        raise DatasetError(f"mask {path} is {m.shape[1]}x{m.shape[0]}, expected {W}x{H}")
    return m > 0


def _load_normal(path: Path) -> np.ndarray:
    return load_npy(path, "normal").astype(np.float32)


def read_nersp(root: str | os.PathLike, frame: Frame = "world_z", scale: float = 1.0) -> MemoryDataset:
    """Open a NeRSP SMVP3D/RMVP3D folder (NeRSP's or PolGS's file names) as Stokes in our frame.

    frame: the frame the stored Stokes are in — 'world_z' (what the NeRSP/PolGS models assume; default),
    'camera' (straight from a polarization sensor), or 'ours'. scale multiplies s0..s2 as read.
    """
    root = Path(root)
    check_frame(frame)
    if not is_nersp(root):
        raise DatasetError(f"{root} is not a NeRSP layout (needs s0/, s1/, s2/ with .npy files, or RMVP3D's "
                           f"{RMVP3D_DIR}/NNNN.npz)")
    npz = not (root / "s0").is_dir()
    stems = _npz_stems(root) if npz else int_stems(root / "s0", ".npy")
    first = _load_npz_stokes(root, stems[0])[0] if npz else _load_npy(root / "s0" / f"{stems[0]}.npy")
    H, W, C = first.shape
    names, cams, scales = read_cameras_npz(root / "cameras.npz", W, H)
    if len(cams) < len(stems):
        raise DatasetError(f"{root}/cameras.npz has {len(cams)} cameras for {len(stems)} views")
    if len(cams) > len(stems):
        warnings.warn(f"{root}: cameras.npz has {len(cams)} cameras, s0/ {len(stems)} views; using the first")
    if (root / "input_azimuth_maps").is_dir():
        mask_paths = [root / "input_azimuth_maps" / f"{s}.png" for s in stems]
    elif (root / "train_input_azimuth_maps").is_dir():
        found = sorted((root / "train_input_azimuth_maps").glob("*.png"))
        if len(found) < len(stems):
            raise DatasetError(f"{root}/train_input_azimuth_maps has {len(found)} images for {len(stems)} views")
        mask_paths = found[: len(stems)]
    elif (root / "mask").is_dir():
        mask_paths = [root / "mask" / f"{s}.png" for s in stems]
    else:
        raise DatasetError(f"{root}: no masks (input_azimuth_maps/, train_input_azimuth_maps/ or mask/)")
    views = []
    for i, stem in enumerate(stems):
        cam, S = cams[i], scales[i]
        z = world_z_axis(S)
        loaders = {
            "stokes": partial(_load_stokes, root, stem, cam, frame, z, scale, npz),
            "mask": partial(_load_alpha_mask, mask_paths[i], H, W),
        }
        if (root / "normal" / f"{stem}.npy").is_file():
            loaders["normal"] = partial(_load_normal, root / "normal" / f"{stem}.npy")
        views.append(MemoryView(name=stem, camera=cam, loaders=loaders))
    meta = {
        "source": {"layout": LAYOUT, "variant": "rmvp3d-npz" if npz else "npy", "path": str(root),
                   "stokes_frame": frame, "scale": scale},
        "colors": list(RGB) if C == 3 else ["Y"] if C == 1 else [f"C{j}" for j in range(C)],
        "scale_mat": scales[0].tolist(),
        "bbox": bbox_from_scale_mat(scales[0]),
    }
    return MemoryDataset(views=views, meta=meta, root=root)


def azimuth_map(ds, i: int, stokes_ours: np.ndarray | None = None) -> np.ndarray:
    """NeRSP azimuth [H, W] in [0, π): of the GT normal when the dataset has one, else of the AoP
    (diffuse reading; NeRSP uses a and a + π/2 alike, so the specular π/2 ambiguity does not matter)."""
    cam = ds.views[i].camera
    if has_kind(ds, i, "normal"):
        return image_azimuth(cam, ds.normal(i).astype(np.float64))
    s = ds.stokes(i) if stokes_ours is None else stokes_ours
    a = aop(s[1].sum(-1).astype(np.float64), s[2].sum(-1).astype(np.float64))
    return image_azimuth(cam, aop_direction(cam, a))


def write_nersp(ds, out: str | os.PathLike, *, frame: Frame = "world_z", flavor: Flavor = "both", bbox=None,
                   exposure: float = 1.0) -> Path:
    """Write a DatasetLike in NeRSP's SMVP3D/RMVP3D layout that the official NeRSP and PolGS loaders read.

    frame: the frame to store Stokes in ('world_z' for their models). flavor: 'nersp' writes image/ and
    input_azimuth_maps/, 'polgs' train/ and train_input_azimuth_maps/, 'both' (default) all four.
    bbox: object box [[lo], [hi]] for scale_mat (default: the dataset's meta bbox, else estimated from the
    cameras). exposure multiplies the stored Stokes (PolGS fits s0 with sigmoid colours: keep s0 <~ 1).
    Views are renamed 0000, 0001, ... in dataset order. Returns the output folder.
    """
    out, S, z = start_export(ds, out, frame, flavor, FLAVORS, bbox)
    img_dirs = {"both": ["image", "train"], "nersp": ["image"], "polgs": ["train"]}[flavor]
    az_dirs = {"both": ["input_azimuth_maps", "train_input_azimuth_maps"], "nersp": ["input_azimuth_maps"],
               "polgs": ["train_input_azimuth_maps"]}[flavor]
    arrays, degenerate = {}, 0
    white = None
    for i, v in enumerate(ds.views):
        stem = f"{i:04d}"
        s_ours = np.asarray(ds.stokes(i), np.float32) * np.float32(exposure)
        s = to_frame(s_ours, v.camera, frame, z)
        for k in range(3):
            save_npy(out / f"s{k}" / f"{stem}.npy", to_rgb3(s[k]).astype(np.float32))
        mask = np.asarray(ds.mask(i), bool)
        write_azimuth_maps([out / d / f"{stem}.png" for d in az_dirs], azimuth_map(ds, i, s_ours), mask)
        white = preview_white(s[0], mask) if white is None else white
        prev = preview_u8(s[0], white)
        for d in img_dirs:
            write_png(out / d / f"{stem}.png", prev)
        if has_kind(ds, i, "normal"):
            save_npy(out / "normal" / f"{stem}.npy", np.asarray(ds.normal(i), np.float32))
        degenerate += export_view_camera(arrays, str(i), v.camera, S, frame, z, mask)
    save_npz(out / "cameras.npz", arrays)
    save_json(out / "polgs_export.json", {
        "written_by": "polgs.interop.write_nersp", "layout": LAYOUT, "stokes_frame": frame,
        "world_z_axis": z.tolist(), "exposure": exposure, "views": [v.name for v in ds.views],
        "degenerate_frame_pixels": degenerate,
        "note": "s0/s1/s2 unscaled (NeRSP halves them on load); normal/ is a polgs extension",
    })
    if degenerate:
        warnings.warn(f"{degenerate} masked pixels look along world z: their world-z Stokes frame is undefined")
    return out
