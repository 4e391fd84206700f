"""Raw polarization-mosaic frames: layout, demosaicing, Stokes, cameras of the output images."""

import json

import numpy as np
import pytest

from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.interop.codecs import write_png
from polgs.interop.raw import DEFAULT_PATTERN, demosaic, mosaic, output_camera, raw_to_stokes, read_raw
from polgs.stokes import polarizer_intensity


def test_hand_mosaic_binned():
    """One 2x2 cell [[I90, I45], [I135, I0]] = [[0.2, 0.7], [0.3, 0.8]]:
    s0 = (0.2 + 0.7 + 0.3 + 0.8) / 2 = 1.0, s1 = I0 - I90 = 0.6, s2 = I45 - I135 = 0.4."""
    s = raw_to_stokes(np.array([[0.2, 0.7], [0.3, 0.8]]), method="bin")
    np.testing.assert_allclose(s[:, 0, 0, 0], [1.0, 0.6, 0.4, 0.0], atol=1e-6)
    s_cw = raw_to_stokes(np.array([[0.2, 0.7], [0.3, 0.8]]), method="bin", handedness="cw")
    np.testing.assert_allclose(s_cw[:, 0, 0, 0], [1.0, 0.6, -0.4, 0.0], atol=1e-6)
    # a different pattern moves the angles: [[0, 45], [90, 135]]
    s2 = raw_to_stokes(np.array([[0.8, 0.7], [0.2, 0.3]]), pattern=[[0, 45], [90, 135]], method="bin")
    np.testing.assert_allclose(s2[:, 0, 0, 0], [1.0, 0.6, 0.4, 0.0], atol=1e-6)


def _linear_field(H, W):
    """Stokes linear in the pixel coordinates, physical (DoP < 1)."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    s0 = 1.0 + 0.02 * u + 0.03 * v
    return s0, 0.2 + 0.01 * u - 0.005 * v, -0.1 + 0.004 * u + 0.01 * v


def test_bilinear_is_exact_for_linear_fields_inside():
    H, W = 10, 14
    s0, s1, s2 = _linear_field(H, W)
    imgs = {a: polarizer_intensity(s0, s1, s2, np.radians(a)) for a in (0.0, 45.0, 90.0, 135.0)}
    s = raw_to_stokes(mosaic(imgs), method="bilinear")[..., 0]
    inner = (slice(1, -1), slice(1, -1))
    for k, want in enumerate((s0, s1, s2)):
        np.testing.assert_allclose(s[k][inner], want[inner], atol=1e-9)
    # at the border it is an average of the present neighbours: close, not exact
    assert np.abs(s[0] - s0).max() < 0.05


def test_demosaic_checks():
    with pytest.raises(ValueError, match="even"):
        demosaic(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="three distinct"):
        demosaic(np.zeros((4, 4)), pattern=[[0, 90], [0, 90]])


def test_binned_camera_pixel_centres():
    """A binned pixel is the mean of its 2x2 sensor pixels: it must project where their centre does."""
    cam = Camera(intrinsics_from_fov(16, 12, 50.0), look_at([2.0, 1.0, 0.5], [0, 0, 0]), 16, 12)
    out = output_camera(cam, "bin")
    pts = np.random.default_rng(0).normal(size=(20, 3)) * 0.3
    uv, _ = cam.project(pts)
    uv2, _ = out.project(pts)
    np.testing.assert_allclose(uv2, (uv - 0.5) / 2, atol=1e-9)
    assert (out.width, out.height) == (8, 6)


def test_read_raw_folder(tmp_path):
    """A 16-bit PNG mosaic of a uniform polarization with AoP 30°, DoP 0.5, under a 12-bit white level."""
    root = tmp_path / "r"
    (root / "raw").mkdir(parents=True)
    H, W = 8, 12
    s0, s1, s2 = 0.8, 0.8 * 0.5 * np.cos(np.radians(60)), 0.8 * 0.5 * np.sin(np.radians(60))
    imgs = {a: np.full((H, W), polarizer_intensity(s0, s1, s2, np.radians(a))) for a in (0.0, 45.0, 90.0, 135.0)}
    raw = np.round(mosaic(imgs, DEFAULT_PATTERN) * 4095).astype(np.uint16)
    write_png(root / "raw" / "0000.png", raw)
    (root / "raw.json").write_text(json.dumps({"white_level": 4095, "demosaic": "bin"}))
    K4 = np.eye(4)
    cam = Camera(intrinsics_from_fov(W, H, 40.0), look_at([0, -3.0, 0], [0, 0, 0]), W, H)  # level: frames agree
    K4[:3, :3] = cam.K
    np.savez(root / "cameras.npz", world_mat_0=K4 @ cam.w2c)
    mask = np.zeros((H // 2, W // 2), np.uint8)
    mask[1:3, 2:5] = 255
    (root / "mask").mkdir()
    write_png(root / "mask" / "0000.png", mask)
    ds = read_raw(root)
    assert ds.colors == ("Y",) and (ds.views[0].camera.width, ds.views[0].camera.height) == (6, 4)
    s = ds.stokes(0)[..., 0]
    assert s.shape == (4, 4, 6)
    # the sensor is read as measuring in our per-pixel frame: the AoP comes back as written (12-bit steps)
    np.testing.assert_allclose(s[0], 0.8, atol=1e-3)
    np.testing.assert_allclose(np.degrees(0.5 * np.arctan2(s[2], s[1])), 30.0, atol=0.1)
    # read as the 'camera' frame (image x projected ⊥ d) the corners move by degrees
    a_cam = np.degrees(0.5 * np.arctan2(*read_raw(root, frame="camera").stokes(0)[[2, 1], ..., 0]))
    assert 1.0 < np.abs(a_cam - 30.0).max() < 5.0
    np.testing.assert_array_equal(ds.mask(0), mask > 127)


def test_rggb_blocks_by_hand():
    """4x4 IMX250MYR cell: R block top-left, green blocks top-right and bottom-left, B bottom-right;
    inside each block [[I90, I45], [I135, I0]]."""
    R = [[0.2, 0.7], [0.3, 0.8]]  # s = (1.0, 0.6, 0.4)
    G1 = [[0.5, 0.5], [0.5, 0.5]]  # s = (1.0, 0, 0)
    G2 = [[0.3, 0.5], [0.5, 0.7]]  # s = (1.0, 0.4, 0)
    B = [[0.1, 0.1], [0.3, 0.1]]  # s = (0.3, 0, -0.2)
    raw = np.block([[np.array(R), np.array(G1)], [np.array(G2), np.array(B)]])
    s = raw_to_stokes(raw, method="bin", color="rggb")
    assert s.shape == (4, 1, 1, 3)
    np.testing.assert_allclose(s[:3, 0, 0].T, [[1.0, 0.6, 0.4], [1.0, 0.2, 0.0], [0.3, 0.0, -0.2]], atol=1e-6)
    with pytest.raises(ValueError, match="binned"):
        raw_to_stokes(raw, method="bilinear", color="rggb")


def test_guided_demosaic_is_exact_on_uniform_fields_and_keeps_bilinear_s0():
    rng = np.random.default_rng(5)
    H, W = 12, 16
    s0, s1, s2 = 0.6, 0.05, -0.03
    imgs = {a: np.full((H, W), polarizer_intensity(s0, s1, s2, np.radians(a))) for a in (0.0, 45.0, 90.0, 135.0)}
    g = raw_to_stokes(mosaic(imgs), method="guided")[..., 0]
    np.testing.assert_allclose(g[:3], np.broadcast_to(np.array([s0, s1, s2])[:, None, None], (3, H, W)), atol=1e-6)
    noisy = mosaic(imgs) + rng.normal(0, 0.01, (H, W))
    np.testing.assert_array_equal(raw_to_stokes(noisy, method="guided")[0], raw_to_stokes(noisy, method="bilinear")[0])
    cam = Camera(intrinsics_from_fov(W, H, 40.0), look_at([0, -3.0, 0], [0, 0, 0]), W, H)
    assert output_camera(cam, "guided") is cam
    with pytest.raises(ValueError, match="demosaic method must be one of"):
        demosaic(np.zeros((4, 4)), method="nearest")


def test_guided_demosaic_lowers_the_aop_error_of_a_noisy_low_dop_scene():
    """bench/demosaic.py's analytic sphere (fixed seed) through the sensor model: 'guided' must beat
    bilinear's per-pixel AoP error against the ideal Stokes, with texture edges and without
    (measured at 128²: checker 10.4° -> 5.5° median, uniform 4.4° -> 1.8°; docs/interop.md)."""
    from bench_scripts import load

    bench = load("demosaic")
    for checker in (True, False):
        e = bench.aop_errors(size=96, seed=0, checker=checker)
        assert set(e) == {"bilinear", "guided", "bin"} and e["guided"]["pixels"] > 2000
        assert e["guided"]["median_deg"] < 0.7 * e["bilinear"]["median_deg"], e
        assert e["guided"]["mean_deg"] < 0.7 * e["bilinear"]["mean_deg"], e


def test_demosaic_option_on_the_command_line(tmp_path):
    """`polgs convert --demosaic guided` reads a raw folder with that method; --demosaic on another layout is
    a bad option (exit 2); a bad method in raw.json is a bad input (exit 1); each one line."""
    from cli_runner import polgs
    from polgs.dataset import load_dataset
    from polgs.interop.raw import guided_stokes

    root = tmp_path / "r"
    (root / "raw").mkdir(parents=True)
    H, W = 16, 20
    rng = np.random.default_rng(2)
    raw = np.round(np.clip(0.4 + 0.05 * rng.standard_normal((H, W)), 0, 1) * 4095).astype(np.uint16)
    write_png(root / "raw" / "0000.png", raw)
    (root / "raw.json").write_text(json.dumps({"white_level": 4095}))
    K4 = np.eye(4)
    cam = Camera(intrinsics_from_fov(W, H, 40.0), look_at([0, -3.0, 0], [0, 0, 0]), W, H)
    K4[:3, :3] = cam.K
    np.savez(root / "cameras.npz", world_mat_0=K4 @ cam.w2c)
    r = polgs("convert", root, tmp_path / "g", "--to", "polgs", "--demosaic", "guided")
    assert r.returncode == 0, r.stderr
    want = guided_stokes(raw_to_stokes(raw / 4095.0, method="bilinear")[..., 0])
    np.testing.assert_allclose(load_dataset(tmp_path / "g").stokes(0)[:3, ..., 0], want[:3], atol=1e-6)
    r = polgs("convert", tmp_path / "g", tmp_path / "x", "--to", "polgs", "--demosaic", "guided")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--demosaic applies to raw" in r.stderr
    (root / "raw.json").write_text(json.dumps({"white_level": 4095, "demosaic": "nearest"}))
    r = polgs("convert", root, tmp_path / "y", "--to", "polgs")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "demosaic 'nearest'" in r.stderr
