"""NeRSP SMVP3D/RMVP3D layout: round trip, what is on disk, and a hand-made fixture."""

import numpy as np
import pytest

from polgs.camera import stokes_frame
from polgs.dataset import MONO, DatasetError
from polgs.interop.codecs import read_png, write_png
from polgs.interop.nersp import read_nersp, write_nersp
from polgs.stokes import angle_diff, aop

from interop_data import make_dataset


@pytest.mark.parametrize("colors", [("R", "G", "B"), MONO])
def test_roundtrip(tmp_path, colors):
    ds = make_dataset(tmp_path / "ds", colors=colors)
    out = write_nersp(ds, tmp_path / "nersp")
    back = read_nersp(out)
    assert len(back) == len(ds)
    for i in range(len(ds)):
        cam, ref = back.views[i].camera, ds.views[i].camera
        np.testing.assert_allclose(cam.K, ref.K, atol=1e-9)
        np.testing.assert_allclose(cam.w2c, ref.w2c, atol=1e-9)
        s = back.stokes(i)
        want = ds.stokes(i)
        if len(colors) == 1:
            want = np.repeat(want, 3, axis=-1)  # the layout is RGB; mono is replicated
        want[3] = 0
        np.testing.assert_allclose(s, want, atol=2e-6)
        np.testing.assert_array_equal(back.mask(i), ds.mask(i))
        np.testing.assert_allclose(back.normal(i), ds.normal(i), atol=1e-7)
    # scale_mat from the dataset's bbox: the box's corners lie inside the unit sphere
    S = np.load(out / "cameras.npz")["scale_mat_0"]
    corners = np.array(np.meshgrid(*zip(*ds.meta["bbox"]))).reshape(3, -1).T
    unit = (corners - S[:3, 3]) / S[0, 0]
    assert np.linalg.norm(unit, axis=1).max() < 1.0


def test_files_are_what_the_official_loaders_read(tmp_path):
    ds = make_dataset(tmp_path / "ds")
    out = write_nersp(ds, tmp_path / "nersp")
    n = len(ds)
    for d in ("image", "train", "input_azimuth_maps", "train_input_azimuth_maps", "s0", "s1", "s2"):
        assert len(list((out / d).iterdir())) == n, d
    cams = np.load(out / "cameras.npz")
    assert {f"world_mat_{i}" for i in range(n)} <= set(cams.files)
    assert {f"scale_mat_{i}" for i in range(n)} <= set(cams.files)
    for i, v in enumerate(ds.views):
        s0 = np.load(out / "s0" / f"{i:04d}.npy")
        assert s0.shape == (ds.height, ds.width, 3) and s0.dtype == np.float32
        az = read_png(out / "input_azimuth_maps" / f"{i:04d}.png")
        assert az.dtype == np.uint16 and az.shape == (ds.height, ds.width, 4)
        np.testing.assert_array_equal(az[..., 3] > 0, ds.mask(i))
        # stored Stokes are in the world-z frame: the AoP on disk is the 3D polarization direction's
        # angle from normalize(z × o) toward o × that axis
        cam = v.camera
        _, dd = cam.pixel_rays()
        x_m, y_m = stokes_frame(dd, cam.up_world)
        s = ds.stokes(i)
        a_ours = aop(s[1], s[2])
        e = np.cos(a_ours)[..., None, :] * x_m[..., None] + np.sin(a_ours)[..., None, :] * y_m[..., None]
        ax = np.cross([0, 0, 1.0], -dd)
        ax /= np.linalg.norm(ax, axis=-1, keepdims=True)
        bx = np.cross(-dd, ax)
        want = np.arctan2(np.einsum("hwkc,hwk->hwc", e, bx), np.einsum("hwkc,hwk->hwc", e, ax))
        got = aop(np.load(out / "s1" / f"{i:04d}.npy"), np.load(out / "s2" / f"{i:04d}.npy"))
        assert np.abs(angle_diff(got, want)).max() < 1e-4
        # azimuth map = image-plane azimuth of the GT normal, clockwise from image right
        nrm = ds.normal(i)
        want_az = np.mod(np.arctan2(nrm @ cam.w2c[1, :3], nrm @ cam.w2c[0, :3]), np.pi)
        got_az = az[..., 0] / 65535 * np.pi
        m = ds.mask(i)
        assert np.abs(angle_diff(got_az[m], want_az[m])).max() < 1e-4


def _hand_fixture(root, official_names=True):
    """One 3x3 view, camera rolled 90° (its up is world +x), looking along +y from (0, -4, 0)."""
    root.mkdir()
    (root / "s0").mkdir()
    (root / "s1").mkdir()
    (root / "s2").mkdir()
    s0 = np.full((3, 3, 3), 0.5, np.float32)
    s1 = np.zeros((3, 3, 3), np.float32)
    s2 = np.zeros((3, 3, 3), np.float32)
    s0[1, 1] = [1.0, 0.8, 0.6]
    s1[1, 1] = [0.3, 0.2, 0.1]
    s2[1, 1] = [-0.1, 0.0, 0.05]
    np.save(root / "s0" / "0000.npy", s0)
    np.save(root / "s1" / "0000.npy", s1)
    np.save(root / "s2" / "0000.npy", s2)
    rgba = np.zeros((3, 3, 4), np.uint16)
    rgba[1, :, 3] = 65535  # middle row is the object
    d = "input_azimuth_maps" if official_names else "train_input_azimuth_maps"
    (root / d).mkdir()
    write_png(root / d / "0000.png", rgba)
    # camera axes in world: x (image right) = -z, y (image down) = -x, z (forward) = +y
    R = np.array([[0, 0, -1.0], [-1.0, 0, 0], [0, 1.0, 0]])
    t = -R @ np.array([0, -4.0, 0])
    K = np.array([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
    P = np.eye(4)
    P[:3, :4] = K @ np.c_[R, t]
    np.savez(root / "cameras.npz", world_mat_0=P * 3.0, scale_mat_0=np.diag([2.0, 2.0, 2.0, 1.0]))
    return R, t, K


def test_hand_fixture(tmp_path):
    """At the centre pixel o = -y; ours: x_m = normalize(d × up) = y × x = -z; theirs: normalize(z × o) = +x.
    The angle from -z to +x about -y is +90°, so (s1, s2)_ours = rotate by -90° = -(s1, s2)_theirs."""
    R, t, K = _hand_fixture(tmp_path / "f")
    ds = read_nersp(tmp_path / "f")
    assert len(ds) == 1 and ds.colors == ("R", "G", "B")
    np.testing.assert_allclose(ds.views[0].camera.K, K, atol=1e-12)
    np.testing.assert_allclose(ds.views[0].camera.w2c[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(ds.views[0].camera.w2c[:3, 3], t, atol=1e-12)
    s = ds.stokes(0)
    assert s.shape == (4, 3, 3, 3)
    np.testing.assert_allclose(s[:, 1, 1], [[1.0, 0.8, 0.6], [-0.3, -0.2, -0.1], [0.1, 0.0, -0.05], [0, 0, 0]],
                               atol=1e-6)
    np.testing.assert_array_equal(ds.mask(0), [[0, 0, 0], [1, 1, 1], [0, 0, 0]])
    # scale_mat carried as the bbox around the unit sphere's image
    np.testing.assert_allclose(ds.meta["bbox"], [[-2, -2, -2], [2, 2, 2]])
    # without conversion the stored values come back as they are
    np.testing.assert_allclose(read_nersp(tmp_path / "f", frame="ours").stokes(0)[1, 1, 1], [0.3, 0.2, 0.1])


def test_hand_fixture_polgs_names(tmp_path):
    _hand_fixture(tmp_path / "f", official_names=False)
    ds = read_nersp(tmp_path / "f")
    np.testing.assert_array_equal(ds.mask(0)[1], [True, True, True])


def test_clear_errors(tmp_path):
    _hand_fixture(tmp_path / "f")
    (tmp_path / "f" / "cameras.npz").unlink()
    with pytest.raises(DatasetError, match="cameras.npz"):
        read_nersp(tmp_path / "f")
    with pytest.raises(DatasetError, match="not a NeRSP layout"):
        read_nersp(tmp_path)


def test_rmvp3d_npz_layout_is_detected_and_read_through_the_cli(tmp_path):
    """RMVP3D as released: images_stokes/NNNN.npz with S0, S1, S2 (PolGS issue #3), PANDORA's frame."""
    import shutil

    from cli_runner import polgs
    from polgs.dataset import load_dataset
    from polgs.interop import detect_layout

    ds = make_dataset(tmp_path / "ds")
    out = write_nersp(ds, tmp_path / "rmvp3d")
    (out / "images_stokes").mkdir()
    for stem in sorted(p.stem for p in (out / "s0").glob("*.npy")):
        np.savez(out / "images_stokes" / f"{stem}.npz", **{f"S{k}": np.load(out / f"s{k}" / f"{stem}.npy")
                                                           for k in range(3)})
    for k in range(3):
        shutil.rmtree(out / f"s{k}")
    assert detect_layout(out) == "nersp"
    r = polgs("convert", out, tmp_path / "back", "--to", "polgs")
    assert r.returncode == 0, r.stderr
    back = load_dataset(tmp_path / "back")
    assert len(back) == len(ds)
    for i in range(len(ds)):
        want = ds.stokes(i)
        np.testing.assert_allclose(back.stokes(i)[:3], want[:3], atol=2e-6)
        assert (back.mask(i) == ds.mask(i)).all()
    np.savez(out / "images_stokes" / "0001.npz", S0=np.zeros((12, 16, 3)))  # a damaged file: one line
    r = polgs("fit", out, "-o", tmp_path / "run", "--quiet")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "0001.npz lacks ['S1', 'S2']" in r.stderr, r.stderr
