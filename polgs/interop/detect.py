"""Which layout a folder holds, and one entry point that opens any of them.

'polgs'   our dataset format v1 (dataset.json; also an interrupted render's views/ markers)
'nersp'   NeRSP SMVP3D/RMVP3D: s0/ s1/ s2/ *.npy (NeRSP's or the official PolGS code's file names)
'pandora' PANDORA: images_stokes/ or train_images_stokes/ NN_s0.hdr (PANDORA's, NeRSP's or PolGS's names)
'raw'     raw polarization-mosaic frames: raw/ or images_raw/ *.png|npy|raw + cameras.npz
Checked in that order; a folder matching none gets a DatasetError that says what each layout needs.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from ..dataset import DatasetError, load_dataset
from .nersp import is_nersp, read_nersp
from .pandora import is_pandora, read_pandora
from .raw import is_raw, read_raw

Layout = Literal["polgs", "nersp", "pandora", "raw"]
LAYOUTS = ("polgs", "nersp", "pandora", "raw")

_NEEDS = {
    "polgs": "dataset.json (polgs format v1)",
    "nersp": "s0/, s1/, s2/ with NNNN.npy (or RMVP3D's images_stokes/NNNN.npz) and cameras.npz",
    "pandora": "images_stokes/ or train_images_stokes/ with NN_s0.hdr, NN_s0p1.hdr, NN_s0p2.hdr and cameras.npz",
    "raw": "raw/ or images_raw/ with mosaic .png/.npy/.raw frames and cameras.npz",
}


def detect_layout(folder: str | os.PathLike) -> Layout:
    """'polgs' | 'nersp' | 'pandora' | 'raw'; DatasetError (listing what each needs) when none fits."""
    root = Path(folder)
    if not root.is_dir():
        raise DatasetError(f"no dataset folder at {root}")
    if (root / "dataset.json").is_file() or (root / "views").is_dir():
        return "polgs"
    if is_nersp(root):
        return "nersp"
    if is_pandora(root):
        return "pandora"
    if is_raw(root):
        return "raw"
    listing = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())[:12]
    needs = "; ".join(f"{k}: {v}" for k, v in _NEEDS.items())
    raise DatasetError(f"{root} holds no known dataset layout (found {listing}). Known layouts — {needs}")


def open_any(folder: str | os.PathLike, format: Layout | None = None, verify: bool = True, **kwargs):
    """Open a dataset of any known layout (detected unless `format` is given).

    kwargs go to the layout's reader (e.g. frame='camera', scale=0.5 for nersp/pandora; pattern=...,
    demosaic_method='bin' for raw). `verify`: a polgs dataset's files are checked against their recorded
    SHA-256s as they are read (the foreign layouts record none). Returns a polgs Dataset or a MemoryDataset
    (same interface)."""
    layout = format or detect_layout(folder)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; expected one of {LAYOUTS}")
    if layout == "polgs":
        if kwargs:
            raise TypeError(f"the polgs layout takes no reader options, got {sorted(kwargs)}")
        return load_dataset(folder, verify=verify)
    return {"nersp": read_nersp, "pandora": read_pandora, "raw": read_raw}[layout](folder, **kwargs)
