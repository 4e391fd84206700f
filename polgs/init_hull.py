"""Surfel initialization from the masks' visual hull: no external point cloud needed.

The official PolGS code carves ~1M random points with the masks. We carve a voxel grid instead and seed
surfels on the hull's surface with the hull's outward normals: on a CPU budget a few tens of thousands of
well-placed, well-oriented surfels converge much faster than a million random ones
(`HullInit.surface_only=False` gives the official behaviour: points throughout the hull, random rotations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera


@dataclass
class HullInit:
    """Settings of the visual-hull initialization."""

    grid: int = 96  # voxels along each side of the carving cube
    n_points: int = 20000  # surfels to seed
    surface_only: bool = True  # seed on the hull surface with hull normals (else throughout, random rotations)
    min_views_inside: float = 1.0  # fraction of the views whose masks must contain a voxel
    outside_image_is_empty: bool = True  # the object is fully in view, so off-image means empty
    seed: int = 0


def _axes_meeting_point(cameras: list[Camera]) -> np.ndarray:
    """Least-squares point closest to every camera's optical axis (where the rig looks)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in cameras:
        d = cam.w2c[2, :3]  # optical axis (camera z) in world
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ cam.center
    if np.linalg.matrix_rank(A) < 3:  # all axes parallel: fall back to a point in front of the cameras
        return np.mean([c.center + 2.0 * c.w2c[2, :3] for c in cameras], axis=0)
    return np.linalg.solve(A, b)


def bounding_cube(cameras: list[Camera], masks: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """(centre [3], half side) of a cube that holds everything the masks can contain."""
    c = _axes_meeting_point(cameras)
    half = 0.0
    for cam, m in zip(cameras, masks):
        v, u = np.nonzero(m)
        if len(u) == 0:
            continue
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T
        cosang = rays[:, 2] / np.linalg.norm(rays, axis=1)
        ang = np.arccos(np.clip(cosang, -1, 1)).max()
        # centre's offset from this camera's axis, plus the cone radius at the centre's distance
        dist = np.linalg.norm(c - cam.center)
        off = np.linalg.norm(np.cross(c - cam.center, cam.w2c[2, :3]))
        half = max(half, dist * np.tan(min(ang + 0.05, 1.4)) + off)
    if half == 0.0:
        raise ValueError("visual hull: every mask is empty")
    return c, half


def mask_lookup(cam: Camera, mask: np.ndarray, pts: np.ndarray):
    """Where points [N, 3] fall in one view: (in front of the camera, projected inside the image, on the
    mask there), three [N] bool arrays; the pixel is the nearest one to the projection."""
    uv, z = cam.project(pts)
    ui, vi = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    front = z > 0
    in_image = front & (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height)
    on_mask = np.zeros(len(pts), bool)
    idx = np.nonzero(in_image)[0]
    on_mask[idx] = mask[vi[idx], ui[idx]]
    return front, in_image, on_mask


def edge_distance(mask: np.ndarray) -> np.ndarray:
    """[H, W]: each mask pixel's distance (px) from its centre to the nearest background pixel centre (the
    Euclidean distance transform: 1 on the mask's edge pixels, √2 on their diagonal neighbours), 0 off the
    mask. The one definition of distance to a silhouette: `grow_mask` (from outside), polgs.metrics' edge
    bands and polgs.hullprior's band (from inside)."""
    from scipy.ndimage import distance_transform_edt

    return distance_transform_edt(np.asarray(mask, bool))


def grow_mask(mask: np.ndarray, px: float) -> np.ndarray:
    """The mask with every pixel within `px` pixels (Euclidean, centre to centre) of it added."""
    mask = np.asarray(mask, bool)
    if px <= 0 or not mask.any():
        return mask
    return edge_distance(~mask) <= px


def carve(cameras: list[Camera], masks: list[np.ndarray], grid: int, min_views_inside: float = 1.0,
          outside_image_is_empty: bool = True):
    """Occupancy [grid]^3 (bool), voxel centres [grid^3, 3] and voxel size of the masks' visual hull.

    A voxel survives when it lies inside the masks of (a fraction `min_views_inside` of) the views. With
    `outside_image_is_empty` (the object is fully in every view, as in our datasets) projecting off an
    image carves a voxel; without it, such views say nothing about it.
    """
    centre, half = bounding_cube(cameras, masks)
    ax = np.linspace(-half, half, grid, endpoint=False) + half / grid
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    pts = np.stack([X, Y, Z], -1).reshape(-1, 3) + centre
    inside = np.zeros(len(pts), np.int32)
    seen = np.zeros(len(pts), np.int32)
    for cam, m in zip(cameras, masks):
        front, in_image, on_mask = mask_lookup(cam, m, pts)
        seen += in_image if not outside_image_is_empty else front
        inside += on_mask
    occ = (seen > 0) & (inside >= np.ceil(min_views_inside * seen - 1e-9))
    if not occ.any():
        raise ValueError("visual hull is empty: the masks do not agree on any point (bad cameras or masks?)")
    return occ.reshape(grid, grid, grid), pts, 2 * half / grid


def hull_points(cameras: list[Camera], masks: list[np.ndarray], cfg: HullInit = HullInit()):
    """Seed points [N, 3], unit normals [N, 3] (outward; random for interior points) and spacing."""
    from scipy.ndimage import binary_erosion, gaussian_filter

    occ, pts, voxel = carve(cameras, masks, cfg.grid, cfg.min_views_inside, cfg.outside_image_is_empty)
    rng = np.random.default_rng(cfg.seed)
    flat = occ.reshape(-1)
    if cfg.surface_only:
        shell = occ & ~binary_erosion(occ, border_value=0)
        cand = np.nonzero(shell.reshape(-1))[0]
    else:
        cand = np.nonzero(flat)[0]
    pick = rng.choice(cand, size=cfg.n_points, replace=len(cand) < cfg.n_points)
    p = pts[pick] + (rng.random((cfg.n_points, 3)) - 0.5) * voxel
    if cfg.surface_only:
        smooth = gaussian_filter(occ.astype(np.float32), sigma=1.5)
        g = np.stack(np.gradient(smooth), -1).reshape(-1, 3)[pick]
        n = -g
        bad = np.linalg.norm(n, axis=1) < 1e-8
        n[bad] = rng.normal(size=(bad.sum(), 3))
    else:
        n = rng.normal(size=(cfg.n_points, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    area = shell.sum() * voxel**2 if cfg.surface_only else flat.sum() * voxel**2
    spacing = float(np.sqrt(area / cfg.n_points))
    return p, n, spacing
