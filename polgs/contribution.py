"""How much each surfel contributes to the training views: its blending weight summed over a view's pixels.

A surfel's weight at pixel p is w_i(p) = alpha_i(p) T_i(p) (polgs/raster: what it adds to the pixel's
colour, depth and alpha). Its contribution to one view is W_i = sum_p w_i(p), in pixels: 1 means "one
pixel's worth of colour". The score of a surfel is its largest W_i over the training views; a surfel whose
score is tiny is hidden behind others or covers almost nothing in every view, and removing it changes no
rendered pixel by more than its weight (docs/method.md, "Pruning by weight").

The weights come from the rasterizer's own reverse pass: render a constant feature channel f_i = 1 and
backpropagate sum_p features(p): d/df_i = sum_p w_i(p) exactly, with the same compositing rules (the 1/255
skip, the 0.99 clamp, the early stop) as training. tests/test_contribution.py checks it against the torch
reference rasterizer and against the closed form for stacks of discs.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from . import backend


def render_constant(camera, surfels: dict, lowpass: float, antialiased: bool = False, grad: bool = False,
                    dilation: str = "add"):
    """(polgs.raster.RenderOutput, the feature TensorXf [N, 1] of ones) of host surfels (the activations of
    SurfelModel.host_activated: means, quats, scales, opacities) rendered with one constant feature channel;
    with `grad` the ones are an AD leaf (`view_weights`)."""
    from .raster import render

    m = backend.ad()
    n = len(surfels["opacities"])
    dev = lambda k, cls: dr.unravel(cls, backend.device(surfels[k]))  # noqa: E731  (rows [N, k] -> ArraykF)
    means, quats, scales = dev("means", m.Array3f), dev("quats", m.Array4f), dev("scales", m.Array2f)
    ones = dr.full(m.TensorXf, 1.0, (n, 1))
    if grad:
        dr.enable_grad(ones)
    out = render(camera, means, quats, scales, backend.device(surfels["opacities"]), ones, lowpass=lowpass,
                 antialiased=antialiased, dilation=dilation)
    return out, ones


def view_weights(camera, surfels: dict, lowpass: float, antialiased: bool = False, dilation: str = "add"):
    """[N] float64: sum_p w_i(p) of every surfel in one camera (polgs.camera.Camera). surfels: the host
    activations (SurfelModel.host_activated: means, quats, scales, opacities)."""
    if len(surfels["opacities"]) == 0:
        return np.zeros(0)
    out, ones = render_constant(camera, surfels, lowpass, antialiased, grad=True, dilation=dilation)
    dr.backward(dr.sum(out.features.array))
    return np.asarray(dr.grad(ones).array, np.float64)


def contribution(cameras, surfels: dict, lowpass: float, antialiased: bool = False,
                 dilation: str = "add") -> np.ndarray:
    """[N] float64: every surfel's largest `view_weights` over the cameras (pixels of blending weight)."""
    best = np.zeros(len(surfels["opacities"]))
    for cam in cameras:
        np.maximum(best, view_weights(cam, surfels, lowpass, antialiased, dilation), out=best)
    return best
