"""Evaluation metrics of a reconstruction against a dataset's ground truth (numpy, float64).

The protocols are written here once, so every number in docs/ means the same thing:

- normal MAE: angle between rendered and GT world normals, averaged over GT-mask pixels of all views; a
  pixel where the reconstruction renders no normal (zero length) counts as 90°. By distance to the
  silhouette (`normal_mae_by_edge_distance`): the same pooled over the mask pixels whose centre lies
  within 1.5 px, 1.5–3, 3–6 and beyond 6 px of the nearest background pixel centre (the Euclidean distance
  transform of the GT mask: 1 on the mask's own edge pixels, √2 on their diagonal neighbours), each with
  its share of the mask pixels; `normal_mae_deg_edge` is the first band's (the silhouette, where rendered
  normals are seen edge-on and where fits lose to the visual hull: docs/roundtrip.md "Where the normals
  are lost").
- Chamfer: symmetric mean distance, ½(mean_{p∈P} d(p, G) + mean_{g∈G} d(g, P)), with P and G point sets
  sampled uniformly by area on the predicted and GT meshes (`n_points` each, fixed seed). GT points that no
  training camera sees (hidden by the GT depth maps, or outside every mask) are dropped, since no method can
  reconstruct what was never observed; predicted points are all kept, so stray geometry is penalised.
  chamfer_rel = chamfer / GT bounding-box diagonal.
- PSNR of s0 on the GT mask, peak 1.0 (Stokes images are linear radiance; our scenes keep s0 ≲ 1).
- AoP error: mean |ΔAoP| (mod 180°) over GT-mask pixels whose GT DoP > `dop_min` (AoP is noise below);
  aop_flip_frac: the share of those pixels with |ΔAoP| ≥ 75° (the diffuse/specular 90° ambiguity resolved
  the wrong way); DoP error: mean |ΔDoP| on the GT mask. Pooled over the pixels of all views.
- specular share: Σ specular s0 / Σ s0 over the mask pixels of all views (the split between the lobes).
- silhouette: the rendered coverage (alpha > 0.5) against the GT mask, pooled over the views.
  silhouette_iou = |covered ∩ mask| / |covered ∪ mask|; hole_fill_frac = covered pixels farther than
  `edge_px` (1.5 px) from the mask (filled holes between thin parts, floaters) per mask pixel; halo_frac =
  covered pixels off the mask but within `edge_px` of it (a silhouette grown by its edge) per mask pixel.
- depth bias: per pixel of the GT mask that the reconstruction covers (alpha > 0.5, GT depth > 0), the
  signed camera-z error (rendered - GT; positive = the surface sits behind the true one) divided by the
  pixel footprint at the GT depth, z_gt / sqrt(fx fy) (the world width of one pixel there), so the number
  reads in pixels at every image size. Pooled over the pixels of all views: mean, median, 10th and 90th
  percentile; for the alpha-weighted mean depth (`depth_bias_px_*`) and the median depth where T first
  drops below 0.5 (`median_depth_bias_px_*`), the front depth where it first drops below 0.9
  (`front_depth_bias_px_*`, polgs.outputs.FRONT_LEVEL: what the mesh fuses), and the depth of the first surfel each ray meets
  (`first_hit_depth_bias_px_*`: near 0 with the others behind means a stack of layers that starts at the
  true surface and reaches inward; all three behind means the front itself is misplaced).
- first-hit opacity: per GT-mask pixel, the opacity of the first surfel the ray meets (the first with
  alpha >= 1/255); pooled 10th/50th/90th percentile and `first_hit_translucent_frac`, the share of those
  pixels whose first surfel has opacity < 0.5 (a stack of translucent layers, not an opaque surface).
- environment: the learned lat-long environment against the dataset's GT one, over the directions the
  object reflects toward the cameras (the view rays of the GT-mask pixels of every view mirrored about the
  GT normals, up to `max_dirs` of them, evenly strided). The GT map is box-averaged to the learned map's
  size first when its size is an integer multiple of it (the fit cannot resolve finer detail). Exposure-
  invariant: the learned radiance is scaled by the least-squares s = Σ L_fit L_gt / Σ L_fit² (all
  channels together), `env_scale` reports s (1 when the split between material and light is right),
  `env_rel_err` = ‖s L_fit - L_gt‖ / ‖L_gt‖ over the sampled directions (0 perfect, 1 no better than
  black), `env_log_err` = mean |log((s L_fit + ε) / (L_gt + ε))| with ε = 1 % of the mean GT radiance
  (an HDR sun does not dominate it).
"""

from __future__ import annotations

import numpy as np

from .camera import Camera, bin_image
from .envmap import reflect
from .latlong import latlong_lookup
from .init_hull import edge_distance, grow_mask
from .stokes import angle_diff, aop, dop


def angular_error_deg(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-pixel angle in degrees between normal fields [..., 3]; zero-length predictions give 90°."""
    pn = np.linalg.norm(pred, axis=-1)
    gn = np.linalg.norm(gt, axis=-1)
    cos = np.sum(pred * gt, axis=-1) / np.maximum(pn * gn, 1e-12)
    err = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.where(pn > 1e-8, err, 90.0)


def _mask_errors(preds: list[np.ndarray], gts: list[np.ndarray], masks: list[np.ndarray]) -> list[np.ndarray]:
    """Per view, the angular errors of its GT-mask pixels; ValueError when every mask is empty."""
    errs = [angular_error_deg(p, g)[np.asarray(m, bool)] for p, g, m in zip(preds, gts, masks)]
    if sum(e.size for e in errs) == 0:
        raise ValueError("normal MAE: the GT masks are empty")
    return errs


def normal_mae_deg(preds: list[np.ndarray], gts: list[np.ndarray], masks: list[np.ndarray]) -> float:
    """Mean angular error over the GT-mask pixels of all views."""
    return float(np.concatenate(_mask_errors(preds, gts, masks)).mean())


EDGE_BANDS_PX = (1.5, 3.0, 6.0)
"""The upper bounds (px from the silhouette) of the bands of `normal_mae_by_edge_distance`; the last band
is everything beyond the last bound."""


def normal_mae_by_edge_distance(preds: list[np.ndarray], gts: list[np.ndarray], masks: list[np.ndarray],
                                bands: tuple[float, ...] = EDGE_BANDS_PX) -> dict:
    """{"normal_mae_deg_edge": the first band's MAE, "normal_mae_deg_by_edge_px": {band label: {"mae_deg",
    "share"}}}: the normal MAE of the module docstring split by distance to the GT silhouette; a band no
    mask pixel falls in has mae_deg None."""
    err = np.concatenate(_mask_errors(preds, gts, masks))
    dist = np.concatenate([edge_distance(m)[m] for m in (np.asarray(m, bool) for m in masks)])
    bounds = (0.0, *bands, np.inf)
    out = {}
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        sel = (dist > lo) & (dist <= hi)
        label = f"<={hi:g}" if lo == 0 else (f">{lo:g}" if np.isinf(hi) else f"{lo:g}-{hi:g}")
        out[label] = {"mae_deg": float(err[sel].mean()) if sel.any() else None, "share": float(sel.mean())}
    return {"normal_mae_deg_edge": out[f"<={bands[0]:g}"]["mae_deg"], "normal_mae_deg_by_edge_px": out}


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n points uniformly by area on a triangle mesh [n, 3]."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        raise ValueError("cannot sample an empty mesh")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        raise ValueError("cannot sample a mesh of zero area")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    return w0[:, None] * a[tri] + w1[:, None] * b[tri] + w2[:, None] * c[tri]


def visible_mask(points: np.ndarray, cameras: list[Camera], depths: list[np.ndarray],
                 masks: list[np.ndarray], rel_tol: float = 0.01) -> np.ndarray:
    """True for points seen by at least one camera: inside its mask and not behind its GT depth."""
    seen = np.zeros(len(points), bool)
    for cam, depth, mask in zip(cameras, depths, masks):
        uv, z = cam.project(points)
        ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = (z > 0) & (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height)
        ok = np.zeros(len(points), bool)
        idx = np.nonzero(inside)[0]
        d = depth[vi[idx], ui[idx]]
        m = mask[vi[idx], ui[idx]]
        ok[idx] = m & (z[idx] <= d * (1 + rel_tol) + 1e-6)
        seen |= ok
    return seen


def chamfer(pred_points: np.ndarray, gt_points: np.ndarray) -> tuple[float, float, float]:
    """(symmetric mean Chamfer, accuracy pred→GT, completeness GT→pred) in the points' units."""
    from scipy.spatial import cKDTree

    if len(pred_points) == 0 or len(gt_points) == 0:
        raise ValueError("chamfer needs non-empty point sets")
    acc = cKDTree(gt_points).query(pred_points, workers=-1)[0].mean()
    comp = cKDTree(pred_points).query(gt_points, workers=-1)[0].mean()
    return float(0.5 * (acc + comp)), float(acc), float(comp)


def psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, peak: float = 1.0) -> float:
    """PSNR in dB over masked pixels (all channels)."""
    diff = (np.asarray(pred, np.float64) - np.asarray(gt, np.float64))
    if mask is not None:
        diff = diff[mask]
    mse = float(np.mean(diff**2)) if diff.size else 0.0
    return float("inf") if mse == 0 else float(10 * np.log10(peak**2 / mse))


def polarization_stats(pred_s: np.ndarray, gt_s: np.ndarray, mask: np.ndarray, dop_min: float = 0.02,
                       flip_lo_deg: float = 75.0) -> dict:
    """Sums behind the polarization metrics of one view, so views can be pooled without NaN.

    pred_s, gt_s: Stokes [3+, H, W, C] (channel mean taken); mask [H, W]. Returns
    aop_sum (sum of |ΔAoP| in degrees over the AoP pixels), aop_n (GT-mask pixels with GT DoP > dop_min),
    flip_n (of those, |ΔAoP| in [flip_lo_deg, 90]: the 90° ambiguity resolved the wrong way),
    dop_sum and mask_n (sum of |ΔDoP| over the mask, mask pixels).
    """
    p = [np.asarray(pred_s[k], np.float64).mean(-1) for k in range(3)]
    g = [np.asarray(gt_s[k], np.float64).mean(-1) for k in range(3)]
    dp, dg = dop(*p), dop(*g)
    sel = mask & (dg > dop_min)
    err = np.abs(np.degrees(angle_diff(aop(p[1], p[2]), aop(g[1], g[2]))))[sel]
    return {"aop_sum": float(err.sum()), "aop_n": int(sel.sum()), "flip_n": int((err >= flip_lo_deg).sum()),
            "dop_sum": float(np.abs(dp - dg)[mask].sum()), "mask_n": int(mask.sum())}


def pooled_polarization(stats: list[dict]) -> dict:
    """aop_err_deg, aop_flip_frac, dop_err pooled over views (pixel-weighted); None where no pixel counts
    (strict JSON has no NaN)."""
    an = sum(s["aop_n"] for s in stats)
    mn = sum(s["mask_n"] for s in stats)
    return {"aop_err_deg": sum(s["aop_sum"] for s in stats) / an if an else None,
            "aop_flip_frac": sum(s["flip_n"] for s in stats) / an if an else None,
            "aop_pixels": an,
            "dop_err": sum(s["dop_sum"] for s in stats) / mn if mn else None}


def polarization_errors(pred_s: np.ndarray, gt_s: np.ndarray, mask: np.ndarray,
                        dop_min: float = 0.02) -> tuple[float, float, int]:
    """(mean |ΔAoP| in degrees, mean |ΔDoP|, pixels used for AoP) from Stokes [3+, H, W, C] (channel mean);
    NaN where no pixel qualifies."""
    st = polarization_stats(pred_s, gt_s, mask, dop_min)
    a = st["aop_sum"] / st["aop_n"] if st["aop_n"] else float("nan")
    d = st["dop_sum"] / st["mask_n"] if st["mask_n"] else float("nan")
    return a, d, st["aop_n"]


def specular_share(diffuse: np.ndarray, specular: np.ndarray, mask: np.ndarray) -> float | None:
    """Share of s0 carried by the specular lobe over the mask: Σ specular / Σ (diffuse + specular).

    diffuse, specular: the s0 contributions [H, W, C] (or lists of them, with a list of masks)."""
    if isinstance(diffuse, list):
        num = sum(float(np.asarray(s, np.float64)[m].sum()) for s, m in zip(specular, mask))
        den = num + sum(float(np.asarray(d, np.float64)[m].sum()) for d, m in zip(diffuse, mask))
    else:
        num = float(np.asarray(specular, np.float64)[mask].sum())
        den = num + float(np.asarray(diffuse, np.float64)[mask].sum())
    return num / den if den > 0 else None


def silhouette_stats(alpha: np.ndarray, mask: np.ndarray, edge_px: float = 1.5) -> dict:
    """Counts behind the silhouette metrics of one view (alpha [H, W], mask [H, W] bool): inter and union
    of the covered pixels (alpha > 0.5) with the mask, fill_n (covered, farther than edge_px from the mask),
    halo_n (covered, off the mask within edge_px) and mask_n."""
    mask = np.asarray(mask, bool)
    cov = np.asarray(alpha) > 0.5
    near = grow_mask(mask, edge_px)
    return {"inter": int((cov & mask).sum()), "union": int((cov | mask).sum()),
            "fill_n": int((cov & ~near).sum()), "halo_n": int((cov & near & ~mask).sum()), "mask_n": int(mask.sum())}


def pooled_silhouette(stats: list[dict]) -> dict:
    """silhouette_iou, hole_fill_frac and halo_frac pooled over views (pixel counts summed; None without
    mask pixels)."""
    u, mn = sum(s["union"] for s in stats), sum(s["mask_n"] for s in stats)
    return {"silhouette_iou": sum(s["inter"] for s in stats) / u if u else None,
            "hole_fill_frac": sum(s["fill_n"] for s in stats) / mn if mn else None,
            "halo_frac": sum(s["halo_n"] for s in stats) / mn if mn else None}


def depth_bias_px(depth: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray, camera: Camera) -> np.ndarray:
    """Signed depth error (rendered - GT camera z) in pixel footprints at the GT depth, one value per
    pixel of `valid` that has GT depth (the protocol in the module docstring)."""
    gz = np.asarray(gt_depth, np.float64)
    ok = np.asarray(valid, bool) & (gz > 0) & np.isfinite(depth)
    return (np.asarray(depth, np.float64)[ok] - gz[ok]) * (camera.focal_px / gz[ok])


def pooled_quantiles(values: list[np.ndarray], prefix: str, quantiles=(10, 50, 90), mean: bool = True) -> dict:
    """{prefix}_mean, {prefix}_p10/_median/_p90 (the given percentiles; 50 is called median) of the values
    of every view together; None where there are none (strict JSON has no NaN)."""
    v = np.concatenate([np.ravel(x) for x in values]) if values else np.zeros(0)
    out = {f"{prefix}_mean": float(v.mean()) if v.size else None} if mean else {}
    for q in quantiles:
        out[f"{prefix}_{'median' if q == 50 else f'p{q}'}"] = float(np.percentile(v, q)) if v.size else None
    return out


def depth_diagnostics(depths: list, median_depths: list, front_depths: list, first_opacities: list,
                      first_depths: list, alphas: list, gt_depths: list, masks: list, cameras: list) -> dict:
    """The depth-bias and first-hit metrics of the module docstring, pooled over views. median_depths /
    front_depths / first_opacities / first_depths entries may be None (a run written before they existed):
    those metrics are then None."""
    cov = [np.asarray(a) > 0.5 for a in alphas]
    bias = [depth_bias_px(d, g, c & m, cam) for d, g, c, m, cam in zip(depths, gt_depths, cov, masks, cameras)]
    out = pooled_quantiles(bias, "depth_bias_px")
    for probe, prefix in ((median_depths, "median_depth_bias_px"), (front_depths, "front_depth_bias_px"),
                          (first_depths, "first_hit_depth_bias_px")):
        # the probes are 0 where the ray never crosses / meets nothing
        b = [depth_bias_px(d, g, m & (d > 0), cam) for d, g, m, cam in zip(probe, gt_depths, masks, cameras)] \
            if all(d is not None for d in probe) else []
        out.update(pooled_quantiles(b, prefix))
    have_o = all(o is not None for o in first_opacities)
    o1 = [np.asarray(o)[m & (np.asarray(o) > 0)] for o, m in zip(first_opacities, masks)] if have_o else []
    out.update(pooled_quantiles(o1, "first_hit_opacity", mean=False))
    n = sum(x.size for x in o1)
    out["first_hit_translucent_frac"] = float(sum(int((x < 0.5).sum()) for x in o1) / n) if n else None
    return out


def reflected_directions(normals: list, masks: list, cameras: list, max_dirs: int = 200_000) -> np.ndarray:
    """World directions [N, 3] the object mirrors toward the cameras: the pixel rays of the mask pixels
    reflected about the (GT) normals, pooled over views and strided evenly down to at most max_dirs."""
    dirs = []
    for n, m, cam in zip(normals, masks, cameras):
        _, d = cam.pixel_rays()
        nn = np.asarray(n, np.float64)[m]
        nn /= np.maximum(np.linalg.norm(nn, axis=-1, keepdims=True), 1e-12)
        dirs.append(reflect(d[m], nn))
    r = np.concatenate(dirs) if dirs else np.zeros((0, 3))
    step = max(1, -(-len(r) // max_dirs))
    return r[::step]


def _box_down(img: np.ndarray, height: int, width: int) -> np.ndarray:
    H, W = img.shape[:2]
    if H % height or W % width or (H, W) == (height, width):
        return img
    return bin_image(img, H // height, W // width)


def environment_error(fit_env: np.ndarray, gt_env: np.ndarray, directions: np.ndarray) -> dict:
    """env_scale, env_rel_err, env_log_err (the module docstring's protocol) of two polgs lat-long maps
    [H, W, C] (C 3 or 1) along world directions [N, 3]; None where there is no direction or no GT light."""
    none = {"env_scale": None, "env_rel_err": None, "env_log_err": None, "env_dirs": int(len(directions))}
    if len(directions) == 0:
        return none
    fit = np.asarray(fit_env, np.float64)
    gt = _box_down(np.asarray(gt_env, np.float64), fit.shape[0], fit.shape[1])
    lf = latlong_lookup(fit, directions).astype(np.float64)
    lg = latlong_lookup(gt, directions).astype(np.float64)
    c = min(lf.shape[-1], lg.shape[-1])
    lf, lg = lf[..., :c], lg[..., :c]
    den, gg = float((lf * lf).sum()), float((lg * lg).sum())
    if gg <= 0:
        return none
    scale = float((lf * lg).sum()) / den if den > 0 else 0.0
    eps = 0.01 * float(lg.mean())
    log_err = np.abs(np.log((np.maximum(scale * lf, 0.0) + eps) / (lg + eps)))
    return {"env_scale": scale, "env_rel_err": float(np.sqrt(((scale * lf - lg) ** 2).sum() / gg)),
            "env_log_err": float(log_err.mean()), "env_dirs": int(len(directions))}
