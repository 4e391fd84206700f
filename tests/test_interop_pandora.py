"""PANDORA layout: RGBE codec, round trip through the writer, and a hand-made fixture."""

import warnings

import numpy as np
import pytest

from polgs.camera import intrinsics_from_fov, look_at
from polgs.dataset import DatasetError
from polgs.interop.codecs import read_hdr, write_hdr, write_png
from polgs.interop.nersp import write_nersp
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


@pytest.mark.parametrize("width", [5, 40, 300])  # flat scanlines (W < 8) and run-length ones
def test_hdr_truncated_or_corrupt_is_one_error_naming_the_file(tmp_path, width):
    rng = np.random.default_rng(2)
    write_hdr(tmp_path / "ok.hdr", rng.random((6, width, 3)).astype(np.float32))
    raw = (tmp_path / "ok.hdr").read_bytes()
    body = raw.index(b"+X") + len(f"+X {width}") + 1
    for cut in (3, raw.index(b"\n\n") + 1, body - 3, body + 2, body + 5, (body + len(raw)) // 2, len(raw) - 1):
        (tmp_path / "cut.hdr").write_bytes(raw[:cut])
        with pytest.raises(ValueError, match=r"cut\.hdr") as e:
            read_hdr(tmp_path / "cut.hdr")
        assert "\n" not in str(e.value) and ("truncated" in str(e.value) or "not terminated" in str(e.value)), cut
    if width >= 8:  # a zero-length literal packet (would never end) and a run past the scanline
        bad = bytearray(raw)
        bad[body + 4] = 0
        (tmp_path / "bad.hdr").write_bytes(bytes(bad))
        with pytest.raises(ValueError, match=r"bad\.hdr: truncated or corrupt .*scanline 1 of 6"):
            read_hdr(tmp_path / "bad.hdr")
        bad[body + 4] = 255
        (tmp_path / "bad.hdr").write_bytes(bytes(bad))
        with pytest.raises(ValueError, match=r"bad\.hdr: truncated or corrupt .*run past the end"):
            read_hdr(tmp_path / "bad.hdr")


def test_convert_of_a_truncated_hdr_is_one_line(tmp_path):
    """CLI level: `polgs convert` of a PANDORA folder whose 02_s0p1.hdr is cut: one error line naming the file."""
    from cli_runner import polgs

    out = write_pandora(make_dataset(tmp_path / "ds"), tmp_path / "pan", flavor="nersp")
    f = out / "images_stokes" / "02_s0p1.hdr"
    raw = f.read_bytes()
    for cut in (len(raw) // 2, len(raw) - 7):
        f.write_bytes(raw[:cut])
        r = polgs("convert", out, tmp_path / "o", "--to", "polgs", "--force")
        assert r.returncode == 1 and r.stderr.count("\n") == 1, r.stderr
        assert r.stderr.startswith("polgs convert: error: ") and "02_s0p1.hdr: truncated" in r.stderr, r.stderr
        assert not (tmp_path / "o").exists()  # nothing half-written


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


def _pandora_rescale(img, d):
    """skimage.transform.rescale(img, 1/d, anti_aliasing=False) as PANDORA's utils/io_util.py calls it: output
    shape round(shape / d), bilinear (order 1) at the output pixel centres mapped as (i + 1/2) n_in / n_out - 1/2."""
    img = np.asarray(img, np.float64)
    for axis in (0, 1):
        n_in = img.shape[axis]
        n_out = max(int(np.round(n_in / d)), 1)
        c = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
        lo = np.floor(c).astype(int)
        hi = np.minimum(lo + 1, n_in - 1)
        w = (c - lo).reshape([-1 if a == axis else 1 for a in range(img.ndim)])
        img = np.take(img, lo, axis) * (1 - w) + np.take(img, hi, axis) * w
    return img


def _pandora_official_layout(root, d, stokes_views=None, files=None):
    """What PANDORA's own SceneDataset (dataio/Ours.py, processed=True, no COLMAP step) builds with
    `downscale: d`, step by step as its code does: a ray grid of 2048//d x 2448//d (its hard-coded sensor);
    images/*.png sorted; mask/ non-empty; cameras.npz and pts3d.npz['pts3d']; the views are the sorted suffixes
    of the scale_mat_* keys; P = world_mat @ scale_mat; every image rescaled by 1/d on load (load_rgb,
    load_mask_from_rembg); scale_int = (rescaled images/ height) / grid height; K divided by d * scale_int;
    images_stokes/{int(name):02d}_s0.hdr, _s0p1, _s0p2 halved (s1 = s0p1/2 - s0/2); mask alpha > 0.5.
    Rays are made at integer pixel coordinates of the grid (utils/rend_util.py get_rays). Stokes and mask only
    for `stokes_views` (default all); `files` caches the decoded files between calls."""
    from polgs.camera import decompose_projection
    from polgs.interop.codecs import read_png

    grid_hw = (int(2048 // d), int(2448 // d))
    image_paths = sorted((root / "images").glob("*.png"))
    assert (root / "mask").is_dir() and any((root / "mask").iterdir())
    cams = np.load(root / "cameras.npz")
    pts3d = np.load(root / "pts3d.npz")["pts3d"]
    names = sorted(k[10:] for k in cams.files if k.startswith("scale_mat_"))
    assert len(names) == len(image_paths)
    scale_int = _pandora_rescale(read_png(image_paths[0]) / 255.0, d).shape[0] / grid_hw[0]
    files = {} if files is None else files
    load = lambda path, read: files[path] if path in files else files.setdefault(path, read(path))  # noqa: E731
    views = []
    for i, (name, img) in enumerate(zip(names, image_paths)):
        P = (cams[f"world_mat_{name}"] @ cams[f"scale_mat_{name}"])[:3, :4]
        K, R, t = decompose_projection(P)
        K = np.diag([1 / (d * scale_int), 1 / (d * scale_int), 1.0]) @ K
        views.append({"K": K, "centre": -R.T @ t, "image_hw": _pandora_rescale(load(img, read_png), d).shape[:2],
                      "scale_mat": cams[f"scale_mat_{name}"]})
        if stokes_views is not None and i not in stokes_views:
            continue
        hdr = {k: _pandora_rescale(load(root / "images_stokes" / f"{int(name):02d}_{k}.hdr", read_hdr), d)
               for k in ("s0", "s0p1", "s0p2")}
        s0 = 0.5 * hdr["s0"]
        alpha = _pandora_rescale(load(root / "mask" / f"{int(name):02d}.png", read_png)[..., 3] / 255.0, d)
        views[-1].update({"s": [s0, 0.5 * hdr["s0p1"] - s0, 0.5 * hdr["s0p2"] - s0], "mask": alpha > 0.5})
    return grid_hw, views, pts3d


def test_pandora_flavor_is_what_the_official_loader_reads(tmp_path):
    """`polgs convert --to pandora --flavor pandora` of a 153x128 dataset (= 2448x2048 / 16), read by the model
    of PANDORA's loader above with `downscale: 16`: one Stokes pixel per ray, our K, cameras, mask and Stokes."""
    import subprocess
    import sys
    from pathlib import Path

    from polgs.interop.frames import to_frame, world_z_axis

    ds = make_dataset(tmp_path / "ds", W=153, H=128)
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-m", "polgs.cli", "convert", str(tmp_path / "ds"), str(tmp_path / "pan"),
                        "--to", "pandora", "--flavor", "pandora"], capture_output=True, text=True, cwd=root)
    assert r.returncode == 0, r.stderr
    assert "`downscale: 16`" in r.stderr and "different intrinsics" not in r.stderr  # PANDORA keeps each K
    files = {}
    grid_hw, views, pts3d = _pandora_official_layout(tmp_path / "pan", 16, (0, 1), files)  # two principal points
    assert grid_hw == (128, 153) and len(views) == len(ds) and pts3d.ndim == 2 and pts3d.shape[1] == 3
    for i, v in enumerate(views):
        cam = ds.views[i].camera
        S = v["scale_mat"]
        assert v["image_hw"] == grid_hw
        np.testing.assert_allclose(v["K"], cam.K, atol=1e-6)
        np.testing.assert_allclose(S[:3, :3] @ v["centre"] + S[:3, 3], cam.center, atol=1e-6)
        if "s" not in v:
            continue
        assert v["s"][0].shape[:2] == grid_hw  # one Stokes pixel per ray
        assert (v["mask"] == ds.mask(i)).all()
        want = 0.5 * to_frame(ds.stokes(i), cam, "world_z", world_z_axis(S))[:3]
        tol = 3 * 2.0**-8 * want[0].max(-1, keepdims=True) + 1e-7
        assert all((np.abs(v["s"][k] - want[k]) <= tol).all() for k in range(3))
    # PANDORA's val_downscale reads the same files on a 306x256 grid: each of our pixels 2x2, K x 2
    grid8, views8, _ = _pandora_official_layout(tmp_path / "pan", 8, (0,), files)
    assert grid8 == (256, 306) and views8[0]["s"][0].shape[:2] == grid8
    np.testing.assert_allclose(views8[0]["s"][1][1::2, 1::2], views[0]["s"][1], atol=1e-6)
    np.testing.assert_allclose(views8[0]["K"][:2], 2 * views[0]["K"][:2], atol=1e-6)
    back = read_pandora(tmp_path / "pan")  # and our reader takes it back at the dataset's size
    assert [b.camera.width for b in back.views] == [153] * len(ds) and (back.mask(2) == ds.mask(2)).all()
    np.testing.assert_allclose(back.views[1].camera.K, ds.views[1].camera.K, atol=1e-9)
    want = ds.stokes(1)
    want[3] = 0
    assert (np.abs(back.stokes(1) - want) <= 3 * 2.0**-8 * want[0].max(-1, keepdims=True) + 1e-6).all()


def test_pandora_flavor_refuses_sizes_its_loader_cannot_read(tmp_path):
    """At 16x12 (not 2448/d x 2048/d for d in 1, 2, 4, 8, 16): one line stating the rule, exit 1, nothing written."""
    import subprocess
    import sys
    from pathlib import Path

    from polgs.interop.pandora import pandora_downscale

    ds = make_dataset(tmp_path / "ds")
    with pytest.raises(ValueError, match=r"2448/d x 2048/d for d = 1, 2, 4, 8 or 16 .*these are 16x12"):
        write_pandora(ds, tmp_path / "a", flavor="pandora")
    assert not (tmp_path / "a").exists()
    r = subprocess.run([sys.executable, "-m", "polgs.cli", "convert", str(tmp_path / "ds"), str(tmp_path / "pan"),
                        "--to", "pandora", "--flavor", "pandora"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 1 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("polgs convert: error: flavor 'pandora': PANDORA's loader reads only 2448x2048")
    assert not (tmp_path / "pan").exists()
    from types import SimpleNamespace

    def sized(*wh):  # the sizes it takes, and only those
        return SimpleNamespace(views=[SimpleNamespace(camera=SimpleNamespace(width=w, height=h)) for w, h in wh])

    assert [pandora_downscale(sized((2448 // d, 2048 // d))) for d in (1, 2, 4, 8, 16)] == [1, 2, 4, 8, 16]
    for bad in ([(320, 256)], [(816, 682)], [(76, 64)], [(306, 256), (320, 256)]):
        with pytest.raises(ValueError, match="these are " + " and ".join(f"{w}x{h}" for w, h in sorted(set(bad)))):
            pandora_downscale(sized(*bad))


@pytest.mark.parametrize("write, own", [(write_pandora, "pandora"), (write_nersp, None)])
def test_writers_share_one_argument_check(tmp_path, write, own):
    """Both writers start with interop._common.start_export: a bad frame or flavor is one ValueError naming
    the option, before anything is written; the options are keyword-only; differing intrinsics warn (not for
    PANDORA's own flavor, whose loader keeps every view's K: test_pandora_flavor_is_what_the_official_loader_reads)."""
    ds = make_dataset(tmp_path / "ds")
    with pytest.raises(ValueError, match="frame must be one of .*'sensor'"):
        write(ds, tmp_path / "a", frame="sensor")
    with pytest.raises(ValueError, match="flavor must be one of .*'colmap'"):
        write(ds, tmp_path / "b", flavor="colmap")
    if own is None:  # NeRSP has no PANDORA flavor (it was a KeyError)
        with pytest.raises(ValueError, match="flavor must be one of"):
            write(ds, tmp_path / "c", flavor="pandora")
    assert not any((tmp_path / d).exists() for d in "abc")
    with pytest.raises(TypeError):
        write(ds, tmp_path / "d", "camera")
    with pytest.warns(UserWarning, match="different intrinsics"):  # make_dataset: two principal points
        write(ds, tmp_path / "e")
    for v in ds.views:
        v.camera.K[:] = ds.views[0].camera.K
    with warnings.catch_warnings():
        warnings.filterwarnings("error", "views have different intrinsics")
        write(ds, tmp_path / "g")


@pytest.mark.parametrize("flavor, polgs_note", [("both", True), ("polgs", True), ("nersp", False)])
def test_convert_status_lines_warnings_and_the_polgs_hdr_note(tmp_path, flavor, polgs_note):
    """`polgs convert --to pandora`: a library warning (make_dataset's two principal points) is a
    `polgs convert: warning: ...` line, not Python's `file:line: UserWarning` with its source line; where the
    export has PolGS's train_images_stokes/*.hdr, a note sends PolGS users to the npy layout (--to nersp)."""
    import subprocess
    import sys
    from pathlib import Path

    make_dataset(tmp_path / "ds")
    r = subprocess.run([sys.executable, "-m", "polgs.cli", "convert", str(tmp_path / "ds"), str(tmp_path / "o"),
                        "--to", "pandora", "--flavor", flavor], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert all(line.startswith("polgs convert: ") for line in lines), r.stderr
    assert "polgs convert: warning: views have different intrinsics; NeRSP's loader uses view 0's K for all views" \
        in lines
    assert "UserWarning" not in r.stderr and ".py:" not in r.stderr
    note = [line for line in lines if "prefer --to nersp" in line]
    assert len(note) == int(polgs_note) and (not note or "imageio" in note[0] and "8-bit" in note[0])


def test_warnings_as_status_is_one_line_and_restores_python_s_display(capsys):
    from polgs.commandline import warnings_as_status

    before = warnings.showwarning
    with warnings_as_status("polgs convert"):
        warnings.warn("two\n  lines", UserWarning)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the filters still apply
            with pytest.raises(UserWarning):
                warnings.warn("now an error")
    assert capsys.readouterr().err == "polgs convert: warning: two lines\n"
    assert warnings.showwarning is before
