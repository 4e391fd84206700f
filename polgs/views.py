"""Training views: a dataset checked and loaded into host arrays, and per-view Dr.Jit buffers.

Everything that can be wrong with the input is found here, before training starts, with a message
that names the view and the file.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from . import backend
from .camera import Camera
from .dataset import DatasetError
from .imageops import SSIMTarget


@dataclass
class TrainView:
    """One view's ground truth on the host (float32)."""

    name: str
    camera: Camera
    s: np.ndarray  # [3, H, W, C] s0, s1, s2
    mask: np.ndarray  # [H, W] bool


def load_views(dataset, scale: float = 1.0) -> list[TrainView]:
    """Read and validate every view of a dataset (anything with views, stokes(i), mask(i))."""
    if len(dataset.views) == 0:
        raise DatasetError("the dataset has no views")
    out = []
    centres = []
    for i, v in enumerate(dataset.views):
        s = dataset.stokes(i)
        if s.shape[0] < 3:
            raise DatasetError(f"view {v.name}: Stokes image lacks s1/s2 (has {s.shape[0]} components)")
        if s.shape[-1] not in (1, MODEL_CHANNELS):
            raise DatasetError(f"view {v.name}: Stokes images have {s.shape[-1]} colour channels; polgs fits "
                               "1 (mono) or 3 (RGB)")
        if not np.isfinite(s[:3]).all():
            raise DatasetError(f"view {v.name}: Stokes image contains NaN or inf")
        m = dataset.mask(i)
        if m.shape != s.shape[1:3]:
            raise DatasetError(f"view {v.name}: mask is {m.shape[::-1]}, Stokes image is {s.shape[2:0:-1]}")
        if not m.any():
            raise DatasetError(f"view {v.name}: the mask is empty (the object is not in view)")
        cam = v.camera
        if (cam.height, cam.width) != m.shape:
            raise DatasetError(f"view {v.name}: camera is {cam.width}x{cam.height}, images are "
                               f"{m.shape[1]}x{m.shape[0]}")
        s = s[:3].astype(np.float32) * scale
        out.append(TrainView(name=v.name, camera=cam, s=s, mask=m))
        centres.append(cam.center)
    centres = np.array(centres)
    if len(out) < 2:
        raise DatasetError(f"the dataset has {len(out)} view; a reconstruction needs at least 2 (parallax)")
    if np.ptp(centres, axis=0).max() < 1e-9:
        raise DatasetError("all cameras sit at the same point: no parallax to reconstruct from")
    return out


@dataclass(kw_only=True)
class DeviceView:
    """One view's buffers on the Dr.Jit backend, built once and reused every time it is drawn."""

    camera: Camera
    s0: object  # TensorXf [H, W, C], masked (the background is black: we render none)
    s1: object
    s2: object
    mask: object  # TensorXf [H, W, 1]
    outside: object  # Float [H*W]: 1 outside the 9x9-dilated mask (the official mask loss's weight; a coarse level: the full-size one binned)
    ray_d: object  # Array3f [H*W] world ray directions (row-major pixels)
    up: object  # Array3f [1]: the camera's up vector in world coordinates (opaque: no per-view kernel)
    crop: tuple[int, int, int, int]  # (y0, y1, x0, x1): the mask's box plus a margin, for the windowed losses
    ssim_target: object  # imageops.SSIMTarget of the GT s0 (masked) inside the crop (its blurs, computed once)
    image_size: tuple[int, int] | None = None  # (W, H) of the image they are a window of (None: the camera's own)

    @property
    def area(self) -> float:
        """The fraction of the whole image these buffers cover (< 1: a `cropped_view`'s window, --render-crop)."""
        if self.image_size is None:
            return 1.0
        return self.camera.width * self.camera.height / float(self.image_size[0] * self.image_size[1])


MODEL_CHANNELS = 3  # the model's colours, environment and renders are RGB (docs/method.md, "One-channel data")


def model_channels(img: np.ndarray) -> np.ndarray:
    """A measured image [..., C] as the model's [..., 3]: RGB unchanged, one channel (a mono camera's
    intensity) replicated to R = G = B, so each model channel is fitted to the same measurement."""
    if img.shape[-1] == MODEL_CHANNELS:
        return img
    if img.shape[-1] == 1:
        return np.repeat(img, MODEL_CHANNELS, axis=-1)
    raise DatasetError(f"Stokes images have {img.shape[-1]} colour channels; polgs fits 1 (mono) or 3 (RGB)")


def data_channels(img: np.ndarray, channels: int) -> np.ndarray:
    """A model image [..., 3] in a dataset's `channels` (1: the mean of R, G, B, the model's grey; 3: as is)."""
    if channels == img.shape[-1]:
        return img
    if channels == 1:
        return img.mean(-1, keepdims=True)
    raise ValueError(f"cannot compare a {img.shape[-1]}-channel render with {channels}-channel data")


def outside_weight(mask: np.ndarray) -> np.ndarray:
    """[H, W] float32: 1 outside the 9x9-dilated mask, 0 on it (the official mask loss's weight)."""
    from scipy.ndimage import maximum_filter

    return 1.0 - maximum_filter(mask.astype(np.float32), size=9, mode="nearest")


def cropped_view(v: TrainView, window: tuple[int, int, int, int]) -> TrainView:
    """The pixel window (y0, y1, x0, x1) of v: its images cut to the window, its camera `Camera.window`."""
    y0, y1, x0, x1 = window
    return TrainView(name=v.name, camera=v.camera.window(*window), s=np.ascontiguousarray(v.s[:, y0:y1, x0:x1]),
                     mask=np.ascontiguousarray(v.mask[y0:y1, x0:x1]))


def loss_crop_view(v: TrainView) -> TrainView:
    """v cut to its `loss_crop` window (what a --render-crop step renders and trains on)."""
    return cropped_view(v, loss_crop(v.mask))


def to_device(v: TrainView, outside: np.ndarray | None = None, cropped: bool = False) -> DeviceView:
    """v's buffers on the backend; outside: the mask term's weight [H, W] (None: `outside_weight(v.mask)`;
    the coarse-to-fine levels pass the full-resolution one binned, polgs/coarse.py). cropped: the buffers
    (and the camera) of the view's `loss_crop` window only, DeviceView.area its fraction of the image
    (--render-crop; docs/method.md "Rendering the loss crop only")."""
    m = backend.ad()
    if outside is None:
        outside = outside_weight(v.mask)
    image_size = None
    if cropped:
        image_size = (v.camera.width, v.camera.height)
        y0, y1, x0, x1 = window = loss_crop(v.mask)
        v, outside = cropped_view(v, window), outside[y0:y1, x0:x1]
        crop = (0, y1 - y0, 0, x1 - x0)
    else:
        crop = loss_crop(v.mask)
    _, d = v.camera.pixel_rays()
    d = d.reshape(-1, 3).astype(np.float32)
    ray_d = m.Array3f(d[:, 0], d[:, 1], d[:, 2])
    T = m.TensorXf
    mask = T(np.ascontiguousarray(v.mask[..., None].astype(np.float32)))
    y0, y1, x0, x1 = crop
    s = [model_channels(c) for c in v.s]
    s0c = (s[0] * v.mask[..., None])[y0:y1, x0:x1]
    return DeviceView(
        camera=v.camera,
        s0=T(np.ascontiguousarray(s[0] * v.mask[..., None])),
        s1=T(np.ascontiguousarray(s[1])),
        s2=T(np.ascontiguousarray(s[2])),
        mask=mask,
        outside=m.Float(np.ascontiguousarray(outside, np.float32).reshape(-1)),
        ray_d=ray_d,
        up=m.Array3f(*(dr.opaque(m.Float, float(c)) for c in v.camera.up_world)),
        crop=crop,
        ssim_target=SSIMTarget(T(np.ascontiguousarray(s0c))),
        image_size=image_size,
    )


def loss_crop(mask: np.ndarray, margin: int = 16, quantum: int = 32) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the mask's bounding box grown by `margin` pixels, its size rounded up to a
    multiple of `quantum` (few distinct sizes, so few kernel variants), clipped to the image.

    The windowed losses (SSIM, depth-normal, curvature) are evaluated in this box only: outside it the
    masked GT is zero, so they contribute nothing but work (the trainer rescales them to the full-image
    mean, so weights keep their meaning)."""
    H, W = mask.shape
    ys, xs = np.nonzero(mask)
    out = []
    for lo, hi, n in ((ys.min(), ys.max() + 1, H), (xs.min(), xs.max() + 1, W)):
        lo, hi = max(lo - margin, 0), min(hi + margin, n)
        size = min(-(-(hi - lo) // quantum) * quantum, n)
        lo = max(min(lo, n - size), 0)
        out += [int(lo), int(lo + size)]
    return tuple(out)


def scene_extent(cameras: list[Camera]) -> tuple[np.ndarray, float]:
    """3DGS's scene extent: centre of the camera centres and 1.1 x the largest distance to it."""
    c = np.array([cam.center for cam in cameras])
    centre = c.mean(0)
    return centre, float(1.1 * np.linalg.norm(c - centre, axis=1).max())
