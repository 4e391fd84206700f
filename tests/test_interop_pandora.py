"""PANDORA layout: RGBE codec, round trip through the writer, and a hand-made fixture."""

import numpy as np
import pytest

from polgs.camera import intrinsics_from_fov, look_at
from polgs.dataset import DatasetError
from polgs.interop.codecs import read_hdr, write_hdr, write_png
from polgs.interop.pandora import read_pandora, write_pandora

from interop_data import make_dataset


def _flat_hdr(path, rgbe):
    """A Radiance file written byte by byte: header, resolution line, flat RGBE pixels."""
    rgbe = np.asarray(rgbe, np.uint8)
    H, W, _ = rgbe.shape
    path.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {H} +X {W}\n".encode()
                     + rgbe.tobytes())


def test_hdr_reads_hand_written_bytes(tmp_path):
    # (m, e): value = m * 2^(e - 136); e = 129 -> m / 128
    _flat_hdr(tmp_path / "a.hdr", [[[128, 64, 32, 129], [0, 0, 0, 0]], [[255, 1, 0, 136], [192, 192, 192, 128]]])
    np.testing.assert_allclose(read_hdr(tmp_path / "a.hdr"),
                               [[[1.0, 0.5, 0.25], [0, 0, 0]], [[255, 1, 0], [0.75, 0.75, 0.75]]])


@pytest.mark.parametrize("width", [40, 256, 612, 2448])  # 612 and 2448: the widths of real PANDORA data
def test_hdr_rle_roundtrip_and_mitsuba_agrees(tmp_path, width):
    rng = np.random.default_rng(1)
    img = (rng.random((4, width, 3)) * rng.choice([1e-3, 1.0, 300.0], size=(4, width, 1))).astype(np.float32)
    img[2, 5:30] = [0.2, 0.3, 0.4]  # runs
    write_hdr(tmp_path / "b.hdr", img)
    back = read_hdr(tmp_path / "b.hdr")
    assert back.shape == img.shape
    assert (np.abs(back - img) <= img.max(-1, keepdims=True) * 2.0**-8).all()
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    np.testing.assert_array_equal(np.array(mi.Bitmap(str(tmp_path / "b.hdr"))), back)
    # and a file from an independent encoder (Mitsuba's RLE writer) decodes to what Mitsuba reads
    mi.Bitmap(img).write(str(tmp_path / "m.hdr"))
    np.testing.assert_array_equal(read_hdr(tmp_path / "m.hdr"), np.array(mi.Bitmap(str(tmp_path / "m.hdr"))))


def test_roundtrip(tmp_path):
    ds = make_dataset(tmp_path / "ds")
    out = write_pandora(ds, tmp_path / "pan")
    for d in ("images_stokes", "train_images_stokes"):
        assert sorted(p.name for p in (out / d).iterdir())[:3] == ["01_s0.hdr", "01_s0p1.hdr", "01_s0p2.hdr"]
    back = read_pandora(out)
    assert len(back) == len(ds)
    for i in range(len(ds)):
        np.testing.assert_allclose(back.views[i].camera.w2c, ds.views[i].camera.w2c, atol=1e-9)
        np.testing.assert_allclose(back.views[i].camera.K, ds.views[i].camera.K, atol=1e-9)
        s, want = back.stokes(i), ds.stokes(i)
        want[3] = 0
        # RGBE: each of s0, s0+s1, s0+s2 within 2^-8 of its pixel's largest channel (<= 2 s0max)
        tol = 3 * 2.0**-8 * want[0].max(-1, keepdims=True) + 1e-7
        assert (np.abs(s - want) <= tol).all()
        np.testing.assert_array_equal(back.mask(i), ds.mask(i))
    # the two Stokes folders hold the same files
    assert (read_hdr(out / "train_images_stokes" / "02_s0p1.hdr") == read_hdr(out / "images_stokes" / "02_s0p1.hdr")).all()


def test_hand_fixture(tmp_path):
    """One 2x3 view from a horizontal, unrolled camera (its frame is the world-z frame at every pixel):
    s1 = s0p1 - s0 and s2 = s0p2 - s0 exactly as written; mask from mask/01.png alpha > 0.5."""
    root = tmp_path / "p"
    (root / "images_stokes").mkdir(parents=True)
    # e = 129: value = m / 128
    _flat_hdr(root / "images_stokes" / "01_s0.hdr", np.array([[[128, 64, 32, 129]] * 3, [[64, 64, 64, 129]] * 3]))
    _flat_hdr(root / "images_stokes" / "01_s0p1.hdr", np.array([[[160, 64, 0, 129]] * 3, [[64, 64, 64, 129]] * 3]))
    _flat_hdr(root / "images_stokes" / "01_s0p2.hdr", np.array([[[96, 80, 32, 129]] * 3, [[0, 0, 0, 0]] * 3]))
    mask = np.zeros((2, 3, 4), np.uint8)
    mask[0, 1, 3] = 200
    mask[1, 2, 3] = 100  # below 0.5: background
    (root / "mask").mkdir()
    write_png(root / "mask" / "01.png", mask)
    K4 = np.eye(4)
    K4[:3, :3] = intrinsics_from_fov(3, 2, 50.0)
    np.savez(root / "cameras.npz", world_mat_01=K4 @ look_at([0, -3.0, 0], [0, 0, 0]), scale_mat_01=np.eye(4))
    ds = read_pandora(root)
    assert [v.name for v in ds.views] == ["01"]
    s = ds.stokes(0)
    np.testing.assert_allclose(s[0, 0, 0], [1.0, 0.5, 0.25])
    np.testing.assert_allclose(s[1, 0, 0], [0.25, 0.0, -0.25], atol=1e-6)
    np.testing.assert_allclose(s[2, 0, 0], [-0.25, 0.125, 0.0], atol=1e-6)
    np.testing.assert_allclose(s[2, 1, 1], [-0.5, -0.5, -0.5], atol=1e-6)
    np.testing.assert_array_equal(ds.mask(0), [[0, 1, 0], [0, 0, 0]])
    np.testing.assert_allclose(ds.views[0].camera.w2c, look_at([0, -3.0, 0], [0, 0, 0]), atol=1e-9)


def test_errors(tmp_path):
    with pytest.raises(DatasetError, match="not a PANDORA layout"):
        read_pandora(tmp_path)
    ds = make_dataset(tmp_path / "ds")
    out = write_pandora(ds, tmp_path / "pan", flavor="nersp")
    (out / "images_stokes" / "02_s0p2.hdr").unlink()
    with pytest.raises(DatasetError, match="02_s0p2"):
        read_pandora(out).stokes(1)
