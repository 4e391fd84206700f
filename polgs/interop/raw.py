"""Raw frames of a division-of-focal-plane polarization camera (Sony IMX250MZR/MYR and kin) to Stokes.

Sensor layout (Sony's flyer; JAI GO-5100MP manual: "polarizers angled at 90° and 45° alternately on the
first line, 135° and 0° on the second"; PANDORA src/acquisition.py: "(0,0) is 90, (0,1) is 45, (1,0) is
135, (1,1) is 0"; polanalyser's demosaicing agrees):

    row 0:  90  45  90  45 ...
    row 1: 135   0 135   0 ...

`pattern` overrides it (2x2 angles in degrees). Angles are taken counter-clockwise from image right as
displayed (our convention: I_a = ½(s0 + s1 cos 2a + s2 sin 2a)); a sensor documented the other way round
needs handedness='cw', which negates s2. This is the one convention here not verified against a
measurement: check it once with a known polarizer (see docs/interop.md).

Demosaicing (per angle, each angle sampled on a stride-2 lattice):
- 'bilinear' (default, mono): full resolution; each angle image is the normalised convolution of its
  samples with the bilinear tent [[¼,½,¼],[½,1,½],[¼,½,¼]] (exact for intensity fields linear in x, y
  away from the border; at the border the missing neighbours are left out of the average). K unchanged.
- 'guided' (mono): bilinear, then the polarization smoothed in the Stokes domain, guided by s0: at each
  pixel p, s_k(p) = s0(p) · Σ_q w(p, q) s_k(q) / Σ_q w(p, q) s0(q) for k = 1, 2 over a 7x7 window, with
  w = exp(-|p - q|² / 2σ²) · exp(-½ ((s0(q) - s0(p)) / (τ s0(p)))²) · 1 / (1 + (|∇s0(q)| / (κ s0(q)))²),
  σ = 2 px, τ = 0.3, κ = 0.1 (GUIDED; κ trades texture edges against shading gradients, measured in
  docs/interop.md). s0 is the bilinear one. The normalised Stokes s1/s0, s2/s0 (DoP,
  AoP) are averaged over pixels of similar intensity, and pixels on an intensity edge, where the four
  angles' samples straddle it and bilinear's s1, s2 are false, are trusted little (the last factor): noise
  falls and edges (silhouettes, texture) neither mix nor spread their false polarization. Exact for
  uniform fields; it trades polarization resolution (~σ) for noise (docs/interop.md has the AoP errors).
  K unchanged.
- 'bin': one output pixel per 2x2 cell (half resolution, no interpolation, angles 1/2 pixel apart).
  K' = K scaled by ½ with cx' = (cx - ½)/2 (the cell's centre is at 2u' + ½ in sensor pixels).
- colour sensors (color='rggb', IMX250MYR: 2x2 polarizer blocks tiled in an RGGB Bayer of blocks): 'bin'
  over 4x4 cells, R from the top-left block, G the mean of the two green blocks, B bottom-right;
  K' = K/4 with cx' = (cx - 1.5)/4.
Stokes from the four images by least squares over the pattern's angles (for 0/45/90/135 this is the
usual s0 = ½ΣI, s1 = I0 - I90, s2 = I45 - I135).

Frame: a sensor-plane polarizer whose wires run along w passes E ⊥ w and ⊥ d, so the 0° analyser
(wires along the image's y) passes normalize(d × y_cam) — exactly our x_m = normalize(d × up). We
therefore take the measured Stokes as being in our per-pixel frame (frame='ours', the default). Off axis
the four analysers are not exactly 45° apart in any per-pixel frame; the alternative reading 'camera'
(image x projected ⊥ d) differs from ours by up to ~3° of AoP in the corners of a 40° field of view.

Folder layout read by `read_raw` (ours; there is no standard one):
    raw/0000.png|.npy|.raw   mosaic frames (8/16-bit grey PNG, .npy, or PANDORA's 12-bit packed .raw:
                         polgs.interop.pandora_raw; the folder may be PANDORA's name images_raw/ instead)
    cameras.npz          IDR world_mat_k (K in sensor pixels), scale_mat_k optional
    mask/0000.png        optional, at the output resolution (grey or alpha, > 50%)
    raw.json             optional: {"pattern": [[90, 45], [135, 0]], "demosaic": "bilinear", "color": "mono",
                          "black_level": 0, "white_level": 4095, "handedness": "ccw",
                          "width": 2448, "height": 2048 (the size of .raw frames; default PANDORA's)}
"""

from __future__ import annotations

import json
import os
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.ndimage import convolve

from ..camera import Camera
from ..dataset import RGB, DatasetError
from ..stokes import stokes_from_polarizer_lsq
from ._common import load_npy, view_stem
from .codecs import read_png
from .frames import check_frame, Frame, from_frame
from .idr import read_cameras_npz
from .memory import MemoryDataset, MemoryView

LAYOUT = "raw"
DEFAULT_PATTERN = ((90.0, 45.0), (135.0, 0.0))
RAW_EXTS = (".png", ".npy", ".raw")
RAW_DIRS = ("raw", "images_raw")  # ours, PANDORA's
_TENT = np.array([[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]])

Demosaic = Literal["bilinear", "guided", "bin"]
DEMOSAIC_METHODS = ("bilinear", "guided", "bin")
GUIDED = {"radius": 3, "sigma": 2.0, "tau": 0.3, "kappa": 0.1}  # 'guided': 7x7 window, spatial sigma (px),
# relative intensity range, relative gradient at which a pixel's weight halves
Color = Literal["mono", "rggb"]


def _check_pattern(pattern) -> np.ndarray:
    p = np.asarray(pattern, float)
    if p.shape != (2, 2):
        raise ValueError(f"pattern must be 2x2 polarizer angles in degrees, got shape {p.shape}")
    if len({a % 180 for a in p.ravel()}) < 3:
        raise ValueError(f"pattern {p.tolist()} has fewer than three distinct angles: s1, s2 are undetermined")
    return p


BAYER = ((0, 1), (1, 2))  # colour index per 2x2 polarizer block: R G / G B (IMX250MYR, RGGB over 4x4 pixels)


def mosaic_pattern(*, height: int, width: int, channels: int = 1, pattern=DEFAULT_PATTERN
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Polarizer angle (degrees) and colour index of every raw pixel [H, W]: angles repeat every 2x2
    pixels as `pattern`; with colour (channels == 3) each 2x2 polarizer block sits under one Bayer
    filter (BAYER); mono sensors use colour 0 everywhere."""
    p = _check_pattern(pattern)
    y, x = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    col = np.asarray(BAYER)[(y // 2) % 2, (x // 2) % 2] if channels == 3 else np.zeros_like(y)
    return p[y % 2, x % 2], col


def mosaic(images: dict[float, np.ndarray], pattern=DEFAULT_PATTERN) -> np.ndarray:
    """The raw sensor image [H, W] from full-resolution polarizer images {angle: [H, W] or [H, W, C]}
    (the inverse of demosaicing, for synthesis and tests; C = 3: the RGGB colour mosaic of `mosaic_pattern`)."""
    first = np.asarray(next(iter(images.values())))
    H, W = first.shape[:2]
    C = first.shape[2] if first.ndim == 3 else 1
    ang, col = mosaic_pattern(height=H, width=W, channels=C, pattern=pattern)
    y, x = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    raw = np.zeros((H, W), np.float64)
    for a in np.unique(ang):
        img = np.asarray(images[float(a)], np.float64)
        img = img if img.ndim == 3 else img[..., None]
        sel = ang == a
        raw[sel] = img[y[sel], x[sel], col[sel]]
    return raw


def demosaic(raw: np.ndarray, pattern=DEFAULT_PATTERN, method: Demosaic = "bilinear") -> tuple[np.ndarray, list]:
    """Mono mosaic [H, W] -> (polarizer images [4, H', W'] in pattern order (0,0),(0,1),(1,0),(1,1), angles)."""
    p = _check_pattern(pattern)
    raw = np.asarray(raw, np.float64)
    H, W = raw.shape
    if H % 2 or W % 2:
        raise ValueError(f"a 2x2 polarizer mosaic needs even width and height, got {W}x{H}")
    out = []
    for i in range(2):
        for j in range(2):
            if method == "bin":
                out.append(raw[i::2, j::2])
            elif method in ("bilinear", "guided"):
                sel = np.zeros((H, W))
                sel[i::2, j::2] = 1.0
                num = convolve(raw * sel, _TENT, mode="constant")
                den = convolve(sel, _TENT, mode="constant")
                out.append(num / den)
            else:
                raise ValueError(f"demosaic method must be one of {DEMOSAIC_METHODS}, got {method!r}")
    return np.stack(out), [float(a) for a in p.ravel()]


def guided_stokes(s: np.ndarray, radius: int = GUIDED["radius"], sigma: float = GUIDED["sigma"],
                  tau: float = GUIDED["tau"], kappa: float = GUIDED["kappa"]) -> np.ndarray:
    """The 'guided' smoothing of full-resolution Stokes [4, H, W] (module docstring): s0 kept, s1 and s2
    replaced by s0 times the s0-weighted local mean of s1/s0, s2/s0 over pixels of similar s0, off edges."""
    s = np.asarray(s, np.float64)
    s0 = s[0]
    H, W = s0.shape
    r = int(radius)
    gy, gx = np.gradient(s0)
    trust = 1.0 / (1.0 + (np.hypot(gx, gy) / np.maximum(kappa * np.abs(s0), 1e-12)) ** 2)
    pad = lambda a: np.pad(a, r)  # noqa: E731  (zeros outside: out-of-image pixels get no weight)
    P0, P1, P2, inside = pad(s0), pad(s[1]), pad(s[2]), pad(trust)
    scale = np.maximum(tau * np.abs(s0), 1e-12)
    num1, num2, den = np.zeros((H, W)), np.zeros((H, W)), np.zeros((H, W))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            win = (slice(r + dy, r + dy + H), slice(r + dx, r + dx + W))
            q0 = P0[win]
            w = inside[win] * np.exp(-0.5 * (dy * dy + dx * dx) / sigma ** 2 - 0.5 * ((q0 - s0) / scale) ** 2)
            num1 += w * P1[win]
            num2 += w * P2[win]
            den += w * q0
    ok = np.abs(den) > 1e-12
    ratio = np.where(ok, s0 / np.where(ok, den, 1.0), 0.0)
    out = s.copy()
    out[1], out[2] = num1 * ratio, num2 * ratio
    return out.astype(np.float32)


def images_to_stokes(images: np.ndarray, angles_deg, handedness: Literal["ccw", "cw"] = "ccw") -> np.ndarray:
    """Polarizer images [M, ...] at angles -> Stokes [4, ...] (s3 = 0), least squares."""
    s0, s1, s2 = stokes_from_polarizer_lsq(list(images), angles_deg)
    if handedness == "cw":
        s2 = -s2
    elif handedness != "ccw":
        raise ValueError(f"handedness must be 'ccw' or 'cw', got {handedness!r}")
    return np.stack([s0, s1, s2, np.zeros_like(s0)]).astype(np.float32)


def raw_to_stokes(
    raw: np.ndarray,
    pattern=DEFAULT_PATTERN,
    method: Demosaic = "bilinear",
    color: Color = "mono",
    handedness: Literal["ccw", "cw"] = "ccw",
) -> np.ndarray:
    """A normalised raw frame [H, W] -> Stokes [4, H', W', C] in the sensor frame (C = 1 mono, 3 rggb)."""
    if color == "mono":
        imgs, angles = demosaic(raw, pattern, method)
        s = images_to_stokes(imgs, angles, handedness)
        return (guided_stokes(s) if method == "guided" else s)[..., None]
    if color != "rggb":
        raise ValueError(f"color must be 'mono' or 'rggb', got {color!r}")
    if method != "bin":
        raise ValueError("colour polarization mosaics are only binned here (method='bin')")
    raw = np.asarray(raw, np.float64)
    H, W = raw.shape
    if H % 4 or W % 4:
        raise ValueError(f"an RGGB polarization mosaic needs width and height divisible by 4, got {W}x{H}")
    blocks = {}
    for bi, bj, name in ((0, 0, "R"), (0, 1, "G1"), (1, 0, "G2"), (1, 1, "B")):
        sub = raw.reshape(H // 4, 2, 2, W // 4, 2, 2)[:, bi, :, :, bj, :]  # [H/4, 2, W/4, 2]
        blocks[name] = sub.transpose(0, 2, 1, 3).reshape(H // 4, W // 4, 2, 2)
    p = _check_pattern(pattern)
    chans = []
    for names in (("R",), ("G1", "G2"), ("B",)):
        cell = np.mean([blocks[n] for n in names], axis=0)
        imgs = np.stack([cell[..., i, j] for i in range(2) for j in range(2)])
        chans.append(images_to_stokes(imgs, [float(a) for a in p.ravel()], handedness))
    return np.stack(chans, -1)


def output_camera(camera: Camera, method: Demosaic = "bilinear", color: Color = "mono") -> Camera:
    """The camera of the demosaiced images (K in sensor pixels -> output pixels)."""
    f = 1 if (color == "mono" and method != "bin") else (2 if color == "mono" else 4)
    return camera.binned(f)  # polgs/camera.py: the binning convention


def _load_raw(path: Path, cfg: dict | None = None) -> np.ndarray:
    if path.suffix == ".raw":
        from .pandora_raw import read_pandora_raw

        size = (cfg["width"], cfg["height"]) if cfg and cfg.get("width") and cfg.get("height") else None
        return read_pandora_raw(path, size)
    if path.suffix == ".npy":
        a = load_npy(path, "raw mosaic")
        if a.ndim != 2:
            raise DatasetError(f"{path}: a raw mosaic must be a 2-d array, got shape {a.shape}")
    else:
        a = read_png(path)
        if a.shape[-1] != 1:
            raise DatasetError(f"{path}: a raw mosaic must be single-channel, got {a.shape[-1]} channels")
        a = a[..., 0]
    return a


def _normalise(a: np.ndarray, black: float, white: float | None) -> np.ndarray:
    if white is None:
        white = float(np.iinfo(a.dtype).max) if np.issubdtype(a.dtype, np.integer) else 1.0
    return (a.astype(np.float64) - black) / (white - black)


def _load_stokes(path, cfg, camera, frame: Frame) -> np.ndarray:
    from .pandora_raw import RAW12_WHITE

    white = cfg["white_level"] if cfg["white_level"] is not None or path.suffix != ".raw" else RAW12_WHITE
    raw = _normalise(_load_raw(path, cfg), cfg["black_level"], white)
    s = raw_to_stokes(raw, cfg["pattern"], cfg["demosaic"], cfg["color"], cfg["handedness"])
    if s.shape[1:3] != (camera.height, camera.width):
        raise DatasetError(f"{path} gives {s.shape[2]}x{s.shape[1]} Stokes, the camera says "
                           f"{camera.width}x{camera.height}")
    return from_frame(s, camera, frame)


def _mask(path: Path | None, H: int, W: int) -> np.ndarray:
    if path is None:
        return np.ones((H, W), bool)
    a = read_png(path)
    m = a[..., -1] if a.shape[-1] in (2, 4) else a[..., 0]
    if m.shape != (H, W):
        raise DatasetError(f"mask {path} is {m.shape[1]}x{m.shape[0]}, expected {W}x{H} (output resolution)")
    return m > np.iinfo(m.dtype).max // 2


def raw_dir(root: Path) -> Path | None:
    """The folder of mosaic frames: raw/ (ours) or images_raw/ (PANDORA's), the first holding any."""
    for name in RAW_DIRS:
        d = root / name
        if d.is_dir() and any(p.suffix in RAW_EXTS for p in d.iterdir()):
            return d
    return None


def is_raw(root: Path) -> bool:
    return raw_dir(root) is not None and (root / "cameras.npz").is_file()


def read_raw(
    root: str | os.PathLike,
    pattern=None,
    demosaic_method: Demosaic | None = None,
    color: Color | None = None,
    frame: Frame = "ours",
) -> MemoryDataset:
    """Open a folder of raw polarization-mosaic frames (layout in this module's docstring).

    Arguments override raw.json; frame is the frame the sensor is taken to measure in ('ours', default;
    see the module docstring)."""
    root = Path(root)
    check_frame(frame)
    if not is_raw(root):
        raise DatasetError(f"{root} is not a raw layout (needs raw/ or images_raw/ with .png/.npy/.raw mosaics "
                           "and cameras.npz)")
    cfg = {"pattern": DEFAULT_PATTERN, "demosaic": "bilinear", "color": "mono", "black_level": 0.0,
           "white_level": None, "handedness": "ccw", "width": None, "height": None}
    if (root / "raw.json").is_file():
        try:
            given = json.loads((root / "raw.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{root}/raw.json is not valid JSON: {e}") from None
        if not isinstance(given, dict):
            raise DatasetError(f"{root}/raw.json must hold a JSON object, got a {type(given).__name__}")
        cfg.update(given)
    for k, v in (("pattern", pattern), ("demosaic", demosaic_method), ("color", color)):
        if v is not None:
            cfg[k] = v
    _check_pattern(cfg["pattern"])
    if cfg["demosaic"] not in DEMOSAIC_METHODS:
        raise DatasetError(f"{root}: demosaic {cfg['demosaic']!r} is not one of {', '.join(DEMOSAIC_METHODS)}")
    if cfg["color"] not in ("mono", "rggb"):
        raise DatasetError(f"{root}: color {cfg['color']!r} is not 'mono' or 'rggb'")
    if cfg["color"] == "rggb" and cfg["demosaic"] != "bin":
        raise DatasetError(f"{root}: colour (rggb) polarization mosaics are only binned here (demosaic 'bin', "
                           f"not {cfg['demosaic']!r})")
    files = {}
    for p in sorted(raw_dir(root).iterdir()):
        if p.suffix in RAW_EXTS:
            files.setdefault(view_stem(p, p.suffix), p)
    stems = sorted(files, key=lambda s: (not s.isdigit(), int(s) if s.isdigit() else 0, s))
    h0, w0 = _load_raw(files[stems[0]], cfg).shape
    _, cams, scales = read_cameras_npz(root / "cameras.npz", w0, h0)
    if len(cams) < len(stems):
        raise DatasetError(f"{root}/cameras.npz has {len(cams)} cameras for {len(stems)} raw frames")
    views = []
    for i, stem in enumerate(stems):
        cam = output_camera(cams[i], cfg["demosaic"], cfg["color"])
        mpath = root / "mask" / f"{stem}.png"
        loaders = {
            "stokes": partial(_load_stokes, files[stem], cfg, cam, frame),
            "mask": partial(_mask, mpath if mpath.is_file() else None, cam.height, cam.width),
        }
        views.append(MemoryView(name=stem, camera=cam, loaders=loaders))
    meta = {
        "source": {"layout": LAYOUT, "path": str(root), "stokes_frame": frame, **cfg,
                   "pattern": [list(r) for r in np.asarray(cfg["pattern"], float).tolist()]},
        "colors": ["Y"] if cfg["color"] == "mono" else list(RGB),
        "scale_mat": scales[0].tolist(),
    }
    return MemoryDataset(views=views, meta=meta, root=root)
