"""An in-memory dataset with the interface of `polgs.dataset.Dataset`, returned by the foreign readers.

`DatasetLike` is the protocol both satisfy (what `polgs fit` and the writers use): `views` (each with a
`.name` and a `.camera`), `meta`, `width`, `height`, `colors`, `ior`, `len()`, `stokes(i)` [4, H, W, C] in
our per-pixel frame, `mask(i)` bool [H, W], and optional `normal(i)` / `depth(i)` (DatasetError when the
layout has none; `has(i, kind)` says beforehand).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from ..camera import Camera
from ..dataset import RGB, Dataset, DatasetError, DatasetWriter, MetaProperties
from ..names import safe_name


@runtime_checkable
class DatasetLike(Protocol):
    views: list
    meta: dict

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...

    @property
    def colors(self) -> tuple[str, ...]: ...

    def __len__(self) -> int: ...

    def stokes(self, i: int) -> np.ndarray: ...

    def mask(self, i: int) -> np.ndarray: ...


Loader = Callable[[], np.ndarray]


@dataclass
class MemoryView:
    """A view of a MemoryDataset: name, camera and lazy loaders per kind ('stokes', 'mask', 'normal', ...)."""

    name: str
    camera: Camera
    loaders: dict[str, Loader] = field(default_factory=dict)

    @property
    def files(self) -> dict[str, str]:  # same shape as View.files, for code that only checks kinds
        return {k: f"<memory:{k}>" for k in self.loaders}


@dataclass
class MemoryDataset(MetaProperties):
    """A dataset held as loaders; stokes(i) etc. call them (a reader decides when files are read)."""

    views: list[MemoryView]
    meta: dict = field(default_factory=dict)
    root: Path | None = None

    def __post_init__(self) -> None:
        if not self.views:
            raise DatasetError(f"{self.root or 'dataset'} has no views")
        for v in self.views:  # the readers name the file a bad name came from; this is the backstop
            safe_name(v.name, str(self.root or "dataset"), "view name", DatasetError)
        self.meta.setdefault("width", self.views[0].camera.width)
        self.meta.setdefault("height", self.views[0].camera.height)
        self.meta.setdefault("colors", list(RGB))

    @property
    def mesh_path(self) -> Path | None:
        return None

    @property
    def envmap_path(self) -> Path | None:
        return None

    def has(self, i: int, kind: str) -> bool:
        return kind in self.views[i].loaders

    def _get(self, i: int, kind: str) -> np.ndarray:
        v = self.views[i]
        if kind not in v.loaders:
            raise DatasetError(f"view {v.name} of {self.root or 'dataset'} has no {kind!r} image")
        return v.loaders[kind]()

    def stokes(self, i: int) -> np.ndarray:
        """Stokes image [4, H, W, C] in our per-pixel camera frame."""
        return self._get(i, "stokes")

    def mask(self, i: int) -> np.ndarray:
        """Object mask, bool [H, W]."""
        return self._get(i, "mask")

    def normal(self, i: int) -> np.ndarray:
        """World-space unit normals [H, W, 3] (world of the cameras), zero outside the mask."""
        return self._get(i, "normal")

    def depth(self, i: int) -> np.ndarray:
        return self._get(i, "depth")


def has_kind(ds, i: int, kind: str) -> bool:
    """Whether view i of any DatasetLike has images of `kind` (e.g. 'normal')."""
    if hasattr(ds, "has"):
        return ds.has(i, kind)
    return kind in ds.views[i].files


def save_as_polgs(ds, out: str | os.PathLike, meta: dict | None = None) -> Dataset:
    """Write any DatasetLike as a polgs dataset (format v1) through DatasetWriter; returns it loaded."""
    import shutil

    w = DatasetWriter(Path(out), colors=tuple(ds.colors))
    names = []
    for i, v in enumerate(ds.views):
        nrm = ds.normal(i) if has_kind(ds, i, "normal") else None
        depth = ds.depth(i) if has_kind(ds, i, "depth") else None
        w.write_view(v.name, v.camera, ds.stokes(i), ds.mask(i), normal=nrm, depth=depth)
        names.append(v.name)
    keep = {k: ds.meta[k] for k in ("bbox", "material", "source", "envmap_convention") if k in ds.meta}
    for key, name in (("mesh", "mesh.ply"), ("envmap", "envmap.exr")):  # GT mesh / environment go along
        src = getattr(ds, f"{key}_path", None)
        if src is not None and Path(src).is_file():
            shutil.copyfile(src, w.root / name)
            keep[key] = name
    return w.finalize(names, {**keep, **(meta or {})})


def bbox_from_scale_mat(scale_mat: np.ndarray) -> list[list[float]]:
    """The axis-aligned box around the unit sphere that an IDR scale_mat maps into the world."""
    S = np.asarray(scale_mat, float)
    c = S[:3, 3]
    r = np.linalg.norm(S[:3, :3], axis=1)  # half-extent along each world axis of the mapped unit sphere
    return [(c - r).tolist(), (c + r).tolist()]

