"""A Mitsuba-free analytic dataset for fast trainer tests: a glossy sphere under a smooth sky.

Per pixel: exact ray/sphere intersection, GT normal and depth, diffuse albedo (optionally varying with
position), the mirror reflection of a smooth procedural environment as the specular lobe, and Stokes
from polgs.pbrdf's float64 reference, in the dataset's frame. Written through DatasetWriter, so the
trainer reads it exactly as it reads a polsynth dataset.
"""

from __future__ import annotations

import numpy as np

from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.dataset import DatasetWriter
from polgs.pbrdf import render_stokes_reference

RADIUS = 0.6


def sky(d: np.ndarray) -> np.ndarray:
    """A smooth environment: brighter towards +z, tinted by azimuth [..., 3]."""
    z = d[..., 2:3]
    return 0.15 + 0.35 * np.clip(z, 0, 1) + 0.1 * np.concatenate([d[..., :1], d[..., 1:2], -d[..., :1]], -1) ** 2


def ray_sphere(cam: Camera, radius: float):
    """Exact hits of the pixel-centre rays with a sphere at the origin: (hit [H, W], points [H, W, 3],
    unit normals [H, W, 3] (0 off the sphere), camera z [H, W] (0 off the sphere), ray directions)."""
    o, d = cam.pixel_rays()
    b = d @ o
    disc = b**2 - (o @ o - radius**2)
    hit = disc > 0
    t = np.where(hit, -b - np.sqrt(np.maximum(disc, 0)), 0.0)
    p = o + t[..., None] * d
    n = np.where(hit[..., None], p / radius, 0.0)
    z = (p @ cam.w2c[:3, :3].T + cam.w2c[:3, 3])[..., 2]
    return hit, p, n, np.where(hit, z, 0.0), d


def sky_latlong(height=32):
    """The analytic sky as a polgs lat-long map [H, 2H, 3] (polgs.latlong's layout)."""
    from polgs.latlong import latlong_directions

    return sky(latlong_directions(height=height, width=2 * height)).astype(np.float32)


def make_sphere_dataset(root, n_views=8, size=48, spec_weight=0.6, varying_albedo=False, seed=0, sizes=None,
                        envmap=False, stokes_scale=1.0, fov=40.0):
    """sizes: per-view image sizes (views of several sizes), else every view size x size; envmap: write the
    analytic sky as the GT environment; stokes_scale multiplies every Stokes image (data far off s0 ~ 1);
    fov: the horizontal field of view in degrees (wider: a smaller sphere in the image)."""
    w = DatasetWriter(root)
    names = []
    for i in range(n_views):
        size = sizes[i] if sizes else size
        a = 2 * np.pi * i / n_views
        el = 0.35 * np.sin(2.0 * a + seed)
        eye = 2.6 * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
        cam = Camera(intrinsics_from_fov(size, size, fov), look_at(eye, [0, 0, 0]), size, size)
        hit, p, n, z, d = ray_sphere(cam, RADIUS)
        albedo = np.full(p.shape, 0.4)
        if varying_albedo:
            albedo = 0.25 + 0.5 * (np.sin(6 * p[..., :1] + np.array([0, 1, 2])) * 0.5 + 0.5)
        refl = d - 2 * np.sum(d * n, -1, keepdims=True) * n
        spec = spec_weight * sky(refl)
        s0, s1, s2 = render_stokes_reference(n, d, cam.up_world, albedo, spec)
        bg = sky(d)
        s = np.zeros((4, size, size, 3), np.float32)
        for k, v in enumerate((s0, s1, s2)):
            s[k] = np.where(hit[..., None], v, bg if k == 0 else 0.0) * stokes_scale
        name = f"{i:03d}"
        w.write_view(name, cam, s, hit, n.astype(np.float32), z.astype(np.float32))
        names.append(name)
    import trimesh

    trimesh.creation.icosphere(subdivisions=5, radius=RADIUS).export(w.root / "mesh.ply")
    meta = {"material": {"ior": 1.5, "bsdf": "analytic"}, "mesh": "mesh.ply", "bbox": [[-RADIUS] * 3, [RADIUS] * 3]}
    if envmap:  # the sky the specular lobe reflects, as a GT environment
        from polgs.interop.outputs import write_envmap_exr

        write_envmap_exr(w.root / "envmap.exr", sky_latlong(64))
        meta["envmap"] = "envmap.exr"
    return w.finalize(names, meta)
