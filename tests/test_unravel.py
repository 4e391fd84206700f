"""polgs._xp.unravel: dr.unravel whose gradients add up with every other consumer of the flat array.

Dr.Jit 1.5's dr.unravel writes its gradient over what other consumers of the same flat array accumulated
(deterministic, not a race); the trainer's normals feed the pBRDF through an unravel of the rasterizer's
normal image and the depth-normal and curvature terms through slices of the same image, so the windowed
terms' normal gradients were lost until polgs used its own gather-based unravel (docs/method.md
"Gradients through the flat arrays")."""

import drjit as dr
import numpy as np
import pytest

from polgs import backend
from polgs._xp import unravel


def _grad(f):
    m = backend.ad()
    x = m.Float(np.arange(12, dtype=np.float32) * 0.5)
    dr.enable_grad(x)
    dr.backward(f(m, x * 1.0))
    return np.array(dr.grad(x))


def _uses(unr):
    """d/dx of sum(unr(x).x) + sum(2 x) + sum(unr(x).y): 1 + 2 on components x, 2 + 1 on y, 2 on z."""
    return lambda m, y: dr.sum(unr(m.Array3f, y).x) + dr.sum(y * 2.0) + dr.sum(unr(m.Array3f, y).y)


WANT = np.tile([3.0, 3.0, 2.0], 4)


def test_unravel_is_dr_unravel_with_gradients_that_add_up():
    m = backend.ad()
    flat = m.Float(np.arange(12, dtype=np.float32))
    for cls in (m.Array2f, m.Array3f, m.Array4f):
        np.testing.assert_array_equal(np.array(unravel(cls, flat)), np.array(dr.unravel(cls, flat)))
    np.testing.assert_allclose(_grad(_uses(unravel)), WANT)


@pytest.mark.xfail(strict=True, reason="Dr.Jit 1.5: dr.unravel's gradient overwrites the other consumers' "
                   "(if this passes, a Dr.Jit release fixed it: polgs._xp.unravel may go)")
def test_dr_unravel_gradients_add_up():
    np.testing.assert_allclose(_grad(_uses(dr.unravel)), WANT)


def test_a_sole_reader_unravel_is_the_additive_one_when_it_is_the_only_reader():
    """unravel(..., sole_reader=True) (the parameter leaves' form: a plain-scatter backward) gives the additive
    form's values and, with no other reader of the flat array, its gradients; a second reader's gradient is
    overwritten, which is why only a leaf read once per step may use it (polgs.model.SurfelModel.activated)."""
    m = backend.ad()
    flat = m.Float(np.arange(12, dtype=np.float32))
    for cls in (m.Array2f, m.Array3f, m.Array4f):
        np.testing.assert_array_equal(np.array(unravel(cls, flat, sole_reader=True)), np.array(unravel(cls, flat)))
    sole = lambda cls, y: unravel(cls, y, sole_reader=True)  # noqa: E731

    def one_reader(m, y):
        v = sole(m.Array3f, y)
        return dr.sum(v.x * 3.0) + dr.sum(v.y * 2.0) + dr.sum(v.z * v.z)

    want = np.array([[3.0, 2.0, 2.0 * (3 * i + 2) * 0.5] for i in range(4)]).reshape(-1)
    np.testing.assert_allclose(_grad(one_reader), want)
    assert not np.allclose(_grad(_uses(sole)), WANT)  # two readers: the plain scatter loses one's gradient
