"""Procedural assets of the built-in scenes: meshes, an albedo texture, environment maps.

Scene XMLs reference these by file name (e.g. `meshes/blob.ply`); when such a file is missing,
`polsynth render` generates it next to the XML from the recipe of the same name, so a fresh clone
renders without downloads. Recipes are deterministic (fixed parameters, no randomness at run time).

Environment maps are written in Mitsuba's envmap layout, local +y up (polgs.latlong); the scenes
rotate them to world +z up with `<rotate x="1" angle="90"/>`:
  o3d_<name>.exr - open3d's `<name>_skybox.ktx` (MIT), cube -> lat-long, 512 x 256 half floats, radiance
                   clipped at 100 (the KTX suns reach 6.5e4, the float format's limit, which makes glossy
                   renders converge only at thousands of spp). Shipped, converted, in scenes/envmaps
                   (SHIPPED_ENVMAPS): a missing copy next to an XML is copied from there, so rendering
                   never needs open3d; `convert_open3d_envmap` (open3d installed) remakes them.
  sky.exr        - a procedural sky (gradient, ground, a sun and two window lights), 512 x 256
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from polgs.exr import write_exr

from polgs.interop.outputs import write_mesh


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _oriented(verts: np.ndarray, faces: np.ndarray, nrm: np.ndarray) -> tuple[np.ndarray, ...]:
    """A mesh (or a part of one) with its faces wound to agree with its normals."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    if np.mean(np.sum(fn * nrm[faces[:, 0]], 1)) < 0:
        faces = faces[:, ::-1]
    return verts, faces, nrm


def blob_mesh(subdivisions: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth, texture-less, statue-like blob (~1 unit tall): an icosphere displaced by low-order
    harmonics, elongated along z. Returns vertices, faces, vertex normals."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    d = np.asarray(ico.vertices)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    r = (1.0 + 0.18 * np.sin(2.1 * x + 0.4) * np.cos(1.7 * y) + 0.12 * z ** 2 - 0.10 * np.cos(3.0 * z + 0.5 * x)
         + 0.07 * np.sin(4.0 * y + 2.0 * z))
    v = d * r[:, None] * np.array([0.42, 0.38, 0.55])
    mesh = trimesh.Trimesh(v, np.asarray(ico.faces), process=False)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals)


def knot_mesh(n_along: int = 480, n_around: int = 40, tube: float = 0.13) -> tuple[np.ndarray, ...]:
    """A trefoil-knot tube (~1 unit across) with exact tube normals."""
    t = np.linspace(0, 2 * np.pi, n_along, endpoint=False)
    c = np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], 1) * 0.17
    tang = _normalize(np.roll(c, -1, 0) - np.roll(c, 1, 0))
    # parallel-transported normal, then a twist correction so the frame closes on itself
    nrm = np.zeros_like(c)
    nrm[0] = _normalize(np.cross(tang[0], [0.0, 0.0, 1.0]))
    for i in range(1, n_along):
        v = nrm[i - 1] - tang[i] * np.dot(nrm[i - 1], tang[i])
        nrm[i] = v / np.linalg.norm(v)
    v_end = nrm[-1] - tang[0] * np.dot(nrm[-1], tang[0])
    b0 = np.cross(tang[0], nrm[0])
    twist = np.arctan2(np.dot(_normalize(v_end), b0), np.dot(_normalize(v_end), nrm[0]))
    ang = -twist * np.arange(n_along) / n_along
    bin_ = np.cross(tang, nrm)
    nrm, bin_ = (np.cos(ang)[:, None] * nrm + np.sin(ang)[:, None] * bin_,
                 -np.sin(ang)[:, None] * nrm + np.cos(ang)[:, None] * bin_)
    a = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    off = np.cos(a)[None, :, None] * nrm[:, None] + np.sin(a)[None, :, None] * bin_[:, None]  # [A, R, 3]
    verts = (c[:, None] + tube * off).reshape(-1, 3)
    normals = off.reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_along), np.arange(n_around), indexing="ij")
    p00 = i * n_around + j
    p10 = ((i + 1) % n_along) * n_around + j
    p01 = i * n_around + (j + 1) % n_around
    p11 = ((i + 1) % n_along) * n_around + (j + 1) % n_around
    faces = np.concatenate([np.stack([p00, p10, p11], -1).reshape(-1, 3),
                            np.stack([p00, p11, p01], -1).reshape(-1, 3)])
    return _oriented(verts, faces, normals)  # outward: normals must agree with the face winding


def vase_mesh(n_profile: int = 160, n_around: int = 192) -> tuple[np.ndarray, ...]:
    """A closed surface of revolution (vase-like, ~1.2 units tall) with (u, v) texture coordinates
    (u around, v along the profile) and analytic normals. Returns vertices, faces, normals, uv."""
    s = np.linspace(0, 1, n_profile)
    r = np.sin(np.pi * s) * (0.42 + 0.12 * np.sin(2.5 * np.pi * s + 0.3))
    z = -0.6 * np.cos(np.pi * s)
    dr, dz = np.gradient(r, s), np.gradient(z, s)
    th = np.linspace(0, 2 * np.pi, n_around + 1)  # seam duplicated for the texture
    S, TH = np.meshgrid(np.arange(n_profile), th, indexing="ij")
    verts = np.stack([r[S] * np.cos(TH), r[S] * np.sin(TH), z[S]], -1).reshape(-1, 3)
    nrm = np.stack([dz[S] * np.cos(TH), dz[S] * np.sin(TH), -dr[S]], -1)
    nrm[0] = [0, 0, -1]
    nrm[-1] = [0, 0, 1]
    nrm = _normalize(nrm.reshape(-1, 3))
    uv = np.stack([TH / (2 * np.pi), s[S]], -1).reshape(-1, 2)
    m = n_around + 1
    i, j = np.meshgrid(np.arange(n_profile - 1), np.arange(n_around), indexing="ij")
    p00, p01, p10, p11 = i * m + j, i * m + j + 1, (i + 1) * m + j, (i + 1) * m + j + 1
    faces = np.concatenate([np.stack([p00, p01, p11], -1).reshape(-1, 3),
                            np.stack([p00, p11, p10], -1).reshape(-1, 3)])
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    good = np.linalg.norm(fn, axis=1) > 1e-12  # drop the degenerate pole triangles
    return (*_oriented(verts, faces[good], nrm), uv)


def revolve(r: np.ndarray, z: np.ndarray, n_around: int = 192) -> tuple[np.ndarray, ...]:
    """A closed, watertight surface of revolution about z from a profile (r, z) whose two ends lie on
    the axis (r = 0), one vertex per pole. Normals are the profile's (dz, -dr) turned about z, so a
    profile that runs with the solid on its left in the (r, z) plane (e.g. bottom to top along the
    outside) gets outward normals. Returns vertices, faces (wound with the normals), normals."""
    r, z = np.asarray(r, float), np.asarray(z, float)
    if abs(r[0]) > 1e-12 or abs(r[-1]) > 1e-12:
        raise ValueError("the profile must start and end on the axis (r = 0)")
    dr, dz = np.gradient(r), np.gradient(z)
    n_ring = len(r) - 2
    th = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    ring_v = np.stack([r[1:-1, None] * c, r[1:-1, None] * s, np.broadcast_to(z[1:-1, None], (n_ring, n_around))], -1)
    ring_n = np.stack([dz[1:-1, None] * c, dz[1:-1, None] * s, np.broadcast_to(-dr[1:-1, None], (n_ring, n_around))], -1)
    if dr[0] == 0 or dr[-1] == 0:
        raise ValueError("the profile must leave the axis at both ends")
    pole_n = lambda k: [0.0, 0.0, -np.sign(dr[k])]  # noqa: E731
    verts = np.concatenate([[[0, 0, z[0]]], ring_v.reshape(-1, 3), [[0, 0, z[-1]]]])
    nrm = _normalize(np.concatenate([[pole_n(0)], ring_n.reshape(-1, 3), [pole_n(-1)]]))
    ring = lambda i, j: 1 + i * n_around + j % n_around  # noqa: E731
    j = np.arange(n_around)
    i, jj = np.meshgrid(np.arange(n_ring - 1), j, indexing="ij")
    a, b, cc, d = ring(i, jj), ring(i, jj + 1), ring(i + 1, jj), ring(i + 1, jj + 1)
    top = len(verts) - 1
    faces = np.concatenate([np.stack([np.zeros_like(j), ring(0, j + 1), ring(0, j)], -1),
                            np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, cc], -1).reshape(-1, 3),
                            np.stack([np.full_like(j, top), ring(n_ring - 1, j), ring(n_ring - 1, j + 1)], -1)])
    return _oriented(verts, faces, nrm)


def _resample(pts: np.ndarray, n: int) -> np.ndarray:
    """n points evenly spaced by arc length along a dense polyline [M, 2]."""
    t = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    u = np.linspace(0, t[-1], n)
    return np.stack([np.interp(u, t, pts[:, 0]), np.interp(u, t, pts[:, 1])], 1)


def bowl_mesh(n_profile: int = 240, n_around: int = 192, radius: float = 0.6, depth: float = 0.42,
              wall: float = 0.05) -> tuple[np.ndarray, ...]:
    """A bowl (~1.2 units across, open at the top, inside visible from above): a half ellipsoid with
    wall thickness `wall` and a round lip, revolved as one closed watertight surface (outside, lip,
    inside), outward normals on both sides of the wall. Centred on its bounding box's middle."""
    phi = np.linspace(0, np.pi / 2, 400)
    outer = np.stack([radius * np.sin(phi), -depth * np.cos(phi)], 1)
    lip_a = np.linspace(0, np.pi, 80)
    lip = np.stack([radius - wall / 2 + wall / 2 * np.cos(lip_a), wall / 2 * np.sin(lip_a)], 1)
    inner = np.stack([(radius - wall) * np.sin(phi), -(depth - wall) * np.cos(phi)], 1)[::-1]
    prof = _resample(np.concatenate([outer, lip[1:], inner[1:]]), n_profile)
    prof[[0, -1], 0] = 0.0
    prof[:, 1] -= 0.5 * (prof[:, 1].min() + prof[:, 1].max())
    return revolve(prof[:, 0], prof[:, 1], n_around)


def mixed_body_mesh(n_profile: int = 200, n_around: int = 192) -> tuple[np.ndarray, ...]:
    """The dielectric body of the mixed scene: an egg-like surface of revolution (~1.1 units tall)
    with a waist at z = 0 that the conductor ring (`mixed_ring_mesh`) encircles without touching."""
    s = np.linspace(0, 1, 600)
    r = np.sin(np.pi * s) * (0.40 - 0.13 * np.exp(-((s - 0.5) / 0.13) ** 2))
    z = -0.55 * np.cos(np.pi * s)
    prof = _resample(np.stack([r, z], 1), n_profile)
    prof[[0, -1], 0] = 0.0
    return revolve(prof[:, 0], prof[:, 1], n_around)


MIXED_RING = {"major": 0.37, "tube": 0.045}  # the body's waist radius is ~0.27: a 0.055 gap


def mixed_ring_mesh(n_along: int = 192, n_around: int = 32) -> tuple[np.ndarray, ...]:
    """The conductor ring of the mixed scene: a torus around the body's waist (z = 0), exact normals."""
    R, t = MIXED_RING["major"], MIXED_RING["tube"]
    u = np.linspace(0, 2 * np.pi, n_along, endpoint=False)
    v = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    U, V = np.meshgrid(u, v, indexing="ij")
    nrm = np.stack([np.cos(V) * np.cos(U), np.cos(V) * np.sin(U), np.sin(V)], -1)
    centre = np.stack([R * np.cos(U), R * np.sin(U), np.zeros_like(U)], -1)
    verts = (centre + t * nrm).reshape(-1, 3)
    nrm = nrm.reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_along), np.arange(n_around), indexing="ij")
    idx = lambda a, b: (a % n_along) * n_around + b % n_around  # noqa: E731
    faces = np.concatenate([np.stack([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], -1).reshape(-1, 3),
                            np.stack([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)], -1).reshape(-1, 3)])
    return _oriented(verts, faces, nrm)


def _strip(a: np.ndarray, b: np.ndarray, na: np.ndarray, nb: np.ndarray, closed: bool) -> tuple[np.ndarray, ...]:
    """Quads between two rows of points a[k], b[k] (normals na, nb), open or closed around."""
    m = len(a)
    k = np.arange(m if closed else m - 1)
    k1 = (k + 1) % m
    faces = np.concatenate([np.stack([k, k1, m + k1], 1), np.stack([k, m + k1, m + k], 1)])
    return _oriented(np.concatenate([a, b]), faces, np.concatenate([na, nb]))


def _fan(centre: np.ndarray, ring: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, ...]:
    """A flat disc: triangles from `centre` to each edge of the closed `ring`, one normal throughout."""
    m = len(ring)
    k = np.arange(m)
    faces = np.stack([np.zeros(m, int), 1 + k, 1 + (k + 1) % m], 1)
    verts = np.concatenate([[centre], ring])
    return _oriented(verts, faces, np.broadcast_to(normal, verts.shape).copy())


def _join(parts) -> tuple[np.ndarray, ...]:
    verts, faces, nrm, n = [], [], [], 0
    for v, f, nn in parts:
        verts.append(v)
        faces.append(f + n)
        nrm.append(nn)
        n += len(v)
    return np.concatenate(verts), np.concatenate(faces), _normalize(np.concatenate(nrm))


GEAR = {"teeth": 12, "tip": 0.5, "root": 0.42, "thickness": 0.26, "spike_radius": 0.035, "spike_length": 0.32,
        "hole_radius": 0.2, "hole_depth": 0.16}


def gear_mesh(n_arc: int = 6) -> tuple[np.ndarray, ...]:
    """A spur gear standing on edge (~1 unit across, axis along world y): a disc of GEAR["thickness"]
    with GEAR["teeth"] trapezoidal teeth (root arc 40 % of the pitch, flanks 10 % each, tip arc 40 %),
    a thin axle of GEAR["spike_radius"] sticking out of its -y face and a blind cylindrical hole in its
    +y face. Every crease (tooth corners, rims, the axle's and the hole's edges) is kept sharp: each
    flat or smoothly curved patch has its own vertices and normals (flat: the face's, arcs and
    cylinders: radial), so Mitsuba's interpolated shading normals do not round the edges; merged, the
    patches are one watertight surface. Centred on its bounding box's middle. Returns vertices, faces,
    normals."""
    g = GEAR
    half = g["thickness"] / 2
    pitch = 2 * np.pi / g["teeth"]
    frac = np.linspace(0, 1, n_arc + 1)
    # the outline, the angle running from +x towards +z: per tooth a root arc then a tip arc; flanks join them
    ang = np.concatenate([np.concatenate([i * pitch + 0.4 * pitch * frac, i * pitch + (0.5 + 0.4 * frac) * pitch])
                          for i in range(g["teeth"])])
    rad = np.tile(np.r_[np.full(n_arc + 1, g["root"]), np.full(n_arc + 1, g["tip"])], g["teeth"])
    c, s = np.cos(ang), np.sin(ang)
    radial = np.stack([c, np.zeros_like(c), s], 1)
    axis = np.array([0.0, 1.0, 0.0])

    def ring(r, y):
        return np.stack([r * c, np.full_like(c, y), r * s], 1)

    outline_lo, outline_hi = ring(rad, -half), ring(rad, half)
    parts = []
    per_tooth = 2 * (n_arc + 1)
    for i in range(g["teeth"]):
        for j0 in (0, n_arc + 1):  # the root arc, the tip arc: smooth, radial normals
            k = i * per_tooth + j0 + np.arange(n_arc + 1)
            parts.append(_strip(outline_lo[k], outline_hi[k], radial[k], radial[k], closed=False))
        for a in (i * per_tooth + n_arc, i * per_tooth + per_tooth - 1):  # the flanks: flat
            k = np.array([a, (a + 1) % len(ang)])
            fn = np.cross(axis, outline_lo[k[1]] - outline_lo[k[0]])  # outward
            fn = np.broadcast_to(fn, (2, 3))
            parts.append(_strip(outline_lo[k], outline_hi[k], fn, fn, closed=False))
    # -y face: an annulus round the axle, the axle's side, its flat end
    sr, end = g["spike_radius"], -half - g["spike_length"]
    down = np.broadcast_to(-axis, outline_lo.shape)
    parts.append(_strip(outline_lo, ring(sr, -half), down, down, closed=True))
    parts.append(_strip(ring(sr, -half), ring(sr, end), radial, radial, closed=True))
    parts.append(_fan(np.array([0.0, end, 0.0]), ring(sr, end), -axis))
    # +y face: an annulus round the hole, the hole's wall (normals towards the axis), its floor
    hr, floor = g["hole_radius"], half - g["hole_depth"]
    up = np.broadcast_to(axis, outline_hi.shape)
    parts.append(_strip(outline_hi, ring(hr, half), up, up, closed=True))
    parts.append(_strip(ring(hr, half), ring(hr, floor), -radial, -radial, closed=True))
    parts.append(_fan(np.array([0.0, floor, 0.0]), ring(hr, floor), axis))
    verts, faces, nrm = _join(parts)
    verts[:, 1] -= 0.5 * (verts[:, 1].min() + verts[:, 1].max())
    return verts, faces, nrm


def albedo_texture(width: int = 1024, height: int = 512) -> np.ndarray:
    """sRGB uint8 albedo [H, W, 3]: a coloured checkerboard with soft stripes (spatially varying)."""
    palette = np.array([[200, 60, 50], [230, 190, 70], [60, 140, 200], [70, 170, 90], [210, 210, 210],
                        [120, 70, 160]], float)
    v, u = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width, indexing="ij")
    cu, cv = np.floor(u * 16).astype(int), np.floor(v * 8).astype(int)
    img = palette[(cu * 7 + cv * 3) % len(palette)]
    stripe = 0.75 + 0.25 * np.cos(2 * np.pi * 40 * v)[..., None]
    return np.clip(img * stripe, 0, 255).astype(np.uint8)


def procedural_sky(width: int = 512) -> np.ndarray:
    """Linear RGB lat-long [W/2, W, 3] in Mitsuba's convention (+y up): sky gradient, dim ground,
    a small bright sun and two rectangular window lights (specular structure for glossy objects)."""
    from polgs.latlong import mitsuba_latlong_directions

    d = mitsuba_latlong_directions(height=width // 2, width=width)
    up = d[..., 1]
    sky = np.where(up[..., None] > 0,
                   np.array([0.35, 0.55, 1.0]) * (0.4 + 0.6 * up[..., None]) + np.array([0.6, 0.6, 0.55]) * (1 - up[..., None]) ** 4,
                   np.array([0.25, 0.22, 0.2]) * (0.6 + 0.4 * (1 + up[..., None])))
    sun_dir = _normalize(np.array([0.5, 0.6, 0.4]))
    sky = sky + 40.0 * (np.sum(d * sun_dir, -1) > np.cos(np.radians(3.0)))[..., None]
    for centre, size in (((-0.8, 0.35, 0.3), (0.25, 0.18)), ((0.2, 0.3, -0.9), (0.15, 0.25))):
        c = _normalize(np.array(centre))
        e1 = _normalize(np.cross([0.0, 1.0, 0.0], c))
        e2 = np.cross(c, e1)
        cosang = np.sum(d * c, -1)
        a, b = np.sum(d * e1, -1) / np.maximum(cosang, 1e-6), np.sum(d * e2, -1) / np.maximum(cosang, 1e-6)
        win = (cosang > 0) & (np.abs(a) < size[0]) & (np.abs(b) < size[1])
        sky = sky + 6.0 * win[..., None]
    return sky.astype(np.float32)


def open3d_sky(name: str, width: int = 512, clip: float = 100.0) -> np.ndarray:
    """open3d's `<name>_skybox.ktx` as a Mitsuba lat-long [W/2, W, 3] (both +y up), clipped at `clip`."""
    from .envmap import cube_to_mitsuba_latlong, open3d_skybox_path, read_ktx_cubemap

    return np.minimum(cube_to_mitsuba_latlong(read_ktx_cubemap(open3d_skybox_path(name)), width), clip)


SHIPPED_ENVMAPS = Path(__file__).resolve().parents[1] / "scenes" / "envmaps"


def convert_open3d_envmap(path: str | Path) -> Path:
    """Write `o3d_<name>.exr` (as shipped in SHIPPED_ENVMAPS) from the installed open3d's skybox."""
    path = Path(path)
    _write_rgb_exr(path, open3d_sky(path.name[4:-4]), half=True)
    return path


def _shipped_envmap(path: Path) -> None:
    import shutil

    from polgs.atomic import write_atomic

    src = SHIPPED_ENVMAPS / path.name
    if not src.is_file():
        raise FileNotFoundError(f"{path.name} is not among the shipped environment maps in {SHIPPED_ENVMAPS}")
    write_atomic(path, lambda tmp: shutil.copyfile(src, tmp))


def _write_rgb_exr(path: Path, img: np.ndarray, half: bool = False) -> None:
    write_exr(path, {c: img[..., i] for i, c in enumerate("RGB")}, half=half)


def _write_png(path: Path, img: np.ndarray) -> None:
    from PIL import Image

    from polgs.atomic import write_atomic

    def _write(tmp):
        Image.fromarray(img).save(tmp, format="PNG")

    write_atomic(path, _write)


def _mesh_writer(fn: Callable) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        out = fn()
        write_mesh(path, out[0], out[1], normals=out[2], uv=out[3] if len(out) > 3 else None)
    return write


RECIPES: dict[str, Callable[[Path], None]] = {
    "blob.ply": _mesh_writer(blob_mesh),
    "knot.ply": _mesh_writer(knot_mesh),
    "vase.ply": _mesh_writer(vase_mesh),
    "bowl.ply": _mesh_writer(bowl_mesh),
    "mixed_body.ply": _mesh_writer(mixed_body_mesh),
    "mixed_ring.ply": _mesh_writer(mixed_ring_mesh),
    "gear.ply": _mesh_writer(gear_mesh),
    "albedo_checker.png": lambda p: _write_png(p, albedo_texture()),
    "sky.exr": lambda p: _write_rgb_exr(p, procedural_sky()),
}


def has_recipe(filename: str) -> bool:
    return filename in RECIPES or (filename.startswith("o3d_") and filename.endswith(".exr"))


def make(path: str | Path) -> Path:
    """Generate the asset `path` from the recipe named by its file name."""
    path = Path(path)
    name = path.name
    if name in RECIPES:
        RECIPES[name](path)
    elif name.startswith("o3d_") and name.endswith(".exr"):
        _shipped_envmap(path)
    else:
        raise KeyError(f"no recipe for asset {name}")
    return path
