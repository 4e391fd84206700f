"""The built-in scenes (scenes/*.xml): their procedural meshes are closed with outward normals, and the
bowl and mixed scenes render into datasets whose mask, depth and normals agree with their GT mesh;
the bowl's inside is seen, the mixed scene's GT mesh and metadata hold both its shapes and materials."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from polsynth import assets

from polsynth_helpers import back_project, point_mesh_distance, run_cli

ROOT = Path(__file__).resolve().parents[1]
MESHES = {"blob.ply": assets.blob_mesh, "knot.ply": assets.knot_mesh, "vase.ply": assets.vase_mesh,
          "bowl.ply": assets.bowl_mesh, "mixed_body.ply": assets.mixed_body_mesh,
          "mixed_ring.ply": assets.mixed_ring_mesh}
# scene -> the meshes its XML references
SCENE_MESHES = {"blob": ["blob.ply"], "knot": ["knot.ply"], "vase": ["vase.ply"], "bowl": ["bowl.ply"],
                "mixed": ["mixed_body.ply", "mixed_ring.ply"]}


def test_every_builtin_scene_is_listed_and_its_meshes_have_recipes():
    assert sorted(p.stem for p in (ROOT / "scenes").glob("*.xml")) == sorted(SCENE_MESHES)
    for scene, meshes in SCENE_MESHES.items():
        text = (ROOT / "scenes" / f"{scene}.xml").read_text()
        assert sorted(m for m in MESHES if f'"meshes/{m}"' in text) == sorted(meshes), scene
    assert set(MESHES) <= set(assets.RECIPES)


@pytest.mark.parametrize("name", sorted(MESHES))
def test_builtin_mesh_is_closed_with_outward_normals(name):
    out = MESHES[name]()
    V, F, N = out[0], out[1], out[2]
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1, atol=1e-6)
    merged = trimesh.Trimesh(V, F, process=True)  # merges the vase's duplicated seam/pole vertices
    assert merged.is_watertight and merged.is_winding_consistent
    assert merged.volume > 0  # the winding faces out
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    cos = np.sum(fn[:, None] * N[F], -1)  # the given normals agree with the faces they bound
    assert cos.min() > 0.9, cos.min()


def test_revolve_rejects_a_profile_off_the_axis():
    with pytest.raises(ValueError, match="axis"):
        assets.revolve(np.array([0.1, 0.5, 0.0]), np.array([0.0, 0.5, 1.0]))


def test_bowl_wall_has_outward_normals_on_both_sides():
    """Inside the bowl, normals point into the cavity (towards the axis / up); outside, away from it."""
    radius, depth, wall = 0.6, 0.42, 0.05
    V, F, N = assets.bowl_mesh(radius=radius, depth=depth, wall=wall)
    rho = np.linalg.norm(V[:, :2], axis=1)
    radial = np.sum(V[:, :2] * N[:, :2], 1) / np.maximum(rho, 1e-9)
    z = V[:, 2] - (V[:, 2].max() - wall / 2)  # height above the rim's centre line
    below = z < -0.02  # away from the lip
    outside = below & (np.abs((rho / radius) ** 2 + (z / depth) ** 2 - 1) < 1e-3)
    inside = below & (np.abs((rho / (radius - wall)) ** 2 + (z / (depth - wall)) ** 2 - 1) < 1e-3)
    assert not (outside & inside).any() and (outside | inside | ~below).all()
    assert (radial[rho > 0.1] != 0).all()
    assert outside.sum() > 1000 and inside.sum() > 1000
    assert (N[outside, 2] < 0).all() and (radial[outside & (rho > 0.01)] > 0).all()
    assert (N[inside, 2] > 0).all() and (radial[inside & (rho > 0.01)] < 0).all()


def _render(name, tmp_path_factory, size=40):
    """A built-in scene copied to a temp folder (assets generated there), 3 orbit views of size^2 at 4 spp
    with --split, on the default elevation band."""
    from polgs.dataset import load_dataset

    tmp = tmp_path_factory.mktemp(name)
    shutil.copy(ROOT / "scenes" / f"{name}.xml", tmp / f"{name}.xml")
    assert run_cli("render", tmp / f"{name}.xml", "-o", tmp / "ds", "--views", 3, "--width", size,
                   "--height", size, "--spp", 4, "--split") == 0
    return name, tmp, load_dataset(tmp / "ds")


@pytest.fixture(scope="module")
def bowl_dataset(tmp_path_factory):
    return _render("bowl", tmp_path_factory)


@pytest.fixture(scope="module")
def mixed_dataset(tmp_path_factory):
    return _render("mixed", tmp_path_factory, size=48)  # the ring is ~3 pixels thick


@pytest.fixture(params=["bowl", "mixed"])
def scene_dataset(request):
    return request.getfixturevalue(f"{request.param}_dataset")


def _gt(ds):
    mesh = trimesh.load(ds.mesh_path, process=False)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_gt_mesh_holds_every_shape(scene_dataset):
    name, tmp, ds = scene_dataset
    V, F = _gt(ds)
    parts = [trimesh.load(tmp / "meshes" / m, process=False) for m in SCENE_MESHES[name]]
    assert len(V) == sum(len(p.vertices) for p in parts) and len(F) == sum(len(p.faces) for p in parts)
    # every part is in it, in place: each part's vertices are vertices of the GT mesh
    from scipy.spatial import cKDTree

    tree = cKDTree(V)
    for p in parts:
        assert tree.query(np.asarray(p.vertices))[0].max() < 1e-6


def test_mask_depth_normals_agree_with_gt_mesh(scene_dataset):
    name, _, ds = scene_dataset
    V, F = _gt(ds)
    vn = trimesh.Trimesh(V, F, process=False).vertex_normals
    from scipy.spatial import cKDTree

    tree = cKDTree(V)
    size = np.linalg.norm(V.max(0) - V.min(0))
    for i in range(len(ds)):
        cam, mask, depth, n = ds.views[i].camera, ds.mask(i), ds.depth(i), ds.normal(i)
        assert 50 < mask.sum() < mask.size
        assert (depth[mask] > 0).all() and (depth[~mask] == 0).all()
        pts = back_project(cam, depth, mask)
        assert np.max(point_mesh_distance(pts, V, F)) < 1e-4 * size
        uv, _ = cam.project(pts)
        v, u = np.nonzero(mask)
        np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-3)
        np.testing.assert_allclose(np.linalg.norm(n[mask], axis=-1), 1, atol=1e-4)
        _, d = cam.pixel_rays()
        assert np.mean(np.sum(n * -d, -1)[mask] > 0) > 0.97
        # the rendered normal is the GT mesh's at the hit point (nearest vertex: the wall is 0.05 thick)
        cos = np.sum(n[mask] * vn[tree.query(pts)[1]], -1)
        assert np.median(cos) > 0.99 and np.mean(cos > 0.9) > 0.95, (np.median(cos), np.mean(cos > 0.9))


def test_no_warnings_and_split_parts(scene_dataset):
    _, _, ds = scene_dataset
    assert ds.meta["warnings"] == []
    assert ds.meta["material"]["ior"] == pytest.approx(1.5)
    for i in range(len(ds)):
        m = ds.mask(i)
        for part in ("diffuse", "specular"):
            s = ds.split_stokes(i, part)
            assert np.isfinite(s).all() and s[0][m].mean() > 0, part


def _inner_wall_pixels(ds, i):
    """Mask pixels whose GT point lies on the bowl's inner surface: below the lip, with the GT normal
    pointing towards the axis or up (into the cavity)."""
    V, F = _gt(ds)
    vn = trimesh.Trimesh(V, F, process=False).vertex_normals
    from scipy.spatial import cKDTree

    cam, mask = ds.views[i].camera, ds.mask(i)
    pts = back_project(cam, ds.depth(i), mask)
    nrm = vn[cKDTree(V).query(pts)[1]]
    rho = np.linalg.norm(pts[:, :2], axis=1)
    radial = np.sum(pts[:, :2] * nrm[:, :2], 1) / np.maximum(rho, 1e-9)
    below_lip = pts[:, 2] < V[:, 2].max() - 0.05
    inner = below_lip & ((radial < -0.2) | ((nrm[:, 2] > 0.5) & (rho < 0.4)))
    _, d = cam.pixel_rays()
    return inner, np.sum(nrm * -d[mask], -1)


def test_bowl_inside_is_seen(bowl_dataset):
    _, _, ds = bowl_dataset
    shares = []
    for i in range(len(ds)):
        inner, facing = _inner_wall_pixels(ds, i)
        assert (facing[inner] > 0).all()  # seen from the front
        shares.append(inner.mean())
    # the lowest view (-10 deg) sees only the outside; higher ones look into the bowl
    assert shares[0] < 0.05 and max(shares) > 0.3, shares


def test_mixed_has_a_conductor_beside_a_dielectric(mixed_dataset):
    _, tmp, ds = mixed_dataset
    bsdfs = {b["shape"]: b for b in ds.meta["material"]["bsdfs"]}
    assert bsdfs["body"]["xml"]["type"] == "pplastic" and bsdfs["ring"]["xml"]["type"] == "roughconductor"
    assert bsdfs["ring"]["bsdf"] == "RoughConductor" and bsdfs["body"]["bsdf"] == "PolarizedPlastic"
    # both shapes are seen, and --split puts all of the conductor's light in the specular part
    ring = trimesh.load(tmp / "meshes" / "mixed_ring.ply", process=False)
    rV, rF = np.asarray(ring.vertices), np.asarray(ring.faces)
    n_ring = n_body = 0
    for i in range(len(ds)):
        cam, mask = ds.views[i].camera, ds.mask(i)
        pts = back_project(cam, ds.depth(i), mask)
        ring_px = np.zeros_like(mask)
        ring_px[mask] = point_mesh_distance(pts, rV, rF) < 1e-4
        body_px = mask & ~ring_px
        # pixels whose footprint (box filter) is on the ring: their 4 neighbours are ring pixels too
        core = ring_px.copy()
        for shift, axis in ((1, 0), (-1, 0), (1, 1), (-1, 1)):
            core &= np.roll(ring_px, shift, axis)
        n_ring, n_body = n_ring + core.sum(), n_body + body_px.sum()
        diff, spec = ds.split_stokes(i, "diffuse")[0], ds.split_stokes(i, "specular")[0]
        if core.any():
            assert np.abs(diff[core]).max() == 0 and spec[core].mean() > 0
        assert diff[body_px].mean() > 0 and diff[ring_px].mean() < 0.2 * diff[body_px].mean()
    assert n_ring > 5 and n_body > 200, (n_ring, n_body)
    assert json.loads((tmp / "ds" / "dataset.json").read_text())["material"]["ior"] == pytest.approx(1.5)


@pytest.mark.parametrize("conductor_first", [True, False])
def test_dataset_ior_is_the_dielectrics_not_a_conductors(tmp_path, conductor_first):
    """A conductor's (real part of) eta is not the dataset's ior, whichever shape Mitsuba lists first."""
    from polsynth.cli import DEFAULT_VARIANT
    from polsynth.scene import load_scene

    cond = ('<shape type="sphere" id="metal"><point name="center" x="2" y="0" z="0"/>'
            '<bsdf type="conductor"><float name="eta" value="0.2"/><float name="k" value="3"/></bsdf></shape>')
    plastic = ('<shape type="sphere" id="plastic"><bsdf type="pplastic"><float name="int_ior" value="1.4"/><float name="ext_ior" value="1"/>'
               '</bsdf></shape>')
    shapes = cond + plastic if conductor_first else plastic + cond
    (tmp_path / "s.xml").write_text(f'<scene version="3.0.0">{shapes}<emitter type="constant"/></scene>')
    loaded = load_scene(tmp_path / "s.xml", DEFAULT_VARIANT)
    assert {m["bsdf"] for m in loaded.materials} == {"SmoothConductor", "PolarizedPlastic"}
    assert loaded.ior == pytest.approx(1.4)
