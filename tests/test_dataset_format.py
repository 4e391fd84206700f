"""Dataset format v1: write, read back, equal; atomic view markers; IDR cameras round trip."""

import json

import numpy as np
import pytest

from polgs.camera import Camera, decompose_projection, intrinsics_from_fov, look_at
from polgs.dataset import DatasetError, DatasetWriter, load_dataset
from polgs.interop.idr import bbox_scale_mat, read_cameras_npz


def _camera(i, W=12, H=8):
    ang = 0.7 * i
    eye = [3 * np.cos(ang), 3 * np.sin(ang), 0.5 + 0.2 * i]
    return Camera(intrinsics_from_fov(W, H, 40.0), look_at(eye, [0, 0, 0]), W, H)


def _write(tmp_path, n=3, W=12, H=8):
    rng = np.random.default_rng(0)
    w = DatasetWriter(tmp_path / "ds")
    data = []
    for i in range(n):
        cam = _camera(i, W, H)
        s = rng.normal(size=(4, H, W, 3)).astype(np.float32)
        m = rng.random((H, W)) > 0.5
        nrm = rng.normal(size=(H, W, 3)).astype(np.float32)
        dep = rng.random((H, W)).astype(np.float32)
        w.write_view(f"{i:03d}", cam, s, m, nrm, dep)
        data.append((cam, s, m, nrm, dep))
    names = [f"{i:03d}" for i in range(n)]
    ds = w.finalize(names, {"material": {"ior": 1.6}, "bbox": [[-1, -1, -1], [1, 1, 1]]})
    return w, ds, data


def test_roundtrip_equal(tmp_path):
    _, _, data = _write(tmp_path)
    ds = load_dataset(tmp_path / "ds")
    assert len(ds) == 3 and ds.ior == pytest.approx(1.6)
    for i, (cam, s, m, nrm, dep) in enumerate(data):
        v = ds.views[i]
        np.testing.assert_allclose(v.camera.K, cam.K)
        np.testing.assert_allclose(v.camera.w2c, cam.w2c)
        np.testing.assert_array_equal(ds.stokes(i), s)
        np.testing.assert_array_equal(ds.mask(i), m)
        np.testing.assert_array_equal(ds.normal(i), nrm)
        np.testing.assert_array_equal(ds.depth(i), dep)


def test_idr_cameras_roundtrip(tmp_path):
    _, ds, data = _write(tmp_path)
    names, cams, scales = read_cameras_npz(tmp_path / "ds" / "cameras.npz", 12, 8)
    assert names == [str(i) for i in range(len(data))]
    S = np.diag([1.1 * np.sqrt(3)] * 3 + [1.0])  # bbox [-1, 1]^3: centre 0, 1.1 x the half-diagonal
    np.testing.assert_allclose(bbox_scale_mat(ds.meta["bbox"]), S, atol=1e-12)
    for s in scales:
        np.testing.assert_allclose(s, S, atol=1e-12)
    for cam, (ref, *_) in zip(cams, data):
        np.testing.assert_allclose(cam.K, ref.K, atol=1e-9)
        np.testing.assert_allclose(cam.w2c, ref.w2c, atol=1e-9)


def test_decompose_projection_scaled_negative():
    cam = _camera(2)
    P = (cam.K @ cam.w2c[:3]) * -3.0
    K, R, t = decompose_projection(P)
    np.testing.assert_allclose(K, cam.K, atol=1e-9)
    np.testing.assert_allclose(R, cam.w2c[:3, :3], atol=1e-9)
    np.testing.assert_allclose(t, cam.w2c[:3, 3], atol=1e-9)


def test_unfinished_view_is_not_done(tmp_path):
    w, _, _ = _write(tmp_path, n=2)
    assert w.is_done("000")
    w.marker("001").write_text("{ truncated")
    assert not w.is_done("001")
    with pytest.raises(DatasetError, match="not rendered"):
        w.finalize(["000", "001"], {})


def test_missing_dataset_json_names_the_problem(tmp_path):
    w, _, _ = _write(tmp_path, n=1)
    (tmp_path / "ds" / "dataset.json").unlink()
    with pytest.raises(DatasetError, match="interrupted or sharded"):
        load_dataset(tmp_path / "ds")
    with pytest.raises(DatasetError, match="no dataset folder"):
        load_dataset(tmp_path / "nothing")


def test_size_mismatch_is_an_error(tmp_path):
    _write(tmp_path, n=1)
    meta = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    meta["views"][0]["width"] = meta["width"] = 13  # dataset.json agrees with itself, not with the images
    (tmp_path / "ds" / "dataset.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path / "ds")
    with pytest.raises(DatasetError, match="camera says"):
        ds.stokes(0)
    with pytest.raises(DatasetError, match="camera says"):
        ds.mask(0)


def test_unwritable_output(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(DatasetError, match="cannot write"):
        DatasetWriter(f / "sub")
