"""SHA-256 digests, the one way polgs and polsynth identify content: a file, an array, a camera.

- `file_sha256`: the hex SHA-256 of a file (read in 1 MiB chunks), or of its bytes already read (polgs.dataset
  hashes what it decodes): the views' `files_sha256`, run.json's renders, the GT mesh.
- `array_digest`: a short (20 hex) SHA-256 of an array's dtype, shape and bytes (a fingerprint's masks,
  Stokes images, GT normals and depth: docs/dataset-format.md, "Run folder").
- `camera_key`: a camera as the numbers that identify it, K then w2c flattened and rounded to 9 decimals
  (a fingerprint's `cameras`; hashed, the cameras of a polsynth render).
"""

from __future__ import annotations

import hashlib
import os

import numpy as np


def file_sha256(path: str | os.PathLike, data: bytes | None = None) -> str:
    """SHA-256 hex digest of the file at `path`, or of `data` (its content, already read)."""
    if data is not None:
        return hashlib.sha256(data).hexdigest()
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def array_digest(a: np.ndarray) -> str:
    """The first 20 hex digits of the SHA-256 of an array's dtype, shape and (C-order) bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()[:20]


def camera_key(cam) -> np.ndarray:
    """[K (9), w2c (16)] of a camera (polgs.camera.Camera: float64), rounded to 9 decimals."""
    return np.round(np.r_[cam.K.ravel(), cam.w2c.ravel()], 9)
