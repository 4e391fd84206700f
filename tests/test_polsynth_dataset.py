"""A small polsynth dataset, checked for geometric and radiometric consistency.

Cameras reproject the GT depth onto the GT mesh; background pixels show the GT envmap; the split
parts add up; every promised file exists.
"""

import numpy as np
import pytest
import trimesh

from polgs.exr import read_exr
from polgs.latlong import latlong_lookup

from polsynth_helpers import back_project as _back_project, point_mesh_distance


def test_depth_reprojects_onto_mesh(knot_dataset):
    ds = knot_dataset
    mesh = trimesh.load(ds.mesh_path, process=False)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    size = np.linalg.norm(V.max(0) - V.min(0))
    for i in range(len(ds)):
        cam, mask, depth = ds.views[i].camera, ds.mask(i), ds.depth(i)
        assert 50 < mask.sum() < mask.size
        assert (depth[mask] > 0).all() and (depth[~mask] == 0).all()
        pts = _back_project(cam, depth, mask)
        dist = point_mesh_distance(pts, V, F)
        assert np.max(dist) < 1e-4 * size, np.max(dist)
        # the cameras also see the mesh where the masks say: project the points back to their pixels
        uv, z = cam.project(pts)
        v, u = np.nonzero(mask)
        np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-3)


def test_depth_reprojection_detects_a_shifted_camera(knot_dataset):
    """The check above has teeth: a half-pixel principal-point error moves points off the mesh."""
    from polgs.camera import Camera

    ds = knot_dataset
    mesh = trimesh.load(ds.mesh_path, process=False)
    cam = ds.views[0].camera
    K = cam.K.copy()
    K[0, 2] += 0.5
    bad = Camera(K, cam.w2c, cam.width, cam.height)
    pts = _back_project(bad, ds.depth(0), ds.mask(0))
    size = np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0))
    assert np.max(point_mesh_distance(pts, np.asarray(mesh.vertices), np.asarray(mesh.faces))) > 1e-3 * size


def test_normals_are_unit_and_face_the_camera(knot_dataset):
    ds = knot_dataset
    for i in range(len(ds)):
        n, mask = ds.normal(i), ds.mask(i)
        np.testing.assert_allclose(np.linalg.norm(n[mask], axis=-1), 1, atol=1e-4)
        _, d = ds.views[i].camera.pixel_rays()
        assert np.mean(np.sum(n * -d, -1)[mask] > 0) > 0.97


def test_background_shows_the_gt_envmap(knot_dataset):
    """Where no object is hit, s0 is the environment: the dataset's envmap.exr looked up in the pixel's
    ray direction (its documented direction mapping) must reproduce it."""
    ds = knot_dataset
    ch = read_exr(ds.envmap_path)
    env = np.stack([ch["R"], ch["G"], ch["B"]], -1)
    assert env.shape[1] == 2 * env.shape[0]
    errs = []
    for i in range(len(ds)):
        cam, mask = ds.views[i].camera, ds.mask(i)
        _, d = cam.pixel_rays()
        ref = latlong_lookup(env, d)
        bg = ~mask
        bg[1:] &= ~mask[:-1]; bg[:-1] &= ~mask[1:]; bg[:, 1:] &= ~mask[:, :-1]; bg[:, :-1] &= ~mask[:, 1:]  # noqa
        s0 = ds.stokes(i)[0]
        errs.append(np.abs(s0[bg] - ref[bg]) / np.maximum(ref[bg], 1e-3))
        # the environment is unpolarized
        assert np.abs(ds.stokes(i)[1:3][:, bg]).max() < 1e-4 * s0[bg].max() + 1e-6
    e = np.concatenate(errs)
    assert np.median(e) < 0.03, np.median(e)


def test_split_parts_add_up_and_files_exist(knot_dataset):
    ds = knot_dataset
    meta = ds.meta
    assert meta["generator"]["name"] == "polsynth" and meta["generator"]["mitsuba"]
    assert meta["material"]["ior"] == pytest.approx(1.5)
    assert (ds.root / "cameras.npz").is_file() and ds.mesh_path.is_file() and ds.envmap_path.is_file()
    for i in range(len(ds)):
        files = ds.views[i].files
        for k in ("stokes", "mask", "normal", "depth", "diffuse", "specular", "preview_s0", "preview_aop",
                  "preview_dop"):
            assert (ds.root / files[k]).is_file(), k
        total = ds.stokes(i)
        parts = [ds.image(i, k) for k in ("diffuse", "specular")]  # channels sorted by name
        names = sorted(f"S{k}.{c}" for k in range(4) for c in "RGB")
        order = [names.index(f"S{k}.{c}") for k in range(4) for c in "RGB"]
        dsum = sum(p[..., order] for p in parts).reshape(*total.shape[1:3], 4, 3).transpose(2, 0, 1, 3)
        m = ds.mask(i)
        bg = ~m
        bg[1:] &= ~m[:-1]; bg[:-1] &= ~m[1:]; bg[:, 1:] &= ~m[:, :-1]; bg[:, :-1] &= ~m[:, 1:]  # noqa
        assert np.abs(dsum[:, bg]).max() == 0  # the background belongs to neither part
        spec, diff = parts[1][..., order][m].mean(0), parts[0][..., order][m].mean(0)
        assert spec[0] > 0 and diff[0] > 0


def test_split_is_exact_for_single_bounce(tmp_path):
    """Convex sphere, constant environment: every path has one bounce, so diffuse + specular = total
    (up to noise) away from the silhouette."""
    from polgs.dataset import load_dataset

    from polsynth_helpers import run_cli, sphere_scene

    xml = sphere_scene(tmp_path / "s.xml", '<bsdf type="pplastic"><rgb name="diffuse_reflectance" value="0.3"/>'
                       '<float name="alpha" value="0.1"/></bsdf>')
    assert run_cli("render", xml, "-o", tmp_path / "ds", "--views", 1, "--width", 32, "--height", 32,
                   "--spp", 256, "--split") == 0
    ds = load_dataset(tmp_path / "ds")
    names = sorted(f"S{k}.{c}" for k in range(4) for c in "RGB")
    order = [names.index(f"S{k}.{c}") for k in range(4) for c in "RGB"]
    parts = [ds.image(0, k)[..., order].reshape(32, 32, 4, 3) for k in ("diffuse", "specular")]
    total = ds.stokes(0).transpose(1, 2, 0, 3)
    m = ds.mask(0)
    for _ in range(2):
        m[1:] &= m[:-1]; m[:-1] &= m[1:]; m[:, 1:] &= m[:, :-1]; m[:, :-1] &= m[:, 1:]  # noqa: E702
    s_sum, s_tot = (parts[0] + parts[1])[m][:, 0].mean(), total[m][:, 0].mean()
    assert abs(s_sum / s_tot - 1) < 0.01, (s_sum, s_tot)
    assert parts[1][m][:, 0].mean() > 0.05 * s_tot  # both parts are substantial
