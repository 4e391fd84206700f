"""OpenEXR read/write of named float channels, written atomically (temp file, then rename).

Atomic writes mean a crash never leaves a half-written image that a resumed run would take for done.
"""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path

import numpy as np
import OpenEXR

from .atomic import write_atomic
from .commandline import one_line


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
        try:
            OpenEXR.File(header, data).write(str(tmp))
        except RuntimeError as e:  # OpenEXR reports a failed write (full disk, ...) as a RuntimeError
            raise _os_error(e, path) from None

    write_atomic(path, _write)


_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EIO)


def _os_error(e: RuntimeError, path) -> OSError:
    """OpenEXR's RuntimeError for a failed write as the OSError it stands for (its errno recognised from the
    system's message in its text, EIO otherwise), naming `path`: a full disk is a failure of the work, not
    an internal error (polgs/commandline.py)."""
    text = one_line(e)
    code = next((c for c in _WRITE_ERRNOS if os.strerror(c) in text), errno.EIO)
    return OSError(code, os.strerror(code) if code != errno.EIO else text, str(path))


def read_exr(path: str | os.PathLike, data: bytes | None = None) -> dict[str, np.ndarray]:
    """Read every channel of an EXR as {name: float32 [H, W]}; with `data`, decode those bytes (the file's
    content, already read: polgs.dataset hashes what it decodes) and name `path` in messages."""
    path = Path(path)
    if data is None and not path.is_file():
        raise FileNotFoundError(f"no EXR file at {path}")
    try:
        with _source(path, data) as src:
            f = OpenEXR.File(src, separate_channels=True)
            return {k: np.asarray(v.pixels, dtype=np.float32) for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError with messages like "Invalid part index"
        detail = one_line(e)
        size = len(data) if data is not None else path.stat().st_size
        raise ValueError(f"{path} is not a readable EXR image ({'empty file' if size == 0 else detail})") from None


@contextlib.contextmanager
def _source(path: Path, data: bytes | None):
    """A file name OpenEXR can open (it reads only from names): `path`, or `data` in an anonymous
    in-memory file (Linux memfd; a temporary file elsewhere)."""
    if data is None:
        yield str(path)
        return
    if hasattr(os, "memfd_create") and os.path.isdir("/proc/self/fd"):
        fd = os.memfd_create("polgs-exr")
        try:
            _write_all(fd, data)
            yield f"/proc/self/fd/{fd}"
        finally:
            os.close(fd)
        return
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".exr") as t:
        t.write(data)
        t.flush()
        yield t.name


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def stack_channels(channels: dict[str, np.ndarray], names: list[str], path: str = "") -> np.ndarray:
    """[H, W, len(names)] from named channels; a missing one is a clear error naming the file."""
    missing = [n for n in names if n not in channels]
    if missing:
        raise KeyError(f"{path or 'EXR'} lacks channels {missing} (has {sorted(channels)})")
    return np.stack([channels[n] for n in names], axis=-1)
