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


def test_a_window_is_the_same_rays_and_a_cropped_view_its_pixels():
    """Camera.window: pixel (u', v') of the window sees the ray of pixel (x0 + u', y0 + v') and projects
    points there; views.cropped_view cuts images and mask alike; to_device(cropped=True) builds the loss
    crop's window with DeviceView.area its fraction of the image; a window outside the image is refused."""
    from polgs.views import cropped_view

    H, W = 96, 112
    rng = np.random.default_rng(1)
    cam = Camera(intrinsics_from_fov(W, H, 40.0), look_at([0.0, -3.0, 1.0], [0, 0, 0]), W, H)
    y0, y1, x0, x1 = 5, 29, 7, 39
    win = cam.window(y0, y1, x0, x1)
    assert (win.height, win.width) == (y1 - y0, x1 - x0)
    np.testing.assert_allclose(win.pixel_rays()[1], cam.pixel_rays()[1][y0:y1, x0:x1], atol=1e-12)
    pts = rng.normal(size=(10, 3)) * 0.3
    np.testing.assert_allclose(win.project(pts)[0], cam.project(pts)[0] - [x0, y0], atol=1e-9)
    assert cam.window(0, H, 0, W) is cam
    with pytest.raises(ValueError, match="not inside"):
        cam.window(0, H + 1, 0, W)
    mask = np.zeros((H, W), bool)
    mask[40:44, 50:56] = True
    s = rng.normal(size=(3, H, W, 3)).astype(np.float32)
    v = TrainView(name="v", camera=cam, s=s, mask=mask)
    c = cropped_view(v, (y0, y1, x0, x1))
    np.testing.assert_array_equal(c.s, s[:, y0:y1, x0:x1])
    np.testing.assert_array_equal(c.mask, mask[y0:y1, x0:x1])
    full, dv = to_device(v), to_device(v, cropped=True)
    cy0, cy1, cx0, cx1 = loss_crop(mask)
    h, w = cy1 - cy0, cx1 - cx0
    assert (h, w) != (H, W) and dv.crop == (0, h, 0, w) and dv.area == pytest.approx(h * w / (H * W))
    assert full.area == 1.0 and full.image_size is None and dv.image_size == (W, H)
    np.testing.assert_allclose(np.array(dv.s1), s[1, cy0:cy1, cx0:cx1])
    np.testing.assert_array_equal(np.array(dv.outside).reshape(h, w),
                                  np.array(full.outside).reshape(H, W)[cy0:cy1, cx0:cx1])
    np.testing.assert_allclose(np.array(dv.ray_d).T.reshape(h, w, 3),
                               np.array(full.ray_d).T.reshape(H, W, 3)[cy0:cy1, cx0:cx1], atol=1e-6)
