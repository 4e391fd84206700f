"""The training objective of one step: the named, weighted loss terms and their sum (docs/method.md,
"Losses and schedule"). The terms themselves are in polgs/losses.py (and polgs/azimuth.py for the AoP term);
this module applies the weights, the warm-up, the schedule of the depth-normal weight and the crop of the
windowed terms.
"""

from __future__ import annotations

import drjit as dr

from .imageops import SSIMTarget, array_module, ssim_fused
from .losses import (alpha_bce, band_normal_loss, curvature_loss, depth_distortion_loss, depth_normal_loss, l1,
                     normalized_stokes_loss, opacity_entropy_loss, opacity_loss, stokes_loss, visibility_mask)


def windowed_losses(cfg, it: int, s0, gt0, normal, depth, alpha, camera, crop, ssim_target=None,
                    image_area: float = 1.0) -> dict:
    """{"rgb", "depth_normal", "curvature"} (weighted) with the windowed terms evaluated on `crop` only.

    SSIM, depth-normal and curvature are computed inside crop = (y0, y1, x0, x1) and rescaled to the
    full-image mean, so the official weights keep their meaning; where the rendered and GT images are zero
    outside the crop this equals the full-image computation (tests/test_fit.py checks it against
    the full-image terms). cfg: FitConfig. s0, gt0, normal: TensorXf [H, W, C]; depth,
    alpha: TensorXf [H, W] (depth alpha-weighted, as rendered); ssim_target: the SSIMTarget of gt0's crop
    (built here when None; the trainer keeps one per view); image_area: the fraction of the full image that
    these images cover (a --render-crop view's DeviceView.area: every mean is rescaled to the full image's).
    A term whose weight is 0 is left out.
    """
    m = array_module(s0)
    T = m.TensorXf
    H, W = alpha.shape[0], alpha.shape[1]
    y0, y1, x0, x1 = crop
    h, w = y1 - y0, x1 - x0
    area = h * w / float(H * W) * image_area
    l_rgb = _scaled((1 - cfg.objective.lambda_dssim) * l1(s0, gt0), image_area)
    if cfg.objective.lambda_dssim > 0:
        tgt = SSIMTarget(gt0[y0:y1, x0:x1]) if ssim_target is None else ssim_target
        l_rgb = l_rgb + cfg.objective.lambda_dssim * area * (1.0 - ssim_fused(s0[y0:y1, x0:x1], tgt))
    terms = {"rgb": l_rgb}
    if cfg.objective.lambda_dn > 0 or cfg.objective.lambda_curv > 0:
        a_c = alpha[y0:y1, x0:x1]
        vis = visibility_mask(T(a_c.array, shape=(h, w, 1)))
        n_c = normal[y0:y1, x0:x1]
    if cfg.objective.lambda_dn > 0:
        # opaque: a weight that changes every step must not be compiled into the kernel
        wdn = dr.opaque(m.Float, (0.01 + 0.1 * it / max(cfg.iterations, 1)) * cfg.objective.lambda_dn * area)
        d_c = depth[y0:y1, x0:x1].array / dr.maximum(a_c.array, 1e-6)
        terms["depth_normal"] = wdn * depth_normal_loss(T(d_c, shape=(h, w, 1)), n_c, camera.window(*crop).K, vis,
                                                        world_to_camera=camera.w2c)
    if cfg.objective.lambda_curv > 0:
        terms["curvature"] = cfg.objective.lambda_curv * area * curvature_loss(n_c, vis)
    return terms


def _scaled(term, image_area: float):
    """A mean over a view's pixels as the mean over the full image (image_area < 1: a --render-crop view,
    whose outside is not rendered and counts as zero); unchanged (no extra operation) at 1."""
    return term if image_area == 1.0 else term * image_area


def objective(cfg, it: int, r, dv, aop_target=None, band=None):
    """The training objective of one step: (total, {name: weighted term}), the terms summing to the total.

    cfg: FitConfig (weights and schedule: docs/method.md, "Losses and schedule"); r: the trainer's
    ViewRender of view dv (polgs.views.DeviceView); aop_target: that view's polgs.azimuth target (None: no
    AoP term); band: that view's (weight, prior normals) of polgs.hullprior (None: no band term). Terms:
    rgb, depth_normal, curvature (`windowed_losses`); after the warm-up with polarization on, pol (L_pol,
    `normalized_stokes_loss` or the official `stokes_loss`) and aop (the azimuth loss); band
    (`band_normal_loss`); mask_bce; mask (the official dilated-mask term, tests/loss_reference.py
    `mask_loss`, with the dilation precomputed per view); opacity. Terms with weight 0 are left out.
    """
    out = r.raster
    a = dv.area  # means over pixels are rescaled to the full image's (a --render-crop view: a < 1)
    terms = windowed_losses(cfg, it, r.s0, dv.s0, out.normal, out.depth, out.alpha, dv.camera, dv.crop,
                            dv.ssim_target, a)
    pol_on = cfg.objective.use_pol and it >= cfg.objective.warmup
    if pol_on:
        if cfg.objective.pol_loss == "normalized":
            l_pol = normalized_stokes_loss(r.s1, r.s2, dv.s1, dv.s2, dv.s0, dv.mask)
        else:
            l_pol = _scaled(stokes_loss(r.s1, r.s2, dv.s1, dv.s2, dv.mask), a)
        terms["pol"] = cfg.objective.lambda_pol * l_pol
    if pol_on and aop_target is not None and cfg.objective.lambda_aop > 0:
        from .azimuth import azimuth_loss

        terms["aop"] = cfg.objective.lambda_aop * azimuth_loss(r.normal, aop_target, cfg.objective.aop_branch,
                                                     r.specular_dominant if cfg.objective.aop_branch == "pbrdf" else None)
    if band is not None and cfg.objective.lambda_band > 0:
        weight, prior = band
        terms["band"] = cfg.objective.lambda_band * _scaled(band_normal_loss(r.normal, prior, weight), a)
    if cfg.objective.lambda_mask_bce > 0:
        terms["mask_bce"] = cfg.objective.lambda_mask_bce * _scaled(alpha_bce(out.alpha.array, dv.mask.array), a)
    if cfg.objective.lambda_mask > 0:  # opacity rendered outside the 9x9-dilated GT mask (official)
        terms["mask"] = cfg.objective.lambda_mask * _scaled(dr.mean(out.alpha.array * dv.outside, axis=None), a)
    if cfg.objective.lambda_opacity > 0:
        terms["opacity"] = cfg.objective.lambda_opacity * opacity_loss(r.act.opacities)
    if cfg.objective.lambda_distortion > 0 and it >= cfg.objective.distortion_start * cfg.iterations:
        f = dr.opaque(type(out.alpha.array), dv.camera.focal_px)
        terms["distortion"] = cfg.objective.lambda_distortion * _scaled(
            depth_distortion_loss(out.alpha.array, out.depth.array, out.depth2.array, f), a)
    if cfg.objective.lambda_opacity_entropy > 0:
        terms["opacity_entropy"] = cfg.objective.lambda_opacity_entropy * opacity_entropy_loss(r.act.opacities)
    total = None
    for v in terms.values():
        total = v if total is None else total + v
    return total, terms
