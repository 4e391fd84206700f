"""The built-in scenes (scenes/*.xml): their procedural meshes are closed with outward normals, and the
bowl and mixed scenes render into datasets whose mask, depth and normals agree with their GT mesh;
the bowl's inside is seen, the mixed scene's GT mesh and metadata hold both its shapes and materials;
the gear has sharp creases, a thin axle and a blind hole, in its mesh and in what it renders."""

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
          "mixed_ring.ply": assets.mixed_ring_mesh, "gear.ply": assets.gear_mesh}
# scene -> the meshes its XML references
SCENE_MESHES = {"blob": ["blob.ply"], "knot": ["knot.ply"], "vase": ["vase.ply"], "bowl": ["bowl.ply"],
                "mixed": ["mixed_body.ply", "mixed_ring.ply"], "gear": ["gear.ply"]}


def test_every_builtin_scene_is_listed_and_its_meshes_have_recipes():
    assert sorted(p.stem for p in (ROOT / "scenes").glob("*.xml")) == sorted(SCENE_MESHES)
    for scene, meshes in SCENE_MESHES.items():
        text = (ROOT / "scenes" / f"{scene}.xml").read_text()
        assert sorted(m for m in MESHES if f'"meshes/{m}"' in text) == sorted(meshes), scene
    assert set(MESHES) <= set(assets.RECIPES)


def test_every_builtin_scene_is_in_the_readme_table_and_the_roundtrip_bench():
    from bench_scripts import load

    readme = (ROOT / "README.md").read_text()
    roundtrip = load("roundtrip")
    listed = " ".join(roundtrip.__doc__.split()).split("scenes/*.xml: ")[1].split(")")[0].split(", ")
    assert sorted(listed) == sorted(SCENE_MESHES)
    for scene in SCENE_MESHES:
        assert f"| `{scene}.xml` |" in readme, scene
        assert roundtrip.scene_xml(scene) == (scene, ROOT / "scenes" / f"{scene}.xml")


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


def _render(name, tmp_path_factory, size=40, views=3, split=True):
    """A built-in scene copied to a temp folder (assets generated there), `views` orbit views of size^2
    at 4 spp (with --split unless split=False), on the default elevation band."""
    from polgs.dataset import load_dataset

    tmp = tmp_path_factory.mktemp(name)
    shutil.copy(ROOT / "scenes" / f"{name}.xml", tmp / f"{name}.xml")
    assert run_cli("render", tmp / f"{name}.xml", "-o", tmp / "ds", "--views", views, "--width", size,
                   "--height", size, "--spp", 4, *(["--split"] if split else [])) == 0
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
    from polsynth.pipeline import DEFAULT_VARIANT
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


# The gear (scenes/gear.xml): creases, a thin protrusion, a cavity.


def _gear_file_mesh(tmp_path):
    """The gear as `polsynth render` writes it (float32 PLY), its duplicated crease vertices merged."""
    path = assets.make(tmp_path / "meshes" / "gear.ply")
    m = trimesh.load(path, process=False)
    return path, trimesh.Trimesh(m.vertices, m.faces, process=True)  # (its normals would keep them apart)


def test_gear_mesh_bytes_are_the_same_every_time(tmp_path):
    import subprocess
    import sys

    first, _ = _gear_file_mesh(tmp_path / "a")
    again = assets.make(tmp_path / "b" / "gear.ply")
    code = f"from polsynth import assets; assets.make({str(tmp_path / 'c' / 'gear.ply')!r})"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
    data = first.read_bytes()
    assert len(data) > 10_000 and again.read_bytes() == data and (tmp_path / "c" / "gear.ply").read_bytes() == data


def test_gear_is_watertight_outward_and_sized_like_the_others(tmp_path):
    _, m = _gear_file_mesh(tmp_path)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    lo, hi = m.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-6)  # centred on its bounding box
    assert 0.9 < np.max(hi - lo) < 1.3  # ~1 unit across, as the blob, knot, bowl


def test_gear_teeth_are_sharp_creases_and_its_shading_normals_keep_them(tmp_path):
    g = assets.GEAR
    _, m = _gear_file_mesh(tmp_path)
    V = np.asarray(m.vertices)
    angle = np.degrees(m.face_adjacency_angles)
    e = V[m.face_adjacency_edges]  # [E, 2, 3]
    d = e[:, 1] - e[:, 0]
    axial = np.abs(d[:, 1]) > 0.999 * np.linalg.norm(d, axis=1)  # edges along the axis (world y)
    rho = np.linalg.norm(e[:, 0, [0, 2]], axis=1)
    on_teeth = axial & (rho > g["root"] - 1e-4)
    # each tooth has four corners (root-flank, flank-tip, tip-flank, flank-root), all sharper than 60 deg
    assert np.sum(on_teeth & (angle > 60)) == 4 * g["teeth"], np.sort(angle[on_teeth])[-60:]
    assert np.sum(angle > 60) > 8 * g["teeth"]  # and the rims of the faces, the axle, the hole
    # the normals Mitsuba interpolates are each face's own on every side of a crease (split vertices):
    # an averaged normal at a 70-90 deg crease would be 35-45 deg off one of its faces
    V0, F0, N0 = assets.gear_mesh()
    fn = np.cross(V0[F0[:, 1]] - V0[F0[:, 0]], V0[F0[:, 2]] - V0[F0[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    assert np.sum(fn[:, None] * N0[F0], -1).min() > 0.99


def test_gear_has_a_thin_protrusion(tmp_path):
    """Sections across the axle, along its whole length beyond the -y face, are thin circles."""
    g = assets.GEAR
    _, m = _gear_file_mesh(tmp_path)
    lo, hi = m.bounds
    width = np.max(hi - lo)
    face = hi[1] - g["thickness"]  # the -y face of the disc
    assert face - lo[1] > 0.25 * width  # the protrusion is long...
    for y in np.linspace(lo[1] + 0.01, face - 0.01, 6):
        sec = m.section(plane_normal=[0, 1, 0], plane_origin=[0, y, 0])
        assert sec is not None, y
        r = np.linalg.norm(np.asarray(sec.vertices)[:, [0, 2]], axis=1)
        assert r.max() < 0.04 * width and r.min() > 0.03 * width, (y, r.min(), r.max())  # ...and thin
    # the disc itself is not: its section reaches the teeth
    sec = m.section(plane_normal=[0, 1, 0], plane_origin=[0, face + 0.01, 0])
    assert np.linalg.norm(np.asarray(sec.vertices)[:, [0, 2]], axis=1).max() > 0.45 * width


def test_gear_has_a_cavity(tmp_path):
    """The hole's floor lies deep inside the convex hull; the mesh fills well under its hull."""
    from scipy.spatial import ConvexHull

    g = assets.GEAR
    _, m = _gear_file_mesh(tmp_path)
    V = np.asarray(m.vertices)
    hull = ConvexHull(V)
    inside = -(V @ hull.equations[:, :3].T + hull.equations[:, 3]).max(1)  # depth below the hull, >= 0
    assert inside.min() > -1e-6
    assert inside.max() > 0.9 * g["hole_depth"], inside.max()
    assert m.volume < 0.7 * hull.volume


def _faces_holding(points: np.ndarray, V: np.ndarray, F: np.ndarray, tol: float) -> np.ndarray:
    """[N, T]: whether point n lies on triangle t (within tol of its plane, inside its edges); brute force,
    as the gear's long thin cap triangles defeat a nearest-centroid search."""
    a, b, c = (V[F[:, i]][None] for i in range(3))  # [1, T, 3]
    nrm = np.cross(b - a, c - a)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    out = []
    for p in np.array_split(points, max(1, len(points) // 64)):
        p = p[:, None]
        h = np.sum((p - a) * nrm, -1)
        q = p - h[..., None] * nrm
        # inside: q is on the inner side of all three edges
        inside = np.ones(h.shape, bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.sum(np.cross(v - u, q - u) * nrm, -1) >= -tol * np.linalg.norm(v - u, axis=-1)
        out.append(inside & (np.abs(h) < tol))
    return np.concatenate(out)


@pytest.fixture(scope="module")
def gear_dataset(tmp_path_factory):
    return _render("gear", tmp_path_factory, size=32, views=2, split=False)


def test_gear_renders_its_teeth_hole_and_axle(gear_dataset):
    """At 32^2, 2 orbit views: the GT normals follow the mesh's faces, and they tell the teeth's flanks
    (normals far from the radial direction) from their arcs; the first view (from +y) sees into the hole,
    the second the axle."""
    g = assets.GEAR
    _, tmp, ds = gear_dataset
    assert ds.meta["warnings"] == []
    V, F = _gt(ds)
    gt = trimesh.Trimesh(V, F, process=False)
    top = V[:, 1].max()
    flank = arc = 0
    hole, axle = [], []
    for i in range(len(ds)):
        cam, mask, n = ds.views[i].camera, ds.mask(i), ds.normal(i)
        assert 50 < mask.sum() < mask.size
        pts = back_project(cam, ds.depth(i), mask)
        # each hit lies on a face of the GT mesh whose own normal is the rendered one (the best of the
        # faces it lies on: a hit on a crease lies on both sides' faces)
        on = _faces_holding(pts, V, F, 1e-5)
        assert on.any(1).all()
        cos = np.where(on, n[mask] @ gt.face_normals.T, -1).max(1)
        assert cos.min() > 0.99, cos.min()
        rho = np.linalg.norm(pts[:, [0, 2]], axis=1)
        side = (np.abs(n[mask][:, 1]) < 0.1) & (rho > g["root"] - 0.01)  # the rim of teeth and gaps
        radial = np.abs(np.sum(n[mask][:, [0, 2]] * pts[:, [0, 2]], 1)) / np.maximum(rho, 1e-9)
        flank, arc = flank + np.sum(side & (radial < 0.5)), arc + np.sum(side & (radial > 0.99))
        hole.append(np.sum((rho < g["hole_radius"]) & (pts[:, 1] < top - 0.05)))
        axle.append(np.sum(pts[:, 1] < top - g["thickness"] - 0.02))
    assert flank >= 10 and arc >= 15, (flank, arc)  # 24 and 36 when written
    assert hole[0] >= 20 and axle[1] >= 3, (hole, axle)  # 44 and 5
