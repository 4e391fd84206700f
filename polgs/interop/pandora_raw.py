"""PANDORA's `images_raw/NN.raw`: 12-bit packed polarization mosaics (docs/interop.md, "PANDORA raw frames").

What PANDORA's own reader (`src/acquisition.py`, `imread_raw`, read in its repository; its commented-out
alternative `read_uint12` packs the other way and is not used) does with a file: it takes the first
ceil(1.5 W H) bytes, groups them in threes (b0, b1, b2), reads each group as the little-endian 24-bit word
w = b0 + 2^8 b1 + 2^16 b2 and makes two pixels of it, w & 0xFFF then w >> 12 (GenICam's LSB-first
`Mono12p` packing: p0 = b0 + 256 (b1 & 15), p1 = (b1 >> 4) + 16 b2), row-major over W x H with W x H
fixed at its camera's 2448 x 2048. The codes are 12-bit (its `preprocess_raw` divides by 2^12 - 1). The
pixels form the colour polarization mosaic its `demosaic_color` takes apart: pixel (i, j) of each 2x2
cell carries 90, 45 / 135, 0 degrees, and each angle's sub-image is a Bayer image that it demosaics with
OpenCV's `COLOR_BayerBG2RGB` (OpenCV names patterns by the second row: an R G / G B sensor), i.e. our
RGGB-of-blocks layout (polgs.interop.raw, `color='rggb'`). Checked against our own writer (`pack_mono12p`)
of that packing and a hand-packed file; no real PANDORA capture could be downloaded here.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..dataset import DatasetError

PANDORA_RAW_SIZE = (2448, 2048)  # width, height: the sensor PANDORA's loader hard-codes
RAW12_WHITE = 4095


def packed12_bytes(width: int, height: int) -> int:
    """Bytes of a W x H 12-bit packed frame: 3 bytes per pixel pair (an odd count pads the last pair)."""
    return 3 * ((width * height + 1) // 2)


def unpack_mono12p(data: bytes, width: int, height: int) -> np.ndarray:
    """uint16 codes [H, W] from 12-bit LSB-first packed bytes (the first packed12_bytes(W, H) are used)."""
    n = packed12_bytes(width, height)
    if len(data) < n:
        raise ValueError(f"{len(data)} bytes hold fewer than {width}x{height} 12-bit pixels ({n} bytes)")
    b = np.frombuffer(data, np.uint8, count=n).reshape(-1, 3).astype(np.uint16)
    out = np.empty((len(b), 2), np.uint16)
    out[:, 0] = b[:, 0] | ((b[:, 1] & 0x0F) << 8)
    out[:, 1] = (b[:, 1] >> 4) | (b[:, 2] << 4)
    return out.reshape(-1)[: width * height].reshape(height, width)


def pack_mono12p(codes: np.ndarray) -> bytes:
    """The inverse of unpack_mono12p: codes [H, W] in 0..4095 -> packed bytes (for tests and synthesis)."""
    c = np.asarray(codes)
    if c.min(initial=0) < 0 or c.max(initial=0) > RAW12_WHITE:
        raise ValueError("12-bit codes must lie in 0..4095")
    flat = c.astype(np.uint16).reshape(-1)
    if flat.size % 2:
        flat = np.append(flat, np.uint16(0))
    p = flat.reshape(-1, 2)
    b = np.empty((len(p), 3), np.uint8)
    b[:, 0] = p[:, 0] & 0xFF
    b[:, 1] = (p[:, 0] >> 8) | ((p[:, 1] & 0x0F) << 4)
    b[:, 2] = p[:, 1] >> 4
    return b.tobytes()


def raw_size(path: Path, size: tuple[int, int] | None) -> tuple[int, int]:
    """(W, H) of a packed frame: `size` when given, else PANDORA's 2448 x 2048 when the file has its length."""
    if size is not None:
        return int(size[0]), int(size[1])
    n = path.stat().st_size
    if n == packed12_bytes(*PANDORA_RAW_SIZE):
        return PANDORA_RAW_SIZE
    raise DatasetError(f"{path}: {n} bytes is not a {PANDORA_RAW_SIZE[0]}x{PANDORA_RAW_SIZE[1]} 12-bit packed frame "
                       f"({packed12_bytes(*PANDORA_RAW_SIZE)} bytes); give its size in raw.json (\"width\", \"height\")")


def read_pandora_raw(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    """A PANDORA `.raw` frame as uint16 12-bit codes [H, W]; DatasetError naming the file if it is short."""
    path = Path(path)
    W, H = raw_size(path, size)
    data = path.read_bytes()
    if len(data) != packed12_bytes(W, H):
        raise DatasetError(f"{path}: {len(data)} bytes, a {W}x{H} 12-bit packed frame has {packed12_bytes(W, H)}")
    return unpack_mono12p(data, W, H)


def write_pandora_raw(path: str | os.PathLike, codes: np.ndarray) -> None:
    """Write codes [H, W] (0..4095) as a 12-bit packed `.raw` frame, atomically."""
    from ..atomic import write_atomic

    data = pack_mono12p(codes)
    write_atomic(Path(path), lambda tmp: Path(tmp).write_bytes(data))
