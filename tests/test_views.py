"""polgs.views: a TrainView's buffers land in the DeviceView fields they are named after."""

import numpy as np
import pytest

from polgs import backend
from polgs.camera import Camera, intrinsics_from_fov, look_at
from polgs.views import DeviceView, TrainView, loss_crop, to_device


def test_device_view_fields():
    backend.set_backend("llvm")
    H, W = 40, 48
    rng = np.random.default_rng(0)
    cam = Camera(intrinsics_from_fov(W, H, 40.0), look_at([0.0, -3.0, 1.0], [0, 0, 0]), W, H)
    mask = np.zeros((H, W), bool)
    mask[10:25, 12:30] = True
    s = rng.normal(size=(3, H, W, 3)).astype(np.float32)
    dv = to_device(TrainView(name="v", camera=cam, s=s, mask=mask))
    np.testing.assert_allclose(np.array(dv.s0), s[0] * mask[..., None])
    np.testing.assert_allclose(np.array(dv.s1), s[1])
    np.testing.assert_allclose(np.array(dv.s2), s[2])
    np.testing.assert_array_equal(np.array(dv.mask)[..., 0], mask)
    y0, y1, x0, x1 = dv.crop
    assert dv.crop == loss_crop(mask)
    np.testing.assert_allclose(np.array(dv.ssim_target.y).reshape(y1 - y0, x1 - x0, 3),
                               (s[0] * mask[..., None])[y0:y1, x0:x1])
    out = np.array(dv.outside).reshape(H, W)
    assert out[mask].max() == 0 and out[0, 0] == 1 and out[14, 8] == 0  # 4 px off the mask: inside the 9x9 dilation
    np.testing.assert_allclose(np.array(dv.ray_d).T.reshape(H, W, 3), cam.pixel_rays()[1], atol=1e-6)
    np.testing.assert_allclose(np.array(dv.up).ravel(), cam.up_world, atol=1e-6)
    with pytest.raises(TypeError):
        DeviceView(cam, dv.s0, dv.s1, dv.s2, dv.mask, dv.outside, dv.ray_d, dv.up, dv.crop, dv.ssim_target)
