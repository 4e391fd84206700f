"""PANDORA's layout (Dave et al. 2022) and the variants NeRSP and PolGS read for the PANDORA objects.

Stokes (all three loaders: PANDORA dataio/Ours.py, NeRSP ours_data.py data_type 'pandora', PolGS
dataset_readers.py hdr branch): Radiance RGBE files, 1-based two-digit view numbers,

    <stokes dir>/01_s0.hdr, 01_s0p1.hdr, 01_s0p2.hdr      s0p1 = s0 + s1, s0p2 = s0 + s2

(RGBE stores no negatives, hence the offsets). Every loader halves all three and subtracts: s0/2,
(s0p1 - s0)/2, (s0p2 - s0)/2, i.e. the standard vector up to a common 1/2 that cancels in DoP and AoP.
We read s0 = s0.hdr, s1 = s0p1 - s0, s2 = s0p2 - s0 (the standard Stokes vector) and write the inverse.

Folder names by loader:
    PANDORA  images/ (COLMAP RGB), images_stokes/, mask/01.png (RGBA, alpha > 0.5; mask_corrections/
             overrides), cameras.npz world_mat_<name>/scale_mat_<name>, pts3d.npz
    NeRSP    image/0000.png (view count), images_stokes/, input_azimuth_maps/0000.png (alpha = mask),
             cameras.npz world_mat_0.. (0-based)
    PolGS    train/ (view count), train_images_stokes/, train_input_azimuth_maps/ (alpha = mask),
             cameras.npz world_mat_01.. or world_mat_0..
The reader takes any of these. The writer writes the NeRSP and PolGS names (flavor 'both', default), or
what PANDORA's own loader reads (flavor 'pandora': images/NN.png, mask/NN.png RGBA, 1-based cameras.npz
keys world_mat_NN / scale_mat_NN, pts3d.npz) — one cameras.npz cannot serve both, since PANDORA takes every
scale_mat_* key as a view and NeRSP needs world_mat_0... PANDORA's loader hard-codes its 2448x2048
sensor and rescales every file by 1/downscale, so flavor 'pandora' takes only views of 2448/d x 2048/d
(d = 1, 2, 4, 8, 16) and writes 2448x2048 files, each pixel repeated d x d, with K x d; the rule and
what the loader does with it are in docs/interop.md, "PANDORA".
The Stokes are in the `world_z` frame the three renderers assume (frames.py); PANDORA's real captures
come straight from the sensor (polanalyser), i.e. the `camera` frame, which agrees with world_z only for
level, unrolled cameras in a z-up world — pass frame='camera' to read such data as measured.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import warnings
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np

from ..camera import Camera
from ..dataset import RGB, DatasetError
from ._common import (export_view_camera, preview_u8, preview_white, save_json, save_npz, start_export, to_rgb3,
                      write_azimuth_maps)
from .codecs import read_hdr, read_png, write_hdr, write_png
from .frames import check_frame, Frame, from_frame, to_frame, world_z_axis
from .idr import read_cameras_npz, world_mat
from .memory import MemoryDataset, MemoryView, bbox_from_scale_mat
from .nersp import azimuth_map

LAYOUT = "pandora"
STOKES_DIRS = ("images_stokes", "train_images_stokes")
_S0 = re.compile(r"^(\d+)_s0\.hdr$")


def _stokes_dir(root: Path) -> Path | None:
    for d in STOKES_DIRS:
        if (root / d).is_dir() and any(_S0.match(p.name) for p in (root / d).iterdir()):
            return root / d
    return None


def is_pandora(root: Path) -> bool:
    return _stokes_dir(root) is not None


def _load_stokes(sdir: Path, nn: str, camera, frame: Frame, z_axis, scale: float, step: int = 1) -> np.ndarray:
    comps = []
    for kind in ("s0", "s0p1", "s0p2"):
        p = sdir / f"{nn}_{kind}.hdr"
        if not p.is_file():
            raise DatasetError(f"missing Stokes image {p}")
        comps.append(read_hdr(p)[::step, ::step])
    s0, p1, p2 = comps
    if not (s0.shape == p1.shape == p2.shape):
        raise DatasetError(f"{sdir}: {nn}_s0/s0p1/s0p2 differ in size")
    if s0.shape[:2] != (camera.height, camera.width):
        raise DatasetError(f"{sdir}/{nn}_s0.hdr is {s0.shape[1]}x{s0.shape[0]}, cameras.npz/size says "
                           f"{camera.width}x{camera.height}")
    s = np.stack([s0, p1 - s0, p2 - s0, np.zeros_like(s0)]) * np.float32(scale)
    return from_frame(s, camera, frame, z_axis)


def _alpha_mask(path: Path, threshold: float, step: int = 1) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"missing mask image {path}")
    a = read_png(path)[::step, ::step]
    m = a[..., -1] if a.shape[-1] in (2, 4) else a[..., 0]
    return m > threshold * np.iinfo(m.dtype).max


def _full_mask(H: int, W: int) -> np.ndarray:
    return np.ones((H, W), bool)


def read_pandora(root: str | os.PathLike, frame: Frame = "world_z", scale: float = 1.0) -> MemoryDataset:
    """Open a PANDORA-style folder (PANDORA's, NeRSP's or PolGS's names) as Stokes in our frame.

    frame: frame of the stored Stokes ('world_z' default, 'camera' for raw sensor data, 'ours').
    scale multiplies s0..s2 as read. Masks: mask/NN.png (mask_corrections/ first), else the alpha of
    input_azimuth_maps/ or train_input_azimuth_maps/; without any, every pixel (meta says so).
    """
    root = Path(root)
    check_frame(frame)
    sdir = _stokes_dir(root)
    if sdir is None:
        raise DatasetError(f"{root} is not a PANDORA layout (needs images_stokes/ or train_images_stokes/ "
                           "with NN_s0.hdr files)")
    nns = sorted((m.group(1) for p in sdir.iterdir() if (m := _S0.match(p.name))), key=int)
    H, W = read_hdr(sdir / f"{nns[0]}_s0.hdr").shape[:2]
    _, cams, scales = read_cameras_npz(root / "cameras.npz", W, H)
    step = _sensor_repeat(root)  # our flavor-'pandora' export: every pixel repeated step x step
    if step > 1:
        H, W = H // step, W // step
        cams = [Camera(np.diag([1 / step, 1 / step, 1.0]) @ c.K, c.w2c, W, H) for c in cams]
    if len(cams) < len(nns):
        raise DatasetError(f"{root}/cameras.npz has {len(cams)} cameras for {len(nns)} views in {sdir.name}/")
    az_sorted = sorted((root / "train_input_azimuth_maps").glob("*.png")) \
        if (root / "train_input_azimuth_maps").is_dir() else []
    mask_source = None
    views = []
    for i, nn in enumerate(nns):
        cam = cams[i]
        z = world_z_axis(scales[i])
        candidates = [
            (root / "mask_corrections" / f"{int(nn):02d}.png", 0.5, "mask/"),
            (root / "mask" / f"{int(nn):02d}.png", 0.5, "mask/"),
            (root / "input_azimuth_maps" / f"{i:04d}.png", 0.0, "input_azimuth_maps/"),
        ] + ([(az_sorted[i], 0.0, "train_input_azimuth_maps/")] if i < len(az_sorted) else [])
        found = next(((p, t, src) for p, t, src in candidates if p.is_file()), None)
        if found is None:
            mask = partial(_full_mask, H, W)
            mask_source = "none (every pixel)"
        else:
            mask = partial(_alpha_mask, found[0], found[1], step)
            mask_source = mask_source or found[2]
        loaders = {"stokes": partial(_load_stokes, sdir, nn, cam, frame, z, scale, step), "mask": mask}
        views.append(MemoryView(name=nn, camera=cam, loaders=loaders))
    meta = {
        "source": {"layout": LAYOUT, "path": str(root), "stokes_dir": sdir.name, "stokes_frame": frame,
                   "scale": scale, "masks": mask_source},
        "colors": list(RGB),
        "scale_mat": scales[0].tolist(),
        "bbox": bbox_from_scale_mat(scales[0]),
    }
    if step > 1:
        meta["source"]["pandora_downscale"] = step
    return MemoryDataset(views=views, meta=meta, root=root)


def _sensor_repeat(root: Path) -> int:
    """d of a flavor-'pandora' export that polgs wrote (polgs_export.json 'pandora_downscale'), else 1."""
    p = root / "polgs_export.json"
    if not p.is_file():
        return 1
    try:
        d = json.loads(p.read_text()).get("pandora_downscale", 1)
    except (ValueError, AttributeError):
        raise DatasetError(f"{p} is not a JSON object") from None
    if d not in PANDORA_DOWNSCALES:
        raise DatasetError(f"{p}: pandora_downscale must be one of {PANDORA_DOWNSCALES}, got {d!r}")
    return int(d)


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


Flavor = Literal["both", "nersp", "polgs", "pandora"]
FLAVORS = ("both", "nersp", "polgs", "pandora")
PANDORA_SENSOR = (2448, 2048)  # W, H that PANDORA dataio/Ours.py assumes (raw_H, raw_W = 2048, 2448)
PANDORA_DOWNSCALES = (1, 2, 4, 8, 16)  # the d for which 2448/d and 2048/d are whole (their gcd is 16)


def pandora_downscale(ds) -> int:
    """The `downscale: d` at which PANDORA's own loader reads `ds` (views of 2448/d x 2048/d), or a ValueError
    stating the rule. That loader makes rays for 2448//d x 2048//d pixels and rescales every file by 1/d,
    so it reads only files of (about) the full sensor; flavor 'pandora' writes them, each pixel d x d."""
    sizes = {(v.camera.width, v.camera.height) for v in ds.views}
    W, H = next(iter(sizes))
    d = next((d for d in PANDORA_DOWNSCALES if (W * d, H * d) == PANDORA_SENSOR), None)
    if len(sizes) > 1 or d is None:
        got = " and ".join(f"{w}x{h}" for w, h in sorted(sizes))
        raise ValueError(f"flavor 'pandora': PANDORA's loader reads only 2448x2048 files, which it rescales by "
                         f"1/downscale, so the views must be 2448/d x 2048/d for d = 1, 2, 4, 8 or 16 (2448x2048, "
                         f"1224x1024, 612x512, 306x256, 153x128); these are {got}")
    return d


def _repeat(img: np.ndarray, d: int) -> np.ndarray:
    return np.repeat(np.repeat(img, d, 0), d, 1) if d > 1 else img


def _object_points(ds, n_max: int = 20000) -> np.ndarray:
    """Points on the object for PANDORA's pts3d.npz: GT depth back-projected when the dataset has it,
    else the corners of its bounding box (PANDORA keeps them as `pts3d`; its COLMAP branch centres on them)."""
    from ..mesh import backproject
    from .memory import has_kind

    pts = [backproject(ds.depth(i), np.asarray(ds.mask(i), bool), v.camera)
           for i, v in enumerate(ds.views) if has_kind(ds, i, "depth")]
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(pts) == 0:
        bbox = ds.meta.get("bbox")
        if bbox is None:
            return np.zeros((1, 3), np.float32)
        lo, hi = (np.asarray(b, float) for b in bbox)
        pts = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    if len(pts) > n_max:
        pts = pts[np.random.default_rng(0).choice(len(pts), n_max, replace=False)]
    return pts.astype(np.float32)


def write_pandora(ds, out: str | os.PathLike, *, frame: Frame = "world_z", flavor: Flavor = "both", bbox=None,
                     exposure: float = 1.0) -> Path:
    """Write a DatasetLike as PANDORA Stokes HDRs with the folder names NeRSP ('nersp') and/or PolGS
    ('polgs') read for PANDORA objects; 'both' (default) writes both (HDRs hard-linked when possible).

    s0 ≥ 0 and s0 ± s1, s0 ± s2 ≥ 0 for physical Stokes; negative values (noise) are clamped by RGBE and
    counted in polgs_export.json. RGBE keeps about 2^-8 of each pixel's largest channel. flavor 'pandora'
    needs views of 2448/d x 2048/d (`pandora_downscale`, ValueError otherwise, before anything is written)
    and writes 2448x2048 files, each pixel d x d, K x d; polgs_export.json records `pandora_downscale`.
    """
    own = flavor == "pandora"  # PANDORA's loader: 1-based names everywhere, its own K per view
    d = pandora_downscale(ds) if own else 1  # checked before anything is written
    out, S, z = start_export(ds, out, frame, flavor, FLAVORS, bbox, shared_k=not own)
    sdirs = {"both": STOKES_DIRS, "nersp": ("images_stokes",), "polgs": ("train_images_stokes",),
             "pandora": ("images_stokes",)}[flavor]
    img_dirs = {"both": ("image", "train"), "nersp": ("image",), "polgs": ("train",), "pandora": ("images",)}[flavor]
    az_dirs = {"both": ("input_azimuth_maps", "train_input_azimuth_maps"), "nersp": ("input_azimuth_maps",),
               "polgs": ("train_input_azimuth_maps",), "pandora": ()}[flavor]
    arrays, clamped, degenerate, white = {}, 0, 0, None
    for i, v in enumerate(ds.views):
        nn, stem = f"{i + 1:02d}", f"{i:04d}"
        s_ours = np.asarray(ds.stokes(i), np.float32) * np.float32(exposure)
        s = [to_rgb3(c) for c in to_frame(s_ours, v.camera, frame, z)[:3]]
        planes = {"s0": s[0], "s0p1": s[0] + s[1], "s0p2": s[0] + s[2]}
        for kind, img in planes.items():
            clamped += int((img < 0).sum())
            write_hdr(out / sdirs[0] / f"{nn}_{kind}.hdr", img, repeat=d)
            for sd in sdirs[1:]:
                _link_or_copy(out / sdirs[0] / f"{nn}_{kind}.hdr", out / sd / f"{nn}_{kind}.hdr")
        mask = np.asarray(ds.mask(i), bool)
        if az_dirs:
            write_azimuth_maps([out / d / f"{stem}.png" for d in az_dirs], azimuth_map(ds, i, s_ours), mask)
        white = preview_white(s[0], mask) if white is None else white
        for idir in img_dirs:
            write_png(out / idir / f"{nn if own else stem}.png", _repeat(preview_u8(s[0], white), d))
        if own:  # PANDORA reads the alpha of mask/NN.png (> 0.5)
            a8 = _repeat(np.where(mask, 255, 0).astype(np.uint8), d)
            write_png(out / "mask" / f"{nn}.png", np.stack([a8, a8, a8, a8], -1))
        degenerate += export_view_camera(arrays, nn if own else str(i), v.camera, S, frame, z, mask)
        if d > 1:  # PANDORA divides K by d and makes rays at integer pixels (utils/rend_util.py get_rays)
            arrays[f"world_mat_{nn}"] = world_mat(Camera(np.diag([d, d, 1.0]) @ v.camera.K, v.camera.w2c,
                                                         PANDORA_SENSOR[0], PANDORA_SENSOR[1]))
    save_npz(out / "cameras.npz", arrays)
    if own:
        save_npz(out / "pts3d.npz", {"pts3d": _object_points(ds)})
    save_json(out / "polgs_export.json", {
        "written_by": "polgs.interop.write_pandora", "layout": LAYOUT, "stokes_frame": frame,
        "flavor": flavor, "world_z_axis": z.tolist(), "exposure": exposure, "views": [v.name for v in ds.views],
        "clamped_negative_values": clamped, "degenerate_frame_pixels": degenerate,
        **({"pandora_downscale": d} if own else {}),
        "note": "s0p1 = s0 + s1, s0p2 = s0 + s2 (standard Stokes; the loaders halve them)",
    })
    if clamped:
        warnings.warn(f"{clamped} negative s0 / s0+s1 / s0+s2 values were clamped to 0 by RGBE")
    return out


__all__ = ["read_pandora", "write_pandora", "is_pandora", "pandora_downscale"]
