"""Metrics and meshing against closed forms: a sphere seen by analytic depth maps."""

import numpy as np
import pytest
import trimesh

from analytic_scene import ray_sphere
from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.mesh import backproject, mesh_from_depth
from polgs.metrics import (
    angular_error_deg,
    chamfer,
    normal_mae_deg,
    polarization_errors,
    psnr,
    sample_surface,
    visible_mask,
)

R = 0.8


def sphere_views(n=8, W=64, H=48):
    """Analytic depth, mask and normals of a sphere of radius R at the origin."""
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = [3 * np.cos(a), 3 * np.sin(a), 1.2 * np.sin(3 * a)]
        cam = Camera(intrinsics_from_fov(W, H, 45), look_at(eye, [0, 0, 0]), W, H)
        hit, _, nrm, z, _ = ray_sphere(cam, R)
        out.append((cam, z, hit, nrm))
    return out


def test_backprojection_lies_on_sphere():
    cam, depth, mask, _ = sphere_views(1)[0]
    pts = backproject(depth, mask, cam)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), R, atol=1e-9)


def test_chamfer_of_offset_sphere_is_the_offset():
    ico = trimesh.creation.icosphere(subdivisions=5, radius=R)
    a = sample_surface(ico.vertices, ico.faces, 20000, seed=0)
    big = sample_surface(ico.vertices * 1.05, ico.faces, 20000, seed=1)
    cd, acc, comp = chamfer(big, a)
    assert cd == pytest.approx(0.05 * R, rel=0.1)
    cd0, _, _ = chamfer(sample_surface(ico.vertices, ico.faces, 20000, seed=2), a)
    assert cd0 < 0.02 * R


def test_visibility_drops_hidden_side():
    cam, depth, mask, _ = sphere_views(1)[0]
    pts = np.array([cam.center / np.linalg.norm(cam.center) * R, -cam.center / np.linalg.norm(cam.center) * R])
    vis = visible_mask(pts, [cam], [depth], [mask])
    assert vis.tolist() == [True, False]


@pytest.mark.parametrize("method", ["tsdf", "poisson"])
def test_mesh_from_depth_recovers_sphere(method):
    views = sphere_views(10)
    cams, depths, masks, normals = map(list, zip(*views))
    v, f = mesh_from_depth(depths, masks, cams, normals=normals, method=method, resolution=128)
    pts = sample_surface(v, f, 20000)
    r = np.linalg.norm(pts, axis=1)
    assert np.abs(r - R).mean() < 0.01 * R, f"{method}: mean |r-R| = {np.abs(r-R).mean():.4f}"


def test_angular_error_and_mae():
    a = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 0]])
    b = np.array([[1.0, 0, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(angular_error_deg(a, b), [0, 90, 90], atol=1e-6)
    assert normal_mae_deg([a[None]], [b[None]], [np.array([[True, True, False]])]) == pytest.approx(45)


def test_psnr_and_polarization_errors():
    g = np.ones((4, 5, 3))
    assert psnr(g + 0.1, g) == pytest.approx(20.0)
    th = np.radians(30)
    gt = np.zeros((3, 4, 5, 1))
    gt[0], gt[1], gt[2] = 1.0, 0.3 * np.cos(2 * th), 0.3 * np.sin(2 * th)
    pr = gt.copy()
    th2 = np.radians(40)
    pr[1], pr[2] = 0.2 * np.cos(2 * th2), 0.2 * np.sin(2 * th2)
    aop_err, dop_err, n = polarization_errors(pr, gt, np.ones((4, 5), bool))
    assert aop_err == pytest.approx(10.0) and dop_err == pytest.approx(0.1) and n == 20


def test_flip_fraction_pooling_and_specular_share():
    """A view with half its polarized pixels 90° off has aop_flip_frac 0.5; a view without polarized pixels
    adds nothing and gives no NaN; the specular share is Σ specular / Σ s0 over the masks."""
    from polgs.metrics import pooled_polarization, polarization_stats, specular_share

    gt = np.zeros((3, 4, 6, 1))
    gt[0], gt[1] = 1.0, 0.3  # AoP 0, DoP 0.3
    pr = gt.copy()
    pr[1, :, :3] = -0.3  # AoP 90°: the flipped branch
    mask = np.ones((4, 6), bool)
    st = polarization_stats(pr, gt, mask)
    assert st["aop_n"] == 24 and st["flip_n"] == 12
    unpol = np.zeros_like(gt)
    unpol[0] = 1.0
    st0 = polarization_stats(unpol, unpol, mask)
    assert st0["aop_n"] == 0
    pooled = pooled_polarization([st, st0])
    assert pooled["aop_flip_frac"] == pytest.approx(0.5) and pooled["aop_err_deg"] == pytest.approx(45.0)
    assert pooled_polarization([st0])["aop_err_deg"] is None  # strict JSON: no NaN
    a, _, n = polarization_errors(unpol, unpol, mask)
    assert n == 0 and np.isnan(a)
    d = np.full((4, 6, 3), 0.3)
    s = np.full((4, 6, 3), 0.1)
    assert specular_share(d, s, mask) == pytest.approx(0.25)
    assert specular_share([d, d], [s, 3 * s], [mask, mask]) == pytest.approx(0.4 / (0.6 + 0.4))
    assert specular_share(d, s, np.zeros((4, 6), bool)) is None


def test_silhouette_metrics_count_halo_and_filled_holes():
    """A 10x10 mask with a hole; the prediction covers the mask, a 1-px ring around it (halo) and the hole's
    centre pixel, 3 px from the mask (a filled hole)."""
    from polgs.metrics import pooled_silhouette, silhouette_stats

    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    mask[8:13, 8:13] = False  # a 5x5 hole: its centre (10, 10) is 3 px from the mask
    alpha = np.zeros((20, 20))
    alpha[4:16, 4:16] = 1.0  # mask + ring
    alpha[8:13, 8:13] = 0.0
    alpha[10, 10] = 0.9  # one filled-hole pixel
    alpha[9, 9] = 0.4  # below 0.5: not covered
    st = silhouette_stats(alpha, mask)
    ring = 12 * 12 - 10 * 10
    assert st["mask_n"] == 100 - 25 and st["halo_n"] == ring and st["fill_n"] == 1
    assert st["inter"] == 75 and st["union"] == 75 + ring + 1
    p = pooled_silhouette([st, silhouette_stats(mask.astype(float), mask)])
    assert p["silhouette_iou"] == pytest.approx(150 / (150 + ring + 1))
    assert p["hole_fill_frac"] == pytest.approx(1 / 150) and p["halo_frac"] == pytest.approx(ring / 150)
    assert pooled_silhouette([silhouette_stats(alpha, np.zeros((20, 20), bool))])["hole_fill_frac"] is None


def test_mesh_normals_and_colours_for_viewers(tmp_path):
    """mesh.ply's vertex normals and colours (polgs.outputs.write_outputs): an inside-out sphere is turned
    outward; normals are unit, radial, and agree with every adjacent face's normal; colours are the fitted
    diffuse of the nearest surfels (red above the equator, blue below), in [0, 1], and survive write_mesh."""
    from polgs.interop.outputs import write_mesh
    from polgs.mesh import orient_outward, surfel_colors, vertex_normals

    ico = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
    v, f = ico.vertices + [0.1, -0.2, 0.3], ico.faces[:, ::-1]  # wound inward
    f = orient_outward(v, f)
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    radial = (v - [0.1, -0.2, 0.3]) / 0.7
    assert (np.sum(n * radial, 1) > 0.99).all()
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    assert all((np.sum(n[f[:, k]] * fn, 1) > 0.95).all() for k in range(3))
    assert (orient_outward(v, f) == f).all()  # already outward: unchanged

    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    xyz = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.7 + [0.1, -0.2, 0.3]
    diffuse = np.where((xyz[:, 2] > 0.3)[:, None], [0.8, 0.1, 0.05], [0.05, 0.2, 0.9])
    c = surfel_colors(v, xyz, diffuse, rng.uniform(0.2, 1.0, len(xyz)))
    assert c.min() >= 0 and c.max() <= 1
    up, down = radial[:, 2] > 0.2, radial[:, 2] < -0.2
    np.testing.assert_allclose(c[up], np.broadcast_to([0.8, 0.1, 0.05], c[up].shape), atol=1e-12)
    np.testing.assert_allclose(c[down], np.broadcast_to([0.05, 0.2, 0.9], c[down].shape), atol=1e-12)

    write_mesh(tmp_path / "m.ply", v, f, normals=n, colors=c)
    back = trimesh.load(tmp_path / "m.ply", process=False)
    np.testing.assert_allclose(back.vertex_normals, n, atol=1e-6)
    np.testing.assert_array_equal(back.visual.vertex_colors[:, :3], np.round(c * 255).astype(np.uint8))


def test_normal_error_by_distance_to_the_silhouette():
    """normal_mae_by_edge_distance on a disc mask whose prediction is 30° off on one ring of pixels only:
    the band of that ring gets 30°, the others 0, the shares are the rings' pixel counts (from a brute-force
    distance to the nearest background pixel centre, not the distance transform), and the bands pool to
    the plain MAE."""
    from polgs.metrics import normal_mae_by_edge_distance, normal_mae_deg

    H = W = 40
    yy, xx = np.mgrid[:H, :W]
    mask = (yy - 19.5) ** 2 + (xx - 20.2) ** 2 < 14.3 ** 2
    bg = np.argwhere(~mask)
    d = np.zeros((H, W))
    for y, x in np.argwhere(mask):
        d[y, x] = np.sqrt(((bg - (y, x)) ** 2).sum(1)).min()
    gt = np.zeros((H, W, 3))
    gt[..., 2] = 1.0
    t = np.radians(30.0)
    for ring, (lo, hi) in {"1.5-3": (1.5, 3.0), "<=1.5": (0.0, 1.5), ">6": (6.0, np.inf)}.items():
        pred = gt.copy()
        sel = mask & (d > lo) & (d <= hi)
        pred[sel] = (np.sin(t), 0.0, np.cos(t))
        out = normal_mae_by_edge_distance([pred], [gt], [mask])
        bands = out["normal_mae_deg_by_edge_px"]
        assert list(bands) == ["<=1.5", "1.5-3", "3-6", ">6"]
        for name, b in bands.items():
            assert b["mae_deg"] == pytest.approx(30.0 if name == ring else 0.0, abs=1e-6), (ring, name)
        assert bands[ring]["share"] == pytest.approx(sel.sum() / mask.sum())
        assert sum(b["share"] for b in bands.values()) == pytest.approx(1.0)
        pooled = sum(b["mae_deg"] * b["share"] for b in bands.values())
        assert pooled == pytest.approx(normal_mae_deg([pred], [gt], [mask]))
        assert out["normal_mae_deg_edge"] == bands["<=1.5"]["mae_deg"]
    assert bands["<=1.5"]["share"] > 0.1  # the edge ring of a 14-px disc is no rounding artefact
