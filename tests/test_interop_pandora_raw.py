"""PANDORA's 12-bit packed `images_raw/NN.raw` mosaics (polgs.interop.pandora_raw, docs/interop.md)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.dataset import DatasetError, load_dataset
from polgs.interop import detect_layout
from polgs.interop.pandora_raw import (PANDORA_RAW_SIZE, pack_mono12p, packed12_bytes, read_pandora_raw,
                                       unpack_mono12p, write_pandora_raw)
from polgs.interop.raw import mosaic
from polgs.stokes import polarizer_intensity

ROOT = Path(__file__).resolve().parents[1]


def test_packing_by_hand():
    """Three bytes b0 b1 b2 read as the little-endian word b0 + 2^8 b1 + 2^16 b2 (PANDORA's imread_raw):
    pixel 0 is its low 12 bits, pixel 1 the high 12."""
    data = bytes([0x23, 0xC1, 0xAB, 0xFF, 0x0F, 0x00])  # words 0xABC123, 0x000FFF
    np.testing.assert_array_equal(unpack_mono12p(data, 2, 2), [[0x123, 0xABC], [0xFFF, 0x000]])
    assert pack_mono12p(np.array([[0x123, 0xABC], [0xFFF, 0x000]])) == data
    assert packed12_bytes(*PANDORA_RAW_SIZE) == 7520256 and packed12_bytes(3, 1) == 6


def test_round_trip_and_bad_files(tmp_path):
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 4096, (2048, 2448)).astype(np.uint16)
    write_pandora_raw(tmp_path / "01.raw", codes)
    assert (tmp_path / "01.raw").stat().st_size == 7520256
    np.testing.assert_array_equal(read_pandora_raw(tmp_path / "01.raw"), codes)  # PANDORA's size by default
    odd = rng.integers(0, 4096, (5, 7))
    write_pandora_raw(tmp_path / "odd.raw", odd)
    np.testing.assert_array_equal(read_pandora_raw(tmp_path / "odd.raw", (7, 5)), odd)
    with pytest.raises(DatasetError, match=r"odd\.raw.*give its size in raw\.json"):
        read_pandora_raw(tmp_path / "odd.raw")
    (tmp_path / "short.raw").write_bytes((tmp_path / "odd.raw").read_bytes()[:-3])
    with pytest.raises(DatasetError, match=r"short\.raw: 51 bytes, a 7x5 12-bit packed frame has 54"):
        read_pandora_raw(tmp_path / "short.raw", (7, 5))
    with pytest.raises(ValueError, match="0..4095"):
        pack_mono12p(np.array([[4096]]))


def _pandora_raw_folder(root: Path, W=16, H=8) -> tuple[float, float]:
    """images_raw/01.raw: an RGGB colour polarization mosaic of a uniform field (AoP 30°, DoP 0.5, s0 per
    colour 0.8/0.6/0.4) as 12-bit codes, with cameras.npz (K in sensor pixels) and raw.json."""
    (root / "images_raw").mkdir(parents=True)
    imgs = {}
    s0 = np.array([0.8, 0.6, 0.4])
    for a in (0.0, 45.0, 90.0, 135.0):
        v = polarizer_intensity(s0, 0.5 * s0 * np.cos(np.radians(60)), 0.5 * s0 * np.sin(np.radians(60)),
                                np.radians(a))
        imgs[a] = np.broadcast_to(v, (H, W, 3))
    write_pandora_raw(root / "images_raw" / "01.raw", np.round(mosaic(imgs) * 4095))
    (root / "raw.json").write_text(json.dumps({"color": "rggb", "demosaic": "bin", "width": W, "height": H}))
    cam = Camera(intrinsics_from_fov(W, H, 40.0), look_at([0, -3.0, 0], [0, 0, 0]), W, H)
    K4 = np.eye(4)
    K4[:3, :3] = cam.K
    np.savez(root / "cameras.npz", world_mat_0=K4 @ cam.w2c)
    return s0


def test_convert_a_pandora_raw_folder(tmp_path):
    """CLI level: `polgs convert` reads images_raw/*.raw (detected as the raw layout) into a polgs dataset
    whose Stokes are the field written; a truncated frame is one error line naming it (exit 1)."""
    s0 = _pandora_raw_folder(tmp_path / "p")
    assert detect_layout(tmp_path / "p") == "raw"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "polgs.cli", "convert", str(tmp_path / "p"), str(tmp_path / "out"), "--to", "polgs"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    ds = load_dataset(tmp_path / "out")
    s = ds.stokes(0)
    assert s.shape == (4, 2, 4, 3)  # binned over 4x4 cells
    np.testing.assert_allclose(s[0], np.broadcast_to(s0, s[0].shape), atol=2e-3)
    np.testing.assert_allclose(np.degrees(0.5 * np.arctan2(s[2], s[1])), 30.0, atol=0.3)
    np.testing.assert_allclose(np.hypot(s[1], s[2]) / s[0], 0.5, atol=5e-3)
    raw = tmp_path / "p" / "images_raw" / "01.raw"
    raw.write_bytes(raw.read_bytes()[:-1])
    r = subprocess.run(cmd[:-3] + [str(tmp_path / "out2"), "--to", "polgs"], capture_output=True, text=True, env=env)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "01.raw" in r.stderr and "12-bit packed" in r.stderr
