"""The activations of raw parameters, once: the logistic one of opacities (and of the environment's texels)
and the zero-order SH colour of the surfels.

Dr.Jit side: `sigmoid` (Dr.Jit has no dr.sigmoid). numpy side: scipy.special's `expit` and `logit`;
`inverse_sigmoid` clips first so that 0 and 1 map to finite raw values.
Colour: a surfel stores its diffuse colour as 3DGS stores it, the zero-order SH coefficient
dc = (rgb - 0.5) / SH_C0 (`color_to_dc`); `dc_to_color` is rgb = SH_C0 dc + 0.5, for numpy and Dr.Jit
arrays (the model clamps it at 0; a PLY reader does not).
"""

from __future__ import annotations

import numpy as np

__all__ = ["sigmoid", "expit", "logit", "inverse_sigmoid", "SH_C0", "color_to_dc", "dc_to_color"]


def expit(x):
    """scipy.special.expit (imported on first use: scipy.special costs ~0.4 s to import, and a command
    that stops at its arguments never needs it)."""
    from scipy.special import expit as f

    return f(x)


def logit(x):
    """scipy.special.logit (imported on first use, as `expit`)."""
    from scipy.special import logit as f

    return f(x)


SH_C0 = 0.28209479177387814  # the zero-order real spherical harmonic, 1 / (2 sqrt(pi))


def sigmoid(x):
    """Logistic function 1 / (1 + exp(-x)) of a Dr.Jit array."""
    import drjit as dr  # here, not above: polsynth and the interop readers import this module without Dr.Jit

    return dr.rcp(1.0 + dr.exp(-x))


def inverse_sigmoid(p, eps: float = 1e-6) -> np.ndarray:
    """logit(p) of probabilities p (numpy), p clipped to [eps, 1 - eps] first."""
    return logit(np.clip(np.asarray(p, np.float64), eps, 1 - eps))


def color_to_dc(rgb) -> np.ndarray:
    """The zero-order SH coefficient of a colour (numpy): (rgb - 0.5) / SH_C0."""
    return (np.asarray(rgb) - 0.5) / SH_C0


def dc_to_color(dc):
    """The colour of a zero-order SH coefficient, SH_C0 dc + 0.5 (numpy or Dr.Jit; not clamped)."""
    return SH_C0 * dc + 0.5
