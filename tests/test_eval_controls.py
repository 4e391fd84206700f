"""`polgs eval` controls: a perfect prediction scores zero error; a flipped polarization is caught.

The GT itself is written as a run's renders and mesh (perfect prediction): normal MAE, Chamfer, AoP error
and aop_flip_frac must be ~0. With s2 negated in the prediction (the AoP mirrored, a negative control)
the AoP metrics must show it.
"""

import json
import shutil

import numpy as np
import pytest

from analytic_scene import make_sphere_dataset
from polgs.dataset import load_dataset
from polgs.evaluate import evaluate
from polgs.exr import write_exr


def _write_run(ds, run, flip_s2=False, spec_share=0.25, depth_shift_px=0.0, first_opacity=None):
    (run / "renders").mkdir(parents=True)
    for i, v in enumerate(ds.views):
        m = ds.mask(i)
        s = ds.stokes(i)[:3] * m[None, ..., None]
        if flip_s2:
            s[2] = -s[2]
        n = ds.normal(i)
        ch = {f"S{k}.{c}": s[k][..., j] for k in range(3) for j, c in enumerate("RGB")}
        ch.update({f"D.{c}": (1 - spec_share) * s[0][..., j] for j, c in enumerate("RGB")})
        ch.update({f"L.{c}": spec_share * s[0][..., j] for j, c in enumerate("RGB")})
        ch.update({f"N.{c}": n[..., j] for j, c in enumerate("XYZ")})
        z = ds.depth(i)
        z = np.where(z > 0, z * (1 + depth_shift_px / v.camera.focal_px), 0)
        ch.update({"Z": z, "A": m.astype(np.float32)})
        if first_opacity is not None:
            ch.update({"ZM": z, "ZF": z, "Z1": z, "O1": np.where(m, first_opacity, 0.0).astype(np.float32)})
        write_exr(run / "renders" / f"{v.name}.exr", ch)
    shutil.copy(ds.mesh_path, run / "mesh.ply")


@pytest.fixture(scope="module")
def sphere_gt(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalctl") / "ds"
    make_sphere_dataset(root, n_views=3, size=40)
    return load_dataset(root)


def test_perfect_prediction_scores_zero(sphere_gt, tmp_path):
    _write_run(sphere_gt, tmp_path / "run")
    m = evaluate(tmp_path / "run", sphere_gt, n_points=20000)
    assert m["normal_mae_deg"] < 0.05
    assert m["aop_err_deg"] < 1e-3 and m["aop_flip_frac"] == 0.0 and m["aop_pixels"] > 500
    assert m["dop_err"] < 1e-6
    # two independent samplings of the same mesh: every seen GT point has a predicted one nearby (the
    # accuracy half also counts the predicted points on the sphere's unseen underside)
    assert m["chamfer_completeness"] / m["gt_bbox_diagonal"] < 5e-3 and m["chamfer_rel"] < 0.01
    assert m["specular_share"] == pytest.approx(0.25, abs=1e-6)
    assert m["silhouette_iou"] == 1.0 and m["hole_fill_frac"] == 0.0 and m["halo_frac"] == 0.0
    assert abs(m["depth_bias_px_median"]) < 1e-3 and abs(m["depth_bias_px_mean"]) < 1e-3
    assert m["median_depth_bias_px_median"] is None and m["first_hit_opacity_median"] is None  # not written
    assert m["front_depth_bias_px_median"] is None
    json.loads((tmp_path / "run" / "metrics.json").read_text())


def test_negated_s2_is_caught(sphere_gt, tmp_path):
    """s2 → −s2 mirrors the AoP (a → −a): the AoP error jumps while normals and Chamfer stay perfect."""
    _write_run(sphere_gt, tmp_path / "run", flip_s2=True)
    m = evaluate(tmp_path / "run", sphere_gt, n_points=20000)
    assert m["normal_mae_deg"] < 0.05
    assert m["aop_err_deg"] > 20.0 and m["aop_flip_frac"] > 0.1


def test_depth_bias_reads_in_pixel_footprints(sphere_gt, tmp_path):
    """Every covered pixel's depth pushed back by 2 footprints (z_gt / f): the pooled bias says +2 (mean,
    median, both percentiles) for the mean and the median depth; the first-hit opacity is read back."""
    _write_run(sphere_gt, tmp_path / "run", depth_shift_px=2.0, first_opacity=0.3)
    m = evaluate(tmp_path / "run", sphere_gt, n_points=2000)
    for k in ("mean", "median", "p10", "p90"):
        assert m[f"depth_bias_px_{k}"] == pytest.approx(2.0, abs=1e-3)
        assert m[f"median_depth_bias_px_{k}"] == pytest.approx(2.0, abs=1e-3)
        assert m[f"front_depth_bias_px_{k}"] == pytest.approx(2.0, abs=1e-3)
        assert m[f"first_hit_depth_bias_px_{k}"] == pytest.approx(2.0, abs=1e-3)
    assert m["first_hit_opacity_median"] == pytest.approx(0.3, abs=1e-6)
    assert m["first_hit_translucent_frac"] == 1.0


@pytest.fixture(scope="module")
def sky_gt(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalenv") / "ds"
    make_sphere_dataset(root, n_views=3, size=32, envmap=True)
    return load_dataset(root)


def test_environment_score_is_exposure_invariant(sky_gt, tmp_path):
    """The learned map = 3x the GT sky at a quarter of its resolution: scale 1/3, near-zero error; the same
    map turned by 90° about z is caught (the sky is tinted by azimuth)."""
    from polgs.interop.outputs import write_envmap_exr

    from analytic_scene import sky_latlong

    _write_run(sky_gt, tmp_path / "run")
    write_envmap_exr(tmp_path / "run" / "envmap.exr", 3.0 * sky_latlong(16))
    m = evaluate(tmp_path / "run", sky_gt, n_points=2000)
    assert m["env_scale"] == pytest.approx(1 / 3, rel=0.01)
    assert m["env_rel_err"] < 0.02 and m["env_log_err"] < 0.02 and m["env_dirs"] > 500
    turned = np.roll(3.0 * sky_latlong(16), 8, axis=1)  # 8 of 32 columns: 90° of azimuth
    write_envmap_exr(tmp_path / "run" / "envmap.exr", turned)
    m2 = evaluate(tmp_path / "run", sky_gt, n_points=2000)
    assert m2["env_rel_err"] > 5 * m["env_rel_err"] + 0.02


def test_reflected_directions_mirror_the_view_rays():
    """A camera looking down -z at a plane facing it: the centre pixel's ray comes straight back; an
    off-centre ray keeps its x/y and flips z (mirror law), and max_dirs strides the set down."""
    from polgs.camera import Camera, look_at
    from polgs.metrics import reflected_directions

    cam = Camera(np.array([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]]), look_at([0, 0, 3.0], [0, 0, 0], (0, 1, 0)),
                 16, 16)
    n = np.zeros((16, 16, 3))
    n[..., 2] = 1.0
    mask = np.ones((16, 16), bool)
    r = reflected_directions([n], [mask], [cam])
    _, d = cam.pixel_rays()
    np.testing.assert_allclose(r, (d * np.array([1, 1, -1])).reshape(-1, 3), atol=1e-12)
    assert len(reflected_directions([n], [mask], [cam], max_dirs=100)) <= 100
