"""Triangle meshes from rendered depth: TSDF fusion (default) or screened Poisson (open3d).

Both take per-view depth maps (camera z), masks and cameras, so they work the same on a
reconstruction's renders and on ground truth (which the tests use to check them).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from .camera import Camera


def _o3d():
    try:
        import open3d as o3d
    except ImportError as e:  # open3d needs libusb-1.0 at import
        raise RuntimeError(f"meshing needs open3d (pip install open3d-cpu; Debian libusb-1.0-0): {e}") from None
    return o3d


def backproject(depth: np.ndarray, mask: np.ndarray, cam: Camera) -> np.ndarray:
    """World points [M, 3] of the masked pixels with depth > 0."""
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)
    pc = (pix @ np.linalg.inv(cam.K).T) * z[:, None]
    R, t = cam.w2c[:3, :3], cam.w2c[:3, 3]
    return (pc - t) @ R


def tsdf_fusion(depths: list[np.ndarray], masks: list[np.ndarray], cameras: list[Camera],
                lo: np.ndarray, hi: np.ndarray, resolution: int = 256,
                sdf_trunc: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fuse masked depth maps into a TSDF over the cube around [lo, hi] and extract its zero level set.

    Returns (vertices [V, 3], faces [F, 3]). A uniform volume: open3d's scalable one returned empty
    meshes for small images here.
    """
    o3d = _o3d()
    extent = float(np.max(np.asarray(hi) - np.asarray(lo))) * 1.1
    centre = (np.asarray(lo) + np.asarray(hi)) / 2
    voxel = extent / resolution
    sdf_trunc = sdf_trunc if sdf_trunc is not None else 4.0 * voxel
    vol = o3d.pipelines.integration.UniformTSDFVolume(
        length=extent, resolution=int(resolution), sdf_trunc=float(sdf_trunc),
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=centre - extent / 2)
    for depth, mask, cam in zip(depths, masks, cameras):
        d = np.where(mask, depth, 0.0).astype(np.float32)
        color = np.zeros((*d.shape, 3), np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(color), o3d.geometry.Image(np.ascontiguousarray(d)), depth_scale=1.0,
            depth_trunc=float(d.max() + 1.0), convert_rgb_to_intensity=False)
        intr = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.K[0, 0], cam.K[1, 1],
                                                 cam.K[0, 2], cam.K[1, 2])
        vol.integrate(rgbd, intr, np.ascontiguousarray(cam.w2c))
    mesh = vol.extract_triangle_mesh()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def poisson(points: np.ndarray, normals: np.ndarray, depth: int = 8,
            density_quantile: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson surface of oriented points; drops the lowest-density vertices (spurious closure)."""
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    dens = np.asarray(dens)
    if density_quantile > 0 and len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def mesh_from_depth(depths, masks, cameras, normals=None, method: Literal["tsdf", "poisson"] = "tsdf",
                    resolution: int = 256, poisson_depth: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Mesh the object seen in (depth, mask, camera) views; `resolution` voxels along the longest side."""
    pts = [backproject(d, m, c) for d, m, c in zip(depths, masks, cameras)]
    allp = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(allp) < 10:
        raise ValueError("meshing: the rendered depth covers almost no pixels (empty reconstruction?)")
    lo, hi = np.percentile(allp, 0.5, axis=0), np.percentile(allp, 99.5, axis=0)
    if method == "tsdf":
        return tsdf_fusion(depths, masks, cameras, lo, hi, resolution)
    if method == "poisson":
        if normals is None:
            raise ValueError("Poisson meshing needs rendered normals")
        nrm = np.concatenate([n[m & (d > 0)] for n, m, d in zip(normals, masks, depths)])
        return poisson(allp, nrm, depth=poisson_depth)
    raise ValueError(f"unknown meshing method {method!r}; expected 'tsdf' or 'poisson'")


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """`faces` wound so that their normals point away from the mesh's centroid on the whole (area-weighted):
    one flip for the whole mesh, never per face, so a consistently wound mesh stays consistent."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if not len(f):
        return f
    tri = v[f]
    area_normal = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = (area_normal * (tri.mean(1) - v.mean(0))).sum()
    return f[:, ::-1].copy() if outward < 0 else f


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals [V, 3]: the area-weighted mean of the adjacent faces' normals (right-handed winding);
    a vertex on no face (or on degenerate faces only) gets +z."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    n = np.zeros_like(v)
    if len(f):
        tri = v[f]
        area_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # |.| = twice the area
        for k in range(3):
            np.add.at(n, f[:, k], area_normal)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])


def surfel_colors(points: np.ndarray, xyz: np.ndarray, rgb: np.ndarray, opacity: np.ndarray,
                  k: int = 4) -> np.ndarray:
    """Colour [P, 3] at each point: the opacity-weighted mean of the fitted colour (the diffuse, linear) of its
    k nearest surfels, clipped to [0, 1]."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    if not len(xyz):
        raise ValueError("no surfels to colour the mesh from")
    k = min(int(k), len(xyz))
    _, idx = cKDTree(xyz).query(np.asarray(points, np.float64), k=k)
    idx = idx.reshape(len(points), k)
    w = np.maximum(np.asarray(opacity, np.float64).reshape(-1)[idx], 1e-6)[..., None]
    return np.clip((np.asarray(rgb, np.float64)[idx] * w).sum(1) / w.sum(1), 0.0, 1.0)
