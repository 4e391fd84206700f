"""The two lat-long (equirectangular) layouts polgs meets, written once (docs/conventions.md, "Lat-long maps").

polgs's layout: every environment image polgs writes or reads (a dataset's GT `envmap.exr`, a run's
learned `envmap.exr`), so they compare pixel for pixel. World z is up. Pixel (row j, column i) of an
H x W image holds the radiance arriving from world direction d = (sin θ cos φ, sin θ sin φ, cos θ)
with θ = π (j + ½) / H (the top row is next to +z) and φ = 2π (i + ½) / W, counter-clockwise from +x
seen from above. `latlong_directions`, `latlong_lookup`.

Mitsuba's layout: what Mitsuba 3's `envmap` emitter (3.9) reads, in the emitter's local frame (+y up):
pixel (row j, col i) looks along d_local = (sin θ sin φ, cos θ, -sin θ cos φ) with φ = 2π (i + ½) / W
(columns pixel-centred and periodic) and θ = π j / (H - 1) (the first and last rows lie *on* the poles);
world = to_world · d_local. The plugin looks up bilinearly with u = atan2(x, -z) / 2π, v = acos(y) / π
(tests compare it with Mitsuba's `envmap.eval`, also at the seam u = 0).
`mitsuba_latlong_directions`, `mitsuba_latlong_lookup`.

Image sizes are keyword-only (`height=`, `width=`), so the two layouts cannot be called with swapped
arguments.
"""

from __future__ import annotations

import numpy as np


def _bilinear_periodic(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of img [H, W, C] at continuous pixel coordinates (x periodic, y clamped)."""
    H, W = img.shape[:2]
    y = np.clip(y, 0, H - 1)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), max(H - 2, 0))
    wx = (x - x0)[..., None]
    wy = (y - y0)[..., None]
    y1 = np.minimum(y0 + 1, H - 1)
    xa, xb = x0 % W, (x0 + 1) % W
    return ((1 - wy) * ((1 - wx) * img[y0, xa] + wx * img[y0, xb])
            + wy * ((1 - wx) * img[y1, xa] + wx * img[y1, xb]))


# ------------------------------------------------------------------------------------- polgs layout
def latlong_directions(*, height: int, width: int) -> np.ndarray:
    """World direction [H, W, 3] of each pixel centre of an H x W polgs lat-long image."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2 * np.pi * (np.arange(width) + 0.5) / width
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)


def latlong_lookup(image: np.ndarray, d_world: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a polgs lat-long image [H, W, C] along world directions [..., 3] (u periodic)."""
    img = np.asarray(image, np.float64)
    H, W = img.shape[:2]
    d = np.asarray(d_world, np.float64)
    u = np.mod(np.arctan2(d[..., 1], d[..., 0]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(d[..., 2] / np.linalg.norm(d, axis=-1), -1, 1)) / np.pi
    return _bilinear_periodic(img, u * W - 0.5, v * H - 0.5).astype(np.float32)


# ----------------------------------------------------------------------------------- Mitsuba layout
def mitsuba_latlong_directions(*, height: int, width: int, to_world: np.ndarray | None = None) -> np.ndarray:
    """Direction [H, W, 3] Mitsuba's envmap assigns to each pixel of an H x W image: local (+y up), or
    world when `to_world` (the emitter's rotation, [3, 3] or [4, 4]) is given."""
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    theta = np.pi * np.arange(height) / max(height - 1, 1)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(th) * np.sin(ph), np.cos(th), -np.sin(th) * np.cos(ph)], -1)
    if to_world is not None:
        d = d @ np.asarray(to_world, np.float64)[:3, :3].T
    return d


def mitsuba_latlong_lookup(image: np.ndarray, d: np.ndarray, *, to_world: np.ndarray | None = None) -> np.ndarray:
    """The radiance Mitsuba's envmap returns from image [H, W, C] along directions d [..., 3] (float64):
    local directions, or world ones when `to_world` (the emitter's rotation) is given."""
    img = np.asarray(image, np.float64)
    H, W = img.shape[:2]
    d = np.asarray(d, np.float64)
    if to_world is not None:
        R = np.asarray(to_world, np.float64)[:3, :3]
        d = d @ np.linalg.inv(R).T  # world -> local
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    u = np.mod(np.arctan2(d[..., 0], -d[..., 2]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(d[..., 1], -1, 1)) / np.pi
    return _bilinear_periodic(img, u * W - 0.5, v * (H - 1))
