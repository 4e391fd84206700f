"""Environment maps: open3d KTX skyboxes, cube <-> lat-long, and the dataset's GT environment map.

Three direction conventions meet here; each function says which it uses. The two lat-long layouts
(Mitsuba's `envmap` plugin, local +y up, and the dataset's GT `envmap.exr`, world z up:
docs/dataset-format.md) are written once in `polgs.latlong`.
* KTX cube faces (OpenGL cube-map convention, faces +X -X +Y -Y +Z -Z), +y up.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from polgs.envmap import dir_to_face_st
from polgs.latlong import mitsuba_latlong_directions

_KTX_MAGIC = b"\xabKTX 11\xbb\r\n\x1a\n"
_GL_R11F_G11F_B10F = 0x8C3A
_GL_UNSIGNED_INT_10F_11F_11F_REV = 0x8C3A
_GL_RGB16F, _GL_RGBA16F, _GL_RGB32F, _GL_RGBA32F = 0x881B, 0x881A, 0x8815, 0x8814


def _unpack_small_float(bits: np.ndarray, mant_bits: int) -> np.ndarray:
    """Unsigned 5-bit-exponent floats (OpenGL 11- and 10-bit packed floats) to float32."""
    m = (bits & ((1 << mant_bits) - 1)).astype(np.float32)
    e = (bits >> mant_bits) & 0x1F
    scale = float(1 << mant_bits)
    normal = np.ldexp(1.0 + m / scale, e.astype(np.int32) - 15)
    sub = np.ldexp(m / scale, -14)
    out = np.where(e == 0, sub, normal).astype(np.float32)
    return np.where(e == 31, np.where(m == 0, np.inf, np.nan), out).astype(np.float32)


def read_ktx_cubemap(path: str | Path) -> np.ndarray:
    """Six linear RGB float faces [6, N, N, 3] (+X, -X, +Y, -Y, +Z, -Z) of a KTX 1.1 cube map.

    Reads the base mip level. Supports the packed R11F_G11F_B10F format of open3d's skyboxes
    (`open3d/resources/*_skybox.ktx`, 6 x 256^2) and 16/32-bit float RGB(A).
    """
    data = Path(path).read_bytes()
    if data[:12] != _KTX_MAGIC:
        raise ValueError(f"{path} is not a KTX 1.1 file")
    endian = struct.unpack("<I", data[12:16])[0]
    if endian != 0x04030201:
        raise ValueError(f"{path}: big-endian KTX is not supported")
    (gl_type, gl_type_size, gl_format, gl_internal, _base, w, h, depth, n_array, n_faces, _n_mips,
     kv_bytes) = struct.unpack("<12I", data[16:64])
    if n_faces != 6 or depth > 1 or n_array > 1 or w != h:
        raise ValueError(f"{path}: expected a 6-face square cube map, got faces={n_faces} {w}x{h}")
    off = 64 + kv_bytes
    image_size = struct.unpack("<I", data[off:off + 4])[0]
    off += 4
    faces = []
    for _ in range(6):
        raw = data[off:off + image_size]
        if len(raw) != image_size:
            raise ValueError(f"{path}: truncated cube face")
        off += image_size + (-image_size % 4)
        if gl_internal == _GL_R11F_G11F_B10F:
            px = np.frombuffer(raw, "<u4").reshape(h, w)
            rgb = np.stack([_unpack_small_float(px & 0x7FF, 6), _unpack_small_float((px >> 11) & 0x7FF, 6),
                            _unpack_small_float((px >> 22) & 0x3FF, 5)], -1)
        elif gl_internal in (_GL_RGB16F, _GL_RGBA16F, _GL_RGB32F, _GL_RGBA32F):
            c = 3 if gl_internal in (_GL_RGB16F, _GL_RGB32F) else 4
            dt = "<f2" if gl_internal in (_GL_RGB16F, _GL_RGBA16F) else "<f4"
            rgb = np.frombuffer(raw, dt).reshape(h, w, c)[..., :3].astype(np.float32)
        else:
            raise ValueError(f"{path}: unsupported KTX internal format 0x{gl_internal:04X}")
        faces.append(rgb)
    return np.stack(faces)


def cube_lookup(faces: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear lookup of OpenGL-convention cube faces [6, N, N, C] in directions d [..., 3] (faces and
    their (s, t) as polgs.envmap.dir_to_face_st: docs/conventions.md, "Cube maps")."""
    d = np.asarray(d, np.float64)
    face, sc, tc = dir_to_face_st(d[..., 0], d[..., 1], d[..., 2])  # the face table polgs learns in
    n = faces.shape[1]
    s = (sc + 1) * 0.5 * n - 0.5
    t = (tc + 1) * 0.5 * n - 0.5
    s0 = np.clip(np.floor(s), 0, n - 2).astype(int)
    t0 = np.clip(np.floor(t), 0, n - 2).astype(int)
    ws = np.clip(s - s0, 0, 1)[..., None]
    wt = np.clip(t - t0, 0, 1)[..., None]
    f = faces
    return ((1 - wt) * ((1 - ws) * f[face, t0, s0] + ws * f[face, t0, s0 + 1])
            + wt * ((1 - ws) * f[face, t0 + 1, s0] + ws * f[face, t0 + 1, s0 + 1])).astype(np.float32)


def cube_to_mitsuba_latlong(faces: np.ndarray, width: int = 512) -> np.ndarray:
    """A lat-long image [W/2, W, 3] for Mitsuba's envmap from cube faces, both +y up (same local frame)."""
    return cube_lookup(faces, mitsuba_latlong_directions(height=width // 2, width=width))


def open3d_skybox_path(name: str) -> Path:
    """Path of open3d's `<name>_skybox.ktx` in the installed wheel, found without importing open3d."""
    import importlib.util

    spec = importlib.util.find_spec("open3d")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            f"the environment map {name!r} comes from the open3d wheel's skyboxes, but open3d "
            "(or open3d-cpu) is not installed"
        )
    for loc in spec.submodule_search_locations:
        p = Path(loc) / "resources" / f"{name}_skybox.ktx"
        if p.is_file():
            return p
    raise FileNotFoundError(f"open3d is installed but has no resources/{name}_skybox.ktx")
