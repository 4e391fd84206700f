"""Synthetic polgs datasets for the interop tests: random but physical Stokes (s0 > 0, DoP < 1), cameras
on an orbit, one rolled 35° about its axis and one nearly top-down (looking down world z)."""

from __future__ import annotations

import numpy as np

from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.dataset import RGB, DatasetWriter, load_dataset


def roll(w2c: np.ndarray, deg: float) -> np.ndarray:
    """Rotate a camera about its own optical axis by `deg`."""
    a = np.radians(deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    out = w2c.copy()
    out[:3, :3] = Rz @ w2c[:3, :3]
    out[:3, 3] = Rz @ w2c[:3, 3]
    return out


def cameras(W=16, H=12) -> list[Camera]:
    K = intrinsics_from_fov(W, H, 40.0)
    K2 = K.copy()
    K2[0, 2] += 0.7  # an off-centre principal point
    w2cs = [
        look_at([3.0, 0.4, 0.6], [0, 0, 0]),
        look_at([-1.2, 2.6, 1.4], [0.1, 0, 0]),
        roll(look_at([0.5, -2.8, -0.9], [0, 0, 0]), 35.0),
        look_at([0.15, 0.08, 3.0], [0, 0, 0], up=(0.0, 1.0, 0.0)),  # top-down-ish
    ]
    return [Camera(K if i % 2 == 0 else K2, w, W, H) for i, w in enumerate(w2cs)]


def physical_stokes(rng, H, W, C) -> np.ndarray:
    s0 = rng.uniform(0.05, 1.0, (H, W, C))
    dop = rng.uniform(0.0, 0.95, (H, W, C))
    aop = rng.uniform(0, np.pi, (H, W, C))
    s = np.stack([s0, s0 * dop * np.cos(2 * aop), s0 * dop * np.sin(2 * aop), np.zeros_like(s0)])
    return s.astype(np.float32)


def make_dataset(root, colors=RGB, normals=True, seed=0, W=16, H=12):
    rng = np.random.default_rng(seed)
    w = DatasetWriter(root, colors=tuple(colors))
    names = []
    for i, cam in enumerate(cameras(W, H)):
        s = physical_stokes(rng, H, W, len(colors))
        m = rng.random((H, W)) > 0.3
        nrm = None
        if normals:
            _, d = cam.pixel_rays()
            n = rng.normal(size=(H, W, 3)) - 2.0 * d  # facing the camera
            nrm = (n / np.linalg.norm(n, axis=-1, keepdims=True) * m[..., None]).astype(np.float32)
        name = f"v{i:02d}"
        w.write_view(name, cam, s, m, normal=nrm)
        names.append(name)
    w.finalize(names, {"bbox": [[-0.6, -0.5, -0.4], [0.6, 0.5, 0.7]]})
    return load_dataset(root)


def viewer_parse_surfels(path):
    """A surfel PLY read as the three viewers read it, from their documented layouts:
    - SuperSplat / PlayCanvas (src/framework/parsers/ply.js): first line `ply`; every other header line (but
      `comment ...`) is `format`, `element` or `property TYPE NAME` with TYPE one of char uchar short ushort
      int uint float double (a `list` property throws); the format must be binary; all elements' records are
      read after `end_header\\n`;
    - graphdeco gaussian-splatting `GaussianModel.load_ply` (plyfile): elements[0] is the vertex element with
      x y z, f_dc_0..2, opacity, scale_*, rot_*, and, at its default SH degree 3, 3 (3 + 1)^2 - 3 = 45 f_rest_*;
    - SIBR's gaussian viewer: the vertex count from `element vertex N`, then N fixed records of 62 float32
      (pos 3, normal 3, SH 48 (f_dc then f_rest), opacity, scale 3, rot 4) straight after the header.
    Returns the [N, 62] records; asserts each reader's rules."""
    raw = path.read_bytes()
    assert raw.startswith(b"ply\n")
    end = raw.index(b"\nend_header\n")
    lines = [ln for ln in raw[:end].decode("ascii").split("\n")[1:] if not ln.startswith("comment ")]
    elements = []
    types = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
             "float": "<f4", "double": "<f8"}
    for ln in lines:
        w = ln.split(" ")
        assert w[0] in ("format", "element", "property"), ln  # PlayCanvas: anything else throws
        if w[0] == "format":
            assert w[1] == "binary_little_endian", ln
        elif w[0] == "element":
            elements.append((w[1], int(w[2]), []))
        else:
            assert w[1] in types, f"PlayCanvas: Unrecognized property data type {w[1]!r}"
            elements[-1][2].append((w[2], types[w[1]]))
    assert len(elements) == 1 and elements[0][0] == "vertex"  # graphdeco: elements[0]; SIBR: one record kind
    _, n, props = elements[0]
    names = [name for name, _ in props]
    rest = sorted((p for p in names if p.startswith("f_rest_")), key=lambda p: int(p.split("_")[-1]))
    assert len(rest) == 3 * (3 + 1) ** 2 - 3  # graphdeco load_ply's assert at max_sh_degree = 3
    assert names == (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{k}" for k in range(45)]
                     + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])  # SIBR order
    assert all(t == "<f4" for _, t in props)
    body = raw[end + len(b"\nend_header\n"):]
    assert len(body) == n * 62 * 4  # SIBR: sizeof(RichPoint<3>) = 62 floats; nothing after the vertices
    return np.frombuffer(body, "<f4").reshape(n, 62)
