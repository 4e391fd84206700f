"""Output writers: 3DGS surfel PLY round trip, meshes, lat-long EXR convention, Mitsuba scene XML."""

import numpy as np
import pytest

from polgs.activation import SH_C0
from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.exr import read_exr
from polgs.latlong import mitsuba_latlong_directions, mitsuba_latlong_lookup
from polgs.interop.outputs import (
    ENVMAP_TO_WORLD, read_ply_vertices, read_surfels_ply, surfel_attribute_names,
    write_envmap_exr, write_mesh, write_mitsuba_scene, write_surfels_ply,
)

from interop_data import roll, viewer_parse_surfels


def _surfels(n=50, seed=0):
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    q = rng.normal(size=(n, 4))
    return dict(xyz=rng.normal(size=(n, 3)), normals=nrm / np.linalg.norm(nrm, axis=1, keepdims=True),
                rgb=rng.random((n, 3)), opacity=rng.uniform(0.01, 0.99, n),
                scale=np.c_[rng.uniform(1e-3, 0.1, (n, 2)), np.zeros(n)], rotation=q / np.linalg.norm(q, axis=1, keepdims=True))


def test_surfels_ply_is_what_supersplat_graphdeco_and_sibr_read(tmp_path):
    s = _surfels()
    write_surfels_ply(tmp_path / "p.ply", **s)
    rec = viewer_parse_surfels(tmp_path / "p.ply")
    np.testing.assert_allclose(rec[:, :3], s["xyz"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rec[:, 6:9], (s["rgb"] - 0.5) / SH_C0, rtol=1e-5, atol=1e-6)
    assert (rec[:, 9:54] == 0).all()  # SH degree 3 of a view-independent colour
    np.testing.assert_allclose(rec[:, 54], np.log(s["opacity"] / (1 - s["opacity"])), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rec[:, 55], np.log(s["scale"][:, 0]), rtol=1e-6)
    np.testing.assert_allclose(rec[:, 58:62], s["rotation"], rtol=1e-6, atol=1e-7)
    assert surfel_attribute_names() == surfel_attribute_names(45)
    # the option drops them: 17 floats, no f_rest (graphdeco at SH degree 0)
    write_surfels_ply(tmp_path / "q.ply", **s, f_rest=0)
    raw = (tmp_path / "q.ply").read_bytes()
    head = raw[: raw.index(b"end_header\n")].decode()
    assert "f_rest" not in head and "element face" not in head
    assert len(raw) - len(head) - len("end_header\n") == 50 * 17 * 4
    with pytest.raises(ValueError, match="f_rest must be"):
        write_surfels_ply(tmp_path / "r.ply", **s, f_rest=10)


def test_surfels_ply_roundtrip_and_the_old_trimesh_layout(tmp_path):
    """read_surfels_ply (trimesh) takes the new files and the old ones (17 floats, trimesh's empty face
    element), which the viewer rules refuse."""
    import trimesh

    s = _surfels()
    write_surfels_ply(tmp_path / "p.ply", **s)
    names = surfel_attribute_names(0)
    write_surfels_ply(tmp_path / "flat.ply", **s, f_rest=0)
    data = np.stack([read_ply_vertices(tmp_path / "flat.ply")[k] for k in names], 1)
    old = trimesh.Trimesh(vertices=data[:, :3], faces=np.zeros((0, 3), np.int64), process=False)
    for k, name in enumerate(names[6:], start=6):
        old.vertex_attributes[name] = data[:, k]
    old.vertex_normals = data[:, 3:6]
    (tmp_path / "old.ply").write_bytes(trimesh.exchange.ply.export_ply(old, encoding="binary", vertex_normal=True,
                                                                       include_attributes=True))
    with pytest.raises(AssertionError, match="list|vertex"):
        viewer_parse_surfels(tmp_path / "old.ply")
    for f in ("p.ply", "old.ply"):
        back = read_surfels_ply(tmp_path / f)
        for k in ("xyz", "normals", "rgb", "opacity", "rotation"):
            np.testing.assert_allclose(back[k], s[k], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(back["scale"][:, :2], s["scale"][:, :2], rtol=1e-5)
        np.testing.assert_allclose(back["scale"][:, 2], 1e-7, rtol=1e-4)  # flat axis stored as log(1e-7)
    v = read_ply_vertices(tmp_path / "p.ply")  # stored pre-activation, as 3DGS viewers expect
    assert len(v) == 62
    np.testing.assert_allclose(v["f_dc_0"], (s["rgb"][:, 0] - 0.5) / SH_C0, rtol=1e-5, atol=1e-6)
    o3d = pytest.importorskip("open3d")  # an independent PLY reader
    pc = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), s["xyz"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pc.normals), s["normals"], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("ext", ["ply", "obj"])
def test_mesh_roundtrip(tmp_path, ext):
    import trimesh

    box = trimesh.creation.box()
    write_mesh(tmp_path / f"m.{ext}", box.vertices, box.faces, normals=box.vertex_normals)
    back = trimesh.load(tmp_path / f"m.{ext}", process=False)
    np.testing.assert_allclose(back.vertices, box.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, box.faces)
    with pytest.raises(ValueError, match="do not exist"):
        write_mesh(tmp_path / "bad.ply", box.vertices, box.faces + 100)


def test_mesh_ply_normals_and_uv_reach_mitsuba(tmp_path):
    """The built-in scenes' meshes (polsynth.assets) are written by write_mesh: Mitsuba's ply plugin must
    read our vertex normals and texture coordinates, not recompute or drop them."""
    mi = pytest.importorskip("mitsuba")
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=1)
    rng = np.random.default_rng(2)
    nrm = rng.normal(size=ico.vertices.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)  # deliberately not the geometric normals
    uv = rng.random((len(ico.vertices), 2))
    write_mesh(tmp_path / "m.ply", ico.vertices, ico.faces, normals=nrm, uv=uv)
    mi.set_variant("scalar_rgb")
    shape = mi.load_dict({"type": "ply", "filename": str(tmp_path / "m.ply"), "face_normals": False})
    assert shape.has_vertex_normals() and shape.has_vertex_texcoords()
    np.testing.assert_allclose(np.array(shape.vertex_positions_buffer()).reshape(-1, 3), ico.vertices, atol=1e-6)
    np.testing.assert_allclose(np.array(shape.vertex_normals_buffer()).reshape(-1, 3), nrm, atol=1e-6)
    np.testing.assert_allclose(np.array(shape.vertex_texcoords_buffer()).reshape(-1, 2), uv, atol=1e-6)


def _scene_dirs(height, width):
    """World directions of the pixels of a Mitsuba-layout map placed with ENVMAP_TO_WORLD."""
    return mitsuba_latlong_directions(height=height, width=width, to_world=ENVMAP_TO_WORLD)


def test_latlong_convention():
    d = _scene_dirs(8, 16)
    np.testing.assert_allclose(d[0, :, 2], 1.0)  # top row is the zenith +z, bottom row the nadir
    np.testing.assert_allclose(d[-1, :, 2], -1.0)
    mid = _scene_dirs(3, 4)[1]  # horizon row, columns at φ = -45°, -135°, -225°, -315°
    np.testing.assert_allclose(np.arctan2(mid[:, 1], mid[:, 0]), np.radians([-45, -135, 135, 45]), atol=1e-12)
    # the lookup inverts the directions: at pixel centres it returns the pixels (poles: azimuth undefined)
    img = np.random.default_rng(1).random((8, 16, 3))
    np.testing.assert_allclose(mitsuba_latlong_lookup(img, d, to_world=ENVMAP_TO_WORLD)[1:-1], img[1:-1], atol=1e-9)


def _scene(tmp_path, cams):
    import trimesh

    env = np.random.default_rng(3).random((8, 16, 3)).astype(np.float32)
    write_envmap_exr(tmp_path / "env.exr", env)
    np.testing.assert_array_equal(np.stack([read_exr(tmp_path / "env.exr")[c] for c in "RGB"], -1), env)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    write_mesh(tmp_path / "mesh.ply", sphere.vertices, sphere.faces)
    xml = write_mitsuba_scene(tmp_path / "scene.xml", "mesh.ply", "env.exr", diffuse_rgb=(0.6, 0.3, 0.2),
                              cameras=cams, spp=4)
    return env, xml


def test_mitsuba_loads_scene_and_agrees_on_envmap_and_cameras(tmp_path):
    mi = pytest.importorskip("mitsuba")
    W, H = 12, 8
    cams = [Camera(intrinsics_from_fov(W, H, 45.0), look_at([2.0, -1.5, 0.8], [0, 0, 0]), W, H),
            Camera(intrinsics_from_fov(W, H, 45.0), roll(look_at([-1.0, 2.0, 1.5], [0, 0, 0]), 30.0), W, H)]
    env, xml = _scene(tmp_path, cams)
    mi.set_variant("scalar_spectral_polarized")
    scene = mi.load_file(str(xml))
    assert len(scene.shapes()) == 1 and len(scene.sensors()) == 2
    img = np.array(mi.render(scene, spp=1))
    assert img.shape == (H, W, 15) and np.isfinite(img).all() and img.max() > 0  # RGB + S0..S3 x RGB
    assert str(scene.shapes()[0].bsdf()).startswith("SpecularDiffusePolarized")  # pplastic
    # sensors: Mitsuba's ray through each pixel centre is our camera's ray
    for cam, sensor in zip(cams, scene.sensors()):
        _, d = cam.pixel_rays()
        for (v, u) in ((0, 0), (3, 7), (7, 11)):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((u + 0.5) / W, (v + 0.5) / H), mi.Point2f(0.5, 0.5))
            np.testing.assert_allclose(np.array(ray.d), d[v, u], atol=1e-5)
            # Mitsuba starts rays on the near plane (near_clip 0.01 along the axis): on our ray
            np.testing.assert_allclose(np.cross(np.array(ray.o) - cam.center, d[v, u]), 0, atol=1e-5)
    mi.set_variant("scalar_rgb")
    # envmap: Mitsuba's lookup at our pixel-centre directions returns our pixels
    to_world = np.eye(4)
    to_world[:3, :3] = ENVMAP_TO_WORLD
    emitter = mi.load_dict({"type": "envmap", "filename": str(tmp_path / "env.exr"),
                            "to_world": mi.ScalarTransform4f(to_world)})
    dirs = _scene_dirs(8, 16)
    for v in range(1, 7, 2):  # (the poles' rows collapse to one direction: skip them)
        for u in range(0, 16, 3):
            si = mi.SurfaceInteraction3f()
            si.wi = mi.Vector3f(*(-dirs[v, u]))
            got = np.array(emitter.eval(si))
            np.testing.assert_allclose(got, env[v, u], rtol=2e-3, atol=2e-4)
