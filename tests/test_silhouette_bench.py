"""bench/silhouette.py: opaque surfels placed on a sphere's surface render a silhouette larger than the
sphere's (the 0.3 px² dilation stacked over the many near-edge-on surfels a limb ray grazes), so a model
fitted to the masks sits inside the surface; with a small dilation the bias mostly goes
(docs/roundtrip.md, "Depth bias: the cause")."""

from __future__ import annotations

import numpy as np
import pytest

from analytic_scene import RADIUS, ray_sphere
from bench_scripts import load
from polgs import backend
from polgs.camera import Camera, intrinsics_from_fov, look_at


@pytest.fixture(scope="module")
def sphere():
    import trimesh

    backend.set_backend("llvm")
    cams = [Camera(intrinsics_from_fov(64, 64, 40), look_at(np.array(e), [0, 0, 0]), 64, 64)
            for e in ([0.0, -2.5, 0.6], [2.2, 1.0, 0.9], [-1.5, 1.8, -1.0])]
    masks = [ray_sphere(c, RADIUS)[0] for c in cams]
    return cams, masks, trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)


def test_the_dilation_moves_the_mask_optimal_surface_inward(sphere):
    sil = load("silhouette")
    cams, masks, mesh = sphere
    fp = sil.footprint(cams)
    pts, nrm, spacing = sil.surfels_on_mesh(mesh, 6000)
    wide = sil.measure(cams, masks, pts, nrm, spacing, 0.3, fp)
    narrow = sil.measure(cams, masks, pts, nrm, spacing, 0.01, fp)
    assert wide["ring_out"] > 0.8  # the pixels just outside the sphere render nearly opaque
    assert wide["best_offset_fp"] < -0.8  # the masks prefer the surfels ~1 footprint inside
    assert narrow["ring_out"] < 0.45 and narrow["ring_in"] > 0.9
    assert abs(narrow["best_offset_fp"]) < 0.5
    assert wide["error_px_at_0"] > 2 * narrow["error_px_at_0"]


def test_best_offset_is_the_parabola_vertex():
    sil = load("silhouette")
    x = np.arange(-1.0, 1.01, 0.25)
    assert sil.best_offset(x, (x - 0.3) ** 2) == pytest.approx(0.3)
    assert sil.best_offset(x, np.abs(x + 5)) == -1.0  # the minimum at the grid's edge stays there
