"""Shared helpers for the polsynth tests: tiny scene XMLs and in-process CLI runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polgs.camera import look_at

mi = None


def lookat_xml(eye, target, up) -> str:
    f = lambda v: ", ".join(f"{x:.9g}" for x in v)  # noqa: E731
    return f'<transform name="to_world"><lookat origin="{f(eye)}" target="{f(target)}" up="{f(up)}"/></transform>'


def rolled_up(eye, target, roll_deg, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The up vector of a look-at camera rolled by roll_deg about its view axis."""
    R = look_at(eye, target, up)[:3, :3]  # rows: x right, y down, z forward (world)
    a = np.radians(roll_deg)
    up0 = -R[1]
    right = R[0]
    return np.cos(a) * up0 + np.sin(a) * right


def sensor_xml(eye, target, up, width, height, fov=35.0) -> str:
    return (f'<sensor type="perspective"><float name="fov" value="{fov}"/>{lookat_xml(eye, target, up)}'
            f'<film type="hdrfilm"><integer name="width" value="{width}"/><integer name="height" value="{height}"/>'
            f'</film></sensor>')


def sphere_scene(path: Path, bsdf: str, sensors: str = "", emitter: str = '<emitter type="constant"/>') -> Path:
    path.write_text(f'<scene version="3.0.0"><shape type="sphere"><float name="radius" value="1"/>{bsdf}</shape>'
                    f'{emitter}{sensors}</scene>')
    return path


DIFFUSE_PPLASTIC = ('<bsdf type="pplastic"><rgb name="diffuse_reflectance" value="0.6"/>'
                    '<float name="specular_reflectance" value="0"/><float name="int_ior" value="1.5"/>'
                    '<float name="ext_ior" value="1"/></bsdf>')
MIRROR_CONDUCTOR = '<bsdf type="conductor"><float name="eta" value="1.5"/><float name="k" value="0"/></bsdf>'


def back_project(cam, depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """World points [N, 3] of the mask pixels from a camera-z depth map."""
    _, d = cam.pixel_rays()
    fwd = cam.w2c[2, :3]
    t = depth / np.sum(d * fwd, -1)  # camera z -> distance along the unit ray
    return (cam.center + t[..., None] * d)[mask]


def run_cli(*args) -> int:
    from polsynth.cli import main

    return main([str(a) for a in args])


def point_mesh_distance(points: np.ndarray, V: np.ndarray, F: np.ndarray, k: int = 24) -> np.ndarray:
    """Distance of points [N,3] to a triangle mesh, exact for points whose closest point lies inside
    one of the k triangles with the nearest centroids (true for points on or near a fine mesh);
    otherwise the nearest-vertex distance (an upper bound)."""
    from scipy.spatial import cKDTree

    tri = V[F]  # [T, 3, 3]
    _, idx = cKDTree(tri.mean(1)).query(points, k=k)  # [N, k]
    a, b, c = tri[idx, 0], tri[idx, 1], tri[idx, 2]  # [N, k, 3]
    p = points[:, None]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    dist_plane = np.abs(np.sum((p - a) * n, -1))
    q = p - np.sum((p - a) * n, -1, keepdims=True) * n
    # barycentric coordinates of the projection
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = np.sum(v0 * v0, -1), np.sum(v0 * v1, -1), np.sum(v1 * v1, -1)
    d20, d21 = np.sum(v2 * v0, -1), np.sum(v2 * v1, -1)
    den = d00 * d11 - d01 ** 2
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    inside = (v >= -1e-6) & (w >= -1e-6) & (v + w <= 1 + 1e-6)
    d_in = np.where(inside, dist_plane, np.inf).min(1)
    d_vert = cKDTree(V).query(points)[0]
    return np.minimum(d_in, d_vert)
