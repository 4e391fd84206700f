"""Visual-hull initialization on an analytic sphere; quaternion helpers against each other."""

import numpy as np
import pytest

from polgs.init_hull import HullInit, carve, hull_points
from polgs.rotation import matrix_to_quat, quat_from_normals, quat_to_matrix
from test_metrics_mesh import R, sphere_views


def test_hull_of_sphere_contains_it_and_is_tight():
    views = sphere_views(12)
    cams, _, masks, _ = map(list, zip(*views))
    occ, pts, voxel = carve(cams, masks, grid=64)
    r = np.linalg.norm(pts[occ.reshape(-1)], axis=1)
    assert r.max() < R * 1.35  # 12 views carve a sphere to within a third of its radius
    inner = np.linalg.norm(pts, axis=1) < R - voxel
    assert occ.reshape(-1)[inner].all(), "the hull must contain the object"


def test_surface_seeds_have_outward_normals():
    views = sphere_views(12)
    cams, _, masks, _ = map(list, zip(*views))
    p, n, spacing = hull_points(cams, masks, HullInit(grid=64, n_points=3000))
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.mean(np.sum(radial * n, axis=1) > 0.7) > 0.9
    assert 0 < spacing < R


def test_empty_masks_are_a_clear_error():
    views = sphere_views(3)
    cams = [v[0] for v in views]
    with pytest.raises(ValueError, match="empty"):
        carve(cams, [np.zeros_like(v[2]) for v in views], grid=16)


def test_quaternions():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = quat_from_normals(n, rng)
    Rm = quat_to_matrix(q)
    np.testing.assert_allclose(Rm[:, :, 2], n, atol=1e-9)
    np.testing.assert_allclose(Rm @ Rm.transpose(0, 2, 1), np.broadcast_to(np.eye(3), Rm.shape), atol=1e-9)
    q2 = matrix_to_quat(Rm)
    np.testing.assert_allclose(np.abs(np.sum(q * q2, axis=1)), 1, atol=1e-9)
