"""Tiny array-namespace shim so shading formulas are written once for numpy and Dr.Jit.

Why: the Fresnel and cube-map maths is needed both in float64 numpy (references, dataset tools,
lat-long export) and in Dr.Jit AD kernels. Instead of two twins that can drift apart, the formulas
call `xp(x)` and get the handful of element-wise functions they need from the right library.
Private module: only the functions the shading modules use are here, with the floor `TINY` that every
denominator and squared norm of those formulas is kept above.
"""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np

TINY = 1e-12  # the floor under a denominator or a squared norm (Fresnel, pBRDF, image ops, losses)


def is_drjit(*xs) -> bool:
    """True if any argument is a Dr.Jit array (Python scalars and numpy arrays are not). Imports nothing:
    with drjit not imported yet no argument can be one of its arrays."""
    dr = sys.modules.get("drjit")
    return dr is not None and any(dr.is_array_v(x) for x in xs)


def safe_normalize(v):
    """v / |v| for a Dr.Jit 3-vector, 0 where |v| = 0, with finite gradients everywhere."""
    import drjit as dr

    return v * dr.rsqrt(dr.maximum(dr.squared_norm(v), TINY))


def unravel(cls, flat, sole_reader: bool = False):
    """dr.unravel(cls, flat) (component k of entry i is flat[n i + k]) by one gather per component, so that
    gradients from every consumer of `flat` add up. Dr.Jit 1.5's dr.unravel writes its gradient over what
    other consumers of `flat` accumulated there (tests/test_unravel.py; docs/method.md "Gradients through
    the flat arrays"): use this on arrays attached to the AD graph.

    sole_reader: the caller guarantees that this call is the only reader of `flat` on the AD graph (a
    parameter leaf that one unravel per step reads): the gathers are declared a permutation
    (`ReduceMode.Permute`: together they read every entry once), so their backward is a plain scatter
    instead of the additive one (per-thread copies and their reduction on LLVM, atomics on CUDA). A second
    reader's gradient would be overwritten, as with dr.unravel; tests/test_unravel.py checks a training
    step's parameter gradients against the additive form."""
    import drjit as dr

    n = dr.size_v(cls)  # components per entry
    i = dr.arange(array_module(flat).UInt32, dr.width(flat) // n)
    mode = dr.ReduceMode.Permute if sole_reader else dr.ReduceMode.Auto
    return cls(*(dr.gather(type(flat), flat, n * i + k, mode=mode) for k in range(n)))


_SAME_NAME = ("sqrt", "maximum", "minimum", "abs", "cos", "sin", "floor", "log")  # identical in numpy and Dr.Jit


def _np_ns() -> SimpleNamespace:
    return SimpleNamespace(
        **{k: getattr(np, k) for k in _SAME_NAME},
        where=np.where,
        atan2=np.arctan2,
        acos=lambda x: np.arccos(np.clip(x, -1.0, 1.0)),
        asarray=lambda x: np.asarray(x, dtype=np.float64),
        cross=np.cross,
        unit=lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True),  # rows [..., 3]
        is_dr=False,
    )


def _dr_ns() -> SimpleNamespace:
    import drjit as dr  # here, not above: polgs.camera (polsynth's and the readers' import path) uses this module

    return SimpleNamespace(
        **{k: getattr(dr, k) for k in _SAME_NAME},
        where=dr.select,
        atan2=dr.atan2,
        acos=dr.safe_acos,
        asarray=lambda x: x,
        cross=dr.cross,
        unit=safe_normalize,
        is_dr=True,
    )


_NP = _np_ns()
_DR = None


def xp(*xs) -> SimpleNamespace:
    """The namespace (numpy or Dr.Jit) matching the arguments; Dr.Jit wins if any is a Dr.Jit array."""
    global _DR
    if is_drjit(*xs):
        if _DR is None:
            _DR = _dr_ns()
        return _DR
    return _NP


def array_module(x):
    """The Dr.Jit module that defines the type of array x (e.g. drjit.llvm.ad): its Float, UInt32, TensorXf."""
    import importlib

    return importlib.import_module(type(x).__module__)
