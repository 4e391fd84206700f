"""The logistic activation of opacities (and of the environment's texels), once.

Dr.Jit side: `sigmoid` (Dr.Jit has no dr.sigmoid). numpy side: scipy.special's `expit` and `logit`;
`inverse_sigmoid` clips first so that 0 and 1 map to finite raw values.
"""

from __future__ import annotations

import numpy as np
from scipy.special import expit, logit

__all__ = ["sigmoid", "expit", "logit", "inverse_sigmoid"]


def sigmoid(x):
    """Logistic function 1 / (1 + exp(-x)) of a Dr.Jit array."""
    import drjit as dr

    return dr.rcp(1.0 + dr.exp(-x))


def inverse_sigmoid(p, eps: float = 1e-6) -> np.ndarray:
    """logit(p) of probabilities p (numpy), p clipped to [eps, 1 - eps] first."""
    return logit(np.clip(np.asarray(p, np.float64), eps, 1 - eps))
