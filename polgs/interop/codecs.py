"""Small image codecs the foreign layouts need and Pillow lacks: 16-bit PNG (grey/RGB/RGBA) and Radiance RGBE.

PNGs are read with imagecodecs (libpng) and written with numpy + zlib; RGBE is plain numpy; writes are
atomic. NeRSP's `input_azimuth_maps` are 16-bit RGBA PNGs (Pillow cannot write 16-bit RGBA and reads it truncated to 8 bits); PANDORA's Stokes are Radiance `.hdr`
files (Pillow cannot read them). The official loaders read them with OpenCV (`cv2.imread(..., -1)`) and
imageio; the writers here produce the standard forms both accept (PNG filter 0 rows; RGBE with the
standard `-Y H +X W` orientation and new-style run-length scanlines).
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from pathlib import Path

import numpy as np

from ..atomic import write_atomic

_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def _write_atomic(path, data: bytes) -> None:
    def _write(tmp):
        tmp.write_bytes(data)

    write_atomic(path, _write)


# ---------------------------------------------------------------------------------------------- PNG


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write uint8 or uint16 [H, W] / [H, W, 1|2|3|4] as a PNG (16-bit kept exactly), atomically."""
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_png takes uint8 or uint16, got {img.dtype}")
    if img.ndim == 2:
        img = img[..., None]
    H, W, C = img.shape
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}.get(C)
    if ctype is None:
        raise ValueError(f"write_png takes 1 to 4 channels, got {C}")
    depth = 16 if img.dtype == np.uint16 else 8
    rows = img.astype(">u2" if depth == 16 else np.uint8).reshape(H, -1).view(np.uint8)
    raw = np.concatenate([np.zeros((H, 1), np.uint8), rows], axis=1).tobytes()
    ihdr = struct.pack(">IIBBBBB", W, H, depth, ctype, 0, 0, 0)
    data = _PNG_SIG + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(raw, 6)) + _chunk(b"IEND", b"")
    _write_atomic(path, data)


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG as uint8/uint16 [H, W, C] with its full bit depth, via imagecodecs (libpng; Pillow
    truncates 16-bit colour to 8 bits). Palette images come back as RGB(A)."""
    import imagecodecs

    raw = Path(path).read_bytes()
    if raw[:8] != _PNG_SIG:
        raise ValueError(f"{path} is not a PNG file")
    try:
        a = imagecodecs.png_decode(raw)
    except Exception as e:  # imagecodecs raises its PngError, or a UnicodeDecodeError for some corrupt files
        raise ValueError(f"{path}: not a readable PNG ({type(e).__name__})") from None
    return a if a.ndim == 3 else a[..., None]


# ---------------------------------------------------------------------------------------------- RGBE


def _float_to_rgbe(rgb: np.ndarray) -> np.ndarray:
    """Round-to-nearest RGBE: mantissa = round(v * 2^(8-e)), decoded (as rgbe.c/FreeImage do) as m * 2^(e-8)."""
    rgb = np.maximum(np.asarray(rgb, np.float64), 0.0)
    m = rgb.max(-1)
    _, exp = np.frexp(np.where(m > 0, m, 1.0))  # m = f * 2**exp, f in [0.5, 1)
    mant = np.floor(rgb * np.ldexp(1.0, 8 - exp)[..., None] + 0.5)
    over = mant.max(-1) > 255  # rounding carried into the next power of two
    exp = np.where(over, exp + 1, exp)
    mant = np.floor(rgb * np.ldexp(1.0, 8 - exp)[..., None] + 0.5)
    tiny = (m <= 0) | (exp < -127)
    out = np.zeros(rgb.shape[:-1] + (4,), np.uint8)
    out[..., :3] = np.where(tiny[..., None], 0, np.clip(mant, 0, 255)).astype(np.uint8)
    out[..., 3] = np.where(tiny, 0, np.clip(exp + 128, 0, 255)).astype(np.uint8)
    return out


def _rgbe_to_float(rgbe: np.ndarray) -> np.ndarray:
    e = rgbe[..., 3].astype(np.int32)
    m = np.where((e > 0)[..., None], rgbe[..., :3], 0).astype(np.float32)
    return np.ldexp(m, (e - 136)[..., None])  # m * 2**(e-128) / 256, exact in float32


def _rle_encode(channel: np.ndarray) -> bytes:
    """New-style RLE of one channel of a scanline: runs of >= 4 equal bytes as (128 + n, value) packets of up
    to 127, everything else as literal packets (n, n bytes) of up to 128."""
    channel = np.asarray(channel, np.uint8)
    starts = np.flatnonzero(np.r_[True, channel[1:] != channel[:-1]])
    lengths = np.diff(np.r_[starts, len(channel)])
    out, literal = bytearray(), bytearray()

    def flush():
        for k in range(0, len(literal), 128):
            chunk = literal[k : k + 128]
            out.append(len(chunk))
            out.extend(chunk)
        literal.clear()

    for start, n in zip(starts.tolist(), lengths.tolist()):
        value = int(channel[start])
        if n >= 4:
            flush()
            while n >= 4:
                k = min(n, 127)
                out += bytes((128 + k, value))
                n -= k
        literal.extend(bytes((value,)) * n)
    flush()
    return bytes(out)


def write_hdr(path: str | os.PathLike, rgb: np.ndarray, repeat: int = 1) -> None:
    """Write float [H, W, 3] (negative values clamp to 0) as Radiance RGBE `.hdr`, atomically; with `repeat`
    r every pixel is written r x r times (an rH x rW file, as PANDORA's loader needs: pandora.py).

    RGBE keeps an 8-bit mantissa per channel with a shared exponent, rounded to nearest: absolute error
    <= 2^-8 of the pixel's largest channel (2^-9 from rounding, up to 2x that from the power-of-two range).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"write_hdr takes [H, W, 3], got {rgb.shape}")
    rgbe = _float_to_rgbe(rgb)  # per pixel, so encoding before repeating is the same
    if repeat > 1:
        rgbe = np.repeat(np.repeat(rgbe, repeat, 0), repeat, 1)
    H, W, _ = rgbe.shape
    parts = [b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {H} +X {W}\n".encode()]
    if 8 <= W < 32768:
        row = b""
        for y in range(H):
            if not row or not np.array_equal(rgbe[y], rgbe[y - 1]):  # repeated rows (upsampled exports): once
                row = bytes((2, 2, W >> 8, W & 0xFF)) + b"".join(_rle_encode(rgbe[y, :, c]) for c in range(4))
            parts.append(row)
    else:
        parts.append(rgbe.tobytes())
    _write_atomic(path, b"".join(parts))


def read_hdr(path: str | os.PathLike) -> np.ndarray:
    """Read a Radiance RGBE `.hdr` (flat or run-length scanlines, `-Y H +X W`) as float32 [H, W, 3].

    A truncated or corrupt file is one ValueError naming the file and the scanline where it breaks."""
    raw = Path(path).read_bytes()
    if not raw.startswith(b"#?"):
        raise ValueError(f"{path} is not a Radiance HDR file")
    end = raw.find(b"\n\n")
    if end < 0:
        raise ValueError(f"{path}: Radiance header not terminated")
    header = raw[:end].decode("latin-1")
    if "FORMAT=" in header and "32-bit_rle_rgbe" not in header:
        raise ValueError(f"{path}: only RGBE (not XYZE) Radiance files are supported")
    nl = raw.find(b"\n", end + 2)
    if nl < 0:
        raise ValueError(f"{path}: truncated Radiance file (no resolution line)")
    m = re.fullmatch(r"-Y (\d+) \+X (\d+)", raw[end + 2 : nl].decode("latin-1").strip())
    if not m:
        raise ValueError(f"{path}: unsupported Radiance orientation {raw[end + 2 : nl]!r}")
    H, W = int(m.group(1)), int(m.group(2))
    data = np.frombuffer(raw, np.uint8, offset=nl + 1)
    n_data = len(data)
    out = np.zeros((H, W, 4), np.uint8)
    pos, prev = 0, (0, 0)

    def broken(y: int, what: str) -> ValueError:
        return ValueError(f"{path}: truncated or corrupt Radiance file ({what} in scanline {y + 1} of {H}, "
                          f"{n_data} bytes of pixel data)")

    for y in range(H):
        if y and prev[1] > prev[0] and data[pos : pos + prev[1] - prev[0]].tobytes() == data[prev[0] : prev[1]].tobytes():
            out[y] = out[y - 1]  # the same bytes as the previous scanline (upsampled exports): decode once
            pos += prev[1] - prev[0]
            continue
        start = pos
        # int(): data is uint8, and NumPy 2 keeps uint8 << 8 in uint8 (it overflows to 0 for W >= 256)
        if 8 <= W < 32768 and pos + 4 <= n_data and data[pos] == 2 and data[pos + 1] == 2 \
                and (int(data[pos + 2]) << 8 | int(data[pos + 3])) == W:
            pos += 4
            for c in range(4):
                x = 0
                while x < W:
                    if pos >= n_data:
                        raise broken(y, "data ends")
                    n = int(data[pos])
                    if n > 128:
                        n -= 128
                        if x + n > W or pos + 2 > n_data:
                            raise broken(y, "run past the end" if x + n > W else "data ends")
                        out[y, x : x + n, c] = data[pos + 1]
                        pos += 2
                    else:
                        if n == 0 or x + n > W or pos + 1 + n > n_data:
                            raise broken(y, "data ends" if pos + 1 + n > n_data else "bad run length")
                        out[y, x : x + n, c] = data[pos + 1 : pos + 1 + n]
                        pos += 1 + n
                    x += n
        else:  # flat scanline
            if pos + 4 * W > n_data:
                raise broken(y, "data ends")
            out[y] = data[pos : pos + 4 * W].reshape(W, 4)
            pos += 4 * W
        prev = (start, pos)
    return _rgbe_to_float(out)
