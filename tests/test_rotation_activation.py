"""polgs.rotation (quaternions, scalar first) and polgs.activation against hand-written references."""

import numpy as np

from polgs.activation import SH_C0, color_to_dc, dc_to_color, expit, inverse_sigmoid, sigmoid
from polgs.rotation import matrix_to_quat, quat_normals, quat_to_matrix


def test_quaternion_convention_is_scalar_first():
    a = 0.7
    q = np.array([[np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)],  # about +z
                  [np.cos(a / 2), np.sin(a / 2), 0.0, 0.0]])  # about +x
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    np.testing.assert_allclose(quat_to_matrix(q * 3.0), np.stack([Rz, Rx]), atol=1e-12)  # any norm
    np.testing.assert_allclose(quat_normals(q), np.stack([Rz[:, 2], Rx[:, 2]]), atol=1e-12)


def test_quaternion_round_trip_against_the_textbook_matrix():
    q = np.random.default_rng(0).normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    ref = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)
    np.testing.assert_allclose(quat_to_matrix(q), ref, atol=1e-12)
    q2 = matrix_to_quat(ref)
    assert (q2[:, 0] >= 0).all()
    np.testing.assert_allclose(q2, q * np.sign(q[:, :1]), atol=1e-9)


def test_sigmoid_sides_agree():
    import drjit as dr
    from drjit.llvm import Float

    x = np.linspace(-8, 8, 33)
    np.testing.assert_allclose(np.array(sigmoid(Float(x))), 1 / (1 + np.exp(-x)), rtol=1e-6)
    np.testing.assert_allclose(expit(x), 1 / (1 + np.exp(-x)), rtol=1e-12)
    np.testing.assert_allclose(inverse_sigmoid(expit(x)), x, atol=1e-9)
    assert np.isfinite(inverse_sigmoid(np.array([0.0, 1.0]))).all()
    np.testing.assert_allclose(inverse_sigmoid(np.array([0.0]), eps=1e-4), np.log(1e-4 / (1 - 1e-4)))
    assert dr.width(sigmoid(Float(x))) == len(x)


def test_sh_colour_is_3dgs_zero_order_sh_both_ways():
    assert abs(SH_C0 - 0.5 / np.sqrt(np.pi)) < 1e-16  # Y_00 = 1 / (2 sqrt(pi))
    rgb = np.array([[0.0, 0.5, 1.0], [0.2, 0.7, 0.9]])
    dc = color_to_dc(rgb)
    np.testing.assert_allclose(dc[0], [-0.5 / SH_C0, 0.0, 0.5 / SH_C0], rtol=1e-15)
    np.testing.assert_allclose(dc_to_color(dc), rgb, atol=1e-15)
    import drjit as dr
    from drjit.llvm.ad import Float

    got = dc_to_color(Float(*dc.ravel()))  # the same formula on a Dr.Jit array (the model's activation)
    np.testing.assert_allclose(np.asarray(got), rgb.ravel(), atol=1e-6)
    assert isinstance(got, Float) and dr.width(got) == 6
