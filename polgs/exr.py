"""OpenEXR read/write of named float channels, written atomically (temp file, then rename).

Atomic writes mean a crash never leaves a half-written image that a resumed run would take for done.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenEXR

from .atomic import write_atomic


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray], half: bool = False) -> None:
    """Write {name: [H, W] array} as one EXR (float32, or float16 when half), atomically."""
    if not channels:
        raise ValueError("write_exr needs at least one channel")
    shapes = {np.shape(v) for v in channels.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"all EXR channels must share one [H, W] shape, got {shapes}")
    dtype = np.float16 if half else np.float32
    data = {k: np.ascontiguousarray(v, dtype=dtype) for k, v in channels.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    def _write(tmp):
        OpenEXR.File(header, data).write(str(tmp))

    write_atomic(path, _write)


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every channel of an EXR as {name: float32 [H, W]}."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no EXR file at {path}")
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        return {k: np.asarray(v.pixels, dtype=np.float32) for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError with messages like "Invalid part index"
        detail = " ".join(str(e).split()) or type(e).__name__
        size = path.stat().st_size
        raise ValueError(f"{path} is not a readable EXR image ({'empty file' if size == 0 else detail})") from None


def stack_channels(channels: dict[str, np.ndarray], names: list[str], path: str = "") -> np.ndarray:
    """[H, W, len(names)] from named channels; a missing one is a clear error naming the file."""
    missing = [n for n in names if n not in channels]
    if missing:
        raise KeyError(f"{path or 'EXR'} lacks channels {missing} (has {sorted(channels)})")
    return np.stack([channels[n] for n in names], axis=-1)
