"""Atomic file writes: write a temporary sibling, then rename it over the target; JSON files both ways;
`writable_folder`, the one check that a folder can be written before anything goes into it, and
`cannot_write`, the one message when it cannot.

A crash or a kill never leaves a half-written file that a resumed run would take for finished.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

from .commandline import one_line


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_target(path: str | os.PathLike) -> tuple[Path, Path]:
    """(final path, temporary sibling path) for an atomic write of `path` (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".part", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the final file gets the usual mode
    return path, Path(tmp)


def write_atomic(path: str | os.PathLike, write: Callable[[Path], None]) -> None:
    """Call write(tmp) on a temporary sibling of `path`, then rename it to `path`; no debris on failure.
    An OSError of the write (a full disk: writers such as PIL's raise it without a file name) names `path`."""
    final, tmp = atomic_target(path)
    try:
        write(tmp)
        os.replace(tmp, final)
    except OSError as e:
        if e.filename is None or str(e.filename) == str(tmp):
            e.filename = str(final)
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def cannot_write(error: type[Exception], what: str, folder: str | os.PathLike, e: OSError) -> Exception:
    """error("cannot write to WHAT FOLDER: REASON") for the OSError `e` of creating or writing `folder`: the one
    wording of an unwritable folder (this module, polgs/folderlock.py, polgs/bench.py, polsynth/suite.py)."""
    return error(f"cannot write to {what} {folder}: {e.strerror or e}")


def writable_folder(folder: str | os.PathLike, error: type[Exception] = OSError, what: str = "output folder") -> Path:
    """Create `folder` (and its parents) and prove it writable by writing and removing a probe file;
    error("cannot write to WHAT FOLDER: REASON") when it cannot be (read-only, a file in the way, ...)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise cannot_write(error, what, folder, e) from None
    return folder


def save_json_atomic(path: str | os.PathLike, data) -> None:
    """`data` as indented JSON at `path`, atomically."""
    import json

    write_atomic(path, lambda tmp: Path(tmp).write_text(json.dumps(data, indent=1)))


def save_npz_atomic(path: str | os.PathLike, arrays: dict) -> None:
    """np.savez of `arrays` to `path`, atomically."""
    import numpy as np

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    write_atomic(path, write)


def save_png_atomic(path: str | os.PathLike, image) -> None:
    """An 8-bit image [H, W] / [H, W, 3|4] or a 16-bit [H, W] one as PNG at `path`, atomically."""
    import numpy as np
    from PIL import Image

    image = np.asarray(image)
    if image.dtype == np.uint16:
        if image.ndim != 2:
            raise ValueError("16-bit PNGs must be single-channel [H, W]")
        pil = Image.fromarray(image)  # mode I;16
    elif image.dtype == np.uint8:
        pil = Image.fromarray(image)
    else:
        raise ValueError(f"PNG images must be uint8 or uint16, got {image.dtype}")

    def _write(tmp):
        pil.save(tmp, format="PNG")

    write_atomic(path, _write)


def strict_json(data):
    """`data` with every non-finite float (NaN, ±inf) replaced by None, so it serializes as strict JSON
    (RFC 8259 has no NaN/Infinity; Python's json writes them by default and other readers refuse them)."""
    import math

    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: strict_json(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [strict_json(v) for v in data]
    if hasattr(data, "item") and getattr(data, "ndim", None) == 0:  # numpy scalars
        return strict_json(data.item())
    return data


def write_json_atomic(path: str | os.PathLike, data, indent: int | None = 1) -> None:
    """Strict JSON (non-finite floats written as null, see strict_json) to `path`, atomically."""
    import json

    text = json.dumps(strict_json(data), indent=indent, allow_nan=False)

    def write(tmp: Path) -> None:
        tmp.write_text(text)

    write_atomic(path, write)


def read_json_object(path: str | os.PathLike, error: type[Exception] = ValueError) -> dict:
    """The JSON object in the file `path`; `error` with one line naming the file when it is missing,
    unreadable, not JSON or not an object (a list, a number)."""
    import json

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"missing file {path}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path} is not valid JSON ({one_line(getattr(e, 'strerror', None) or e)})") from None
    if not isinstance(data, dict):
        raise error(f"{path} must hold a JSON object, got a {type(data).__name__}")
    return data


def clean_stale_parts(folder: str | os.PathLike, min_age_s: float = 0.0) -> int:
    """Remove the temporary siblings (`.NAME.XXXX.SUFFIX.part`) that killed writes left under `folder`,
    those last modified at least `min_age_s` ago (another process may be writing the newer ones).
    Returns how many were removed."""
    import time

    folder = Path(folder)
    if not folder.is_dir():
        return 0
    now, n = time.time(), 0
    for p in folder.rglob(".*.part"):
        try:
            if p.is_file() and now - p.stat().st_mtime >= min_age_s:
                p.unlink()
                n += 1
        except FileNotFoundError:  # finished (renamed) meanwhile
            pass
    return n
