"""Standard output writers for a reconstruction: 3DGS surfel PLY, mesh PLY/OBJ, lat-long environment EXR,
and a Mitsuba 3 scene XML that re-renders the reconstruction with polsynth's polarized variants.

Surfels PLY — the attribute layout of the original 3DGS code (graphdeco `GaussianModel.save_ply`; Gaussian
Surfels and PolGS write the same), binary little-endian float32, one `vertex` element and nothing else:
    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  f_rest_0 .. f_rest_44  opacity  scale_0 scale_1 scale_2  rot_0 .. rot_3
f_dc = (rgb - 0.5) / C0 (SH degree 0, polgs.activation.color_to_dc), f_rest = 0 (SH degree 3 of view-independent
colour), opacity = logit(alpha), scale = log(s), rot = unit quaternion (w, x, y, z). A 2D surfel's flat third
axis is stored as log(max(s, 1e-7)). The three readers this is for (docs/interop.md, "Outputs"):
graphdeco's `load_ply` at its default SH degree 3 asserts 45 f_rest_*; SIBR reads a fixed 62-float record per
vertex after the header; SuperSplat (PlayCanvas's PLY parser) refuses `list` properties (a `face` element) and
any header line but format/element/property/comment. `f_rest=0` drops the f_rest_* (graphdeco at SH degree 0).

Lat-long environments: `write_envmap_exr` writes polgs's layout (polgs.latlong: world z up, the
layout of every envmap.exr a dataset or a run holds). A Mitsuba scene needs Mitsuba's own layout
(polgs.latlong as well), so `mitsuba_envmap_image` resamples into it; placed with envmap
to_world = ENVMAP_TO_WORLD (a proper rotation taking Mitsuba's local +y to world +z; the test checks
Mitsuba's envmap lookup against ours), its first row is the zenith and its last the nadir.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..camera import Camera
from ..activation import color_to_dc, dc_to_color, expit, logit
from ..atomic import write_atomic
from ..exr import write_exr
from ..latlong import latlong_lookup, mitsuba_latlong_directions

ENVMAP_TO_WORLD = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


# ---------------------------------------------------------------------------------------------- surfels


def surfel_attribute_names(f_rest: int = 45) -> list[str]:
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{k}" for k in range(f_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def write_surfels_ply(
    path: str | os.PathLike,
    xyz: np.ndarray,  # [N, 3] world positions
    normals: np.ndarray,  # [N, 3] unit normals
    rgb: np.ndarray,  # [N, 3] colours (the value SH degree 0 evaluates to)
    opacity: np.ndarray,  # [N] in (0, 1)
    scale: np.ndarray,  # [N, 3] (or [N, 2] for 2D surfels) positive extents
    rotation: np.ndarray,  # [N, 4] quaternions (w, x, y, z), normalised here
    f_rest: int = 45,
) -> None:
    """Write surfels in the 3DGS PLY layout (activated values in, stored pre-activation), atomically.
    f_rest: how many zero f_rest_* to write (45: SH degree 3, what graphdeco and SIBR read; 0: none)."""
    if f_rest not in (0, 9, 24, 45):
        raise ValueError(f"f_rest must be 3 ((d + 1)^2 - 1) for an SH degree d (0, 9, 24 or 45), got {f_rest}")
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    N = len(xyz)
    normals = np.asarray(normals, np.float64).reshape(N, 3)
    rgb = np.asarray(rgb, np.float64).reshape(N, 3)
    op = np.clip(np.asarray(opacity, np.float64).reshape(N), 1e-7, 1 - 1e-7)
    sc = np.asarray(scale, np.float64).reshape(N, -1)
    if sc.shape[1] == 2:
        sc = np.concatenate([sc, np.zeros((N, 1))], 1)
    if sc.shape[1] != 3:
        raise ValueError(f"scale must be [N, 2] or [N, 3], got {sc.shape}")
    q = np.asarray(rotation, np.float64).reshape(N, 4)
    qn = np.linalg.norm(q, axis=1, keepdims=True)
    if (qn < 1e-12).any():
        raise ValueError("rotation has zero quaternions")
    cols = [xyz, normals, color_to_dc(rgb), np.zeros((N, f_rest)), logit(op)[:, None],
            np.log(np.maximum(sc, 1e-7)), q / qn]
    data = np.ascontiguousarray(np.concatenate(cols, 1).astype("<f4"))
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {N}"]
    header += [f"property float {name}" for name in surfel_attribute_names(f_rest)] + ["end_header", ""]
    ply = "\n".join(header).encode("ascii") + data.tobytes()
    write_atomic(Path(path), lambda tmp: Path(tmp).write_bytes(ply))


def read_ply_vertices(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The `vertex` element of a PLY file (binary or ASCII, read by trimesh) as {property name: [N]}."""
    import trimesh

    try:
        with open(path, "rb") as f:
            elements = trimesh.exchange.ply.load_ply(f)["metadata"]["_ply_raw"]
        data = elements["vertex"]["data"]
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"{path} is not a PLY file with a vertex element ({e})") from None
    return {name: np.array(data[name]).reshape(len(data)) for name in data.dtype.names}


def read_surfels_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a 3DGS-layout PLY back as activated values: xyz, normals, rgb, opacity, scale, rotation."""
    v = read_ply_vertices(path)
    st = lambda *ks: np.stack([v[k] for k in ks], 1).astype(np.float64)  # noqa: E731
    return {
        "xyz": st("x", "y", "z"),
        "normals": st("nx", "ny", "nz"),
        "rgb": dc_to_color(st("f_dc_0", "f_dc_1", "f_dc_2")),
        "opacity": expit(v["opacity"].astype(np.float64)),
        "scale": np.exp(st("scale_0", "scale_1", "scale_2")),
        "rotation": st("rot_0", "rot_1", "rot_2", "rot_3"),
    }


# ---------------------------------------------------------------------------------------------- meshes


def write_mesh(
    path: str | os.PathLike,
    vertices: np.ndarray,  # [V, 3]
    faces: np.ndarray,  # [F, 3] int
    normals: np.ndarray | None = None,  # [V, 3]
    colors: np.ndarray | None = None,  # [V, 3] in [0, 1]
    uv: np.ndarray | None = None,  # [V, 2] texture coordinates (PLY: properties s, t, which Mitsuba reads)
) -> None:
    """Write a triangle mesh as .ply (binary) or .obj (chosen by suffix), atomically, via trimesh."""
    import trimesh

    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in ("ply", "obj"):
        raise ValueError(f"mesh format must be .ply or .obj, got {path.name}")
    faces = np.asarray(faces, np.int64)
    vertices = np.asarray(vertices, np.float64)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError("faces index vertices that do not exist")
    kw = {}
    if normals is not None:
        kw["vertex_normals"] = np.asarray(normals, np.float64)
    if colors is not None:
        kw["vertex_colors"] = np.round(np.clip(np.asarray(colors), 0, 1) * 255).astype(np.uint8)
    if uv is not None:
        kw["visual"] = trimesh.visual.TextureVisuals(uv=np.asarray(uv, np.float64))
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, **kw)

    def write(tmp):
        if kind == "ply":
            data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=normals is not None)
        else:
            data = mesh.export(file_type="obj", include_normals=normals is not None,
                               include_color=colors is not None)
        Path(tmp).write_bytes(data if isinstance(data, bytes) else data.encode())

    write_atomic(path, write)


# ---------------------------------------------------------------------------------------------- envmap


def mitsuba_envmap_image(image: np.ndarray, height: int | None = None) -> np.ndarray:
    """Resample a polgs lat-long image [H, W, 3] (polgs.latlong) into Mitsuba's layout [H', 2H', 3]
    (module docstring), to be loaded with envmap to_world = ENVMAP_TO_WORLD."""
    img = np.asarray(image, np.float32)
    h = int(height or img.shape[0])
    return latlong_lookup(img, mitsuba_latlong_directions(height=h, width=2 * h, to_world=ENVMAP_TO_WORLD))


def write_envmap_exr(path: str | os.PathLike, image: np.ndarray, half: bool = False) -> None:
    """Write a lat-long environment [H, 2H, 3] (linear RGB, polgs.latlong's convention) as an RGB EXR."""
    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[1] != 2 * img.shape[0]:
        raise ValueError(f"a lat-long environment is [H, 2H, 3], got {img.shape}")
    write_exr(path, {"R": img[..., 0], "G": img[..., 1], "B": img[..., 2]}, half=half)


# ---------------------------------------------------------------------------------------------- Mitsuba


def _matrix(M: np.ndarray) -> str:
    return " ".join(f"{x:.10g}" for x in np.asarray(M, float).ravel())


def mitsuba_sensor_to_world(camera: Camera) -> np.ndarray:
    """Mitsuba's sensor to_world (local x left, y up, z forward) from an OpenCV camera."""
    return camera.c2w @ np.diag([-1.0, -1.0, 1.0, 1.0])


def write_mitsuba_scene(
    path: str | os.PathLike,
    mesh_file: str,
    envmap_file: str,
    diffuse_rgb=(0.5, 0.5, 0.5),
    ior: float = 1.5,
    roughness: float = 0.05,
    specular: float = 1.0,
    cameras: list[Camera] | None = None,
    spp: int = 256,
    env_scale: float = 1.0,
) -> Path:
    """A Mitsuba 3 scene of a reconstruction: the mesh with a `pplastic` BSDF (Baek et al.'s pBRDF, the
    one polarized BSDF with a diffuse colour), the recovered lat-long envmap (the file must be in
    Mitsuba's layout: see `mitsuba_envmap_image`; placed by ENVMAP_TO_WORLD), a `stokes` integrator around `path`, and one sensor per camera
    (film size and horizontal field of view; the principal point must be centred). File names are
    written as given (relative ones resolve against the XML's folder). Load it in a *_polarized variant.
    """
    path = Path(path)
    r, g, b = (float(c) for c in diffuse_rgb)
    M = np.eye(4)
    M[:3, :3] = ENVMAP_TO_WORLD
    parts = [
        '<scene version="3.0.0">',
        '    <integrator type="stokes">\n        <integrator type="path"><integer name="max_depth" value="8"/></integrator>\n    </integrator>',
        f'    <emitter type="envmap">\n        <string name="filename" value={quoteattr(str(envmap_file))}/>\n'
        f'        <float name="scale" value="{env_scale:.10g}"/>\n'
        f'        <transform name="to_world"><matrix value="{_matrix(M)}"/></transform>\n    </emitter>',
        f'    <bsdf type="pplastic" id="recovered">\n        <rgb name="diffuse_reflectance" value="{r:.6g} {g:.6g} {b:.6g}"/>\n'
        f'        <float name="specular_reflectance" value="{specular:.6g}"/>\n'
        f'        <float name="int_ior" value="{ior:.6g}"/>\n        <float name="alpha" value="{roughness:.6g}"/>\n    </bsdf>',
    ]
    kind = "obj" if str(mesh_file).lower().endswith(".obj") else "ply"
    parts.append(f'    <shape type="{kind}">\n        <string name="filename" value={quoteattr(str(mesh_file))}/>\n'
                 '        <ref id="recovered"/>\n    </shape>')
    for cam in cameras or []:
        if abs(cam.K[0, 2] - (cam.width / 2 - 0.5)) > 1e-3 or abs(cam.K[1, 2] - (cam.height / 2 - 0.5)) > 1e-3:
            raise ValueError("write_mitsuba_scene: only cameras with a centred principal point are supported")
        if abs(cam.K[0, 0] - cam.K[1, 1]) > 1e-6 * cam.K[0, 0]:
            raise ValueError("write_mitsuba_scene: Mitsuba's perspective sensor needs square pixels (fx = fy)")
        fov = np.degrees(2 * np.arctan(cam.width / (2 * cam.K[0, 0])))
        parts.append(
            f'    <sensor type="perspective">\n        <string name="fov_axis" value="x"/>\n'
            f'        <float name="fov" value="{fov:.10g}"/>\n'
            f'        <transform name="to_world"><matrix value="{_matrix(mitsuba_sensor_to_world(cam))}"/></transform>\n'
            f'        <sampler type="independent"><integer name="sample_count" value="{spp}"/></sampler>\n'
            f'        <film type="hdrfilm"><integer name="width" value="{cam.width}"/>'
            f'<integer name="height" value="{cam.height}"/><string name="pixel_format" value="rgb"/>'
            '<rfilter type="box"/></film>\n    </sensor>')
    parts.append("</scene>\n")
    write_atomic(path, lambda tmp: Path(tmp).write_text("\n".join(parts)))
    return path
