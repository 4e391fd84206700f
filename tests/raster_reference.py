"""Slow, obviously-correct float64 torch twin of :func:`polgs.raster.render`.

This module checks ``polgs.raster.render`` (and through it ``project``, ``bin_tiles`` and
``rasterize``). It implements the same surfel model and the same compositing rules densely: every
visible surfel is evaluated at every pixel, one surfel at a time in depth order, with plain torch
operations so torch autograd supplies the gradients. No tiles, no custom backward, no float32.

It is meant for tiny scenes (tens of surfels, images up to ~64x64) in tests and in the benchmark's
torch comparison (``render_reference_tiled`` below processes 8x8 tiles the way the fast path does,
but densely within a tile and still in torch).

The definitions (see ``polgs/raster/__init__.py`` for the prose) are repeated here on purpose, written
independently of the Dr.Jit code: if the two disagree, one of them is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from polgs.camera import Camera

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
LOWPASS = 0.3
GRAZING_COS = 0.01
DEPTH_RATIO_MAX = 5.0  # per-pixel plane depth is clamped to <= 5x the surfel's centre depth


@dataclass
class ReferenceOutput:
    features: torch.Tensor  # [H, W, C]
    alpha: torch.Tensor  # [H, W]
    depth: torch.Tensor  # [H, W]   sum_i w_i z_i (not normalized by alpha)
    normal: torch.Tensor  # [H, W, 3] sum_i w_i n_i (world space, camera-facing, not normalized)
    visible: torch.Tensor  # [N] bool
    radii: torch.Tensor  # [N] float pixels, 0 where invisible
    ambiguous: torch.Tensor  # [H, W] bool: a discrete decision (1/255, 0.99, T cut, depth clamp) is near its threshold
    stopped: torch.Tensor  # [H, W] bool: the pixel ended early on the T < 1e-4 rule
    median_depth: torch.Tensor | None = None  # [H, W] depth where T first drops below `level` (0: never)
    median_ambiguous: torch.Tensor | None = None  # [H, W] bool: some T is near `level` (the crossing could flip)
    depth2: torch.Tensor | None = None  # [H, W] sum_i w_i z_i² (the depth-distortion moment)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """[N, 4] (w, x, y, z), any norm -> [N, 3, 3] rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1)
    return R.reshape(-1, 3, 3)


def project_reference(camera: Camera, means, quats, scales, opacities, near: float = 0.2):
    """Per-surfel screen quantities in float64 torch (same definitions as ``polgs.raster.project``)."""
    dt = means.dtype
    Rc = torch.as_tensor(camera.w2c[:3, :3], dtype=dt)
    tc = torch.as_tensor(camera.w2c[:3, 3], dtype=dt)
    fx, fy, cx, cy = (float(camera.K[0, 0]), float(camera.K[1, 1]), float(camera.K[0, 2]), float(camera.K[1, 2]))
    W, H = camera.width, camera.height

    Rs = quat_to_rotmat(quats)
    p = means @ Rc.T + tc  # [N, 3] camera space
    z = p[:, 2]
    in_front = z > near
    z_s = torch.where(in_front, z, torch.ones_like(z))
    tu = (Rs[:, :, 0] * scales[:, 0:1]) @ Rc.T
    tv = (Rs[:, :, 1] * scales[:, 1:2]) @ Rc.T
    n_w = Rs[:, :, 2]
    n_c = n_w @ Rc.T

    # camera-facing flip and grazing cull (cosine between the normal and the ray to the centre)
    p_s = torch.stack([p[:, 0], p[:, 1], z_s], -1)
    cosv = (n_c * p_s).sum(-1) / p_s.norm(dim=-1)
    flip = torch.where(cosv > 0, -torch.ones_like(cosv), torch.ones_like(cosv))
    n_c = n_c * flip[:, None]
    n_w = n_w * flip[:, None]
    not_grazing = cosv.abs() >= GRAZING_COS

    # EWA Jacobian with the 1.3x frustum clamp of the projected centre (image extent +-15%)
    lo_x, hi_x = (-0.15 * W - cx) / fx, (1.15 * W - cx) / fx
    lo_y, hi_y = (-0.15 * H - cy) / fy, (1.15 * H - cy) / fy
    xn = torch.clamp(p[:, 0] / z_s, lo_x, hi_x)
    yn = torch.clamp(p[:, 1] / z_s, lo_y, hi_y)

    def J(t):
        return torch.stack([fx / z_s * (t[:, 0] - xn * t[:, 2]), fy / z_s * (t[:, 1] - yn * t[:, 2])], -1)

    a, b = J(tu), J(tv)
    cxx = a[:, 0] ** 2 + b[:, 0] ** 2 + LOWPASS
    cxy = a[:, 0] * a[:, 1] + b[:, 0] * b[:, 1]
    cyy = a[:, 1] ** 2 + b[:, 1] ** 2 + LOWPASS
    det = cxx * cyy - cxy * cxy
    conic = torch.stack([cyy / det, -cxy / det, cxx / det], -1)
    xy = torch.stack([fx * p[:, 0] / z_s + cx, fy * p[:, 1] / z_s + cy], -1)

    np_ = (n_c * p_s).sum(-1)
    np_s = torch.where(np_.abs() > 0, np_, -torch.ones_like(np_))
    plane = n_c / np_s[:, None]  # inverse depth along r = (x', y', 1) is plane . r
    qmin = 1.0 / (DEPTH_RATIO_MAX * z_s)

    with torch.no_grad():
        mid = 0.5 * (cxx + cyy)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        op = opacities.detach()
        ln = torch.log(torch.clamp(op * 255.0, min=1.0))
        radius = torch.sqrt(2.0 * ln * lam)
        # on screen: the radius box holds a pixel centre (integer index coordinates 0..W-1)
        on = (xy[:, 0] + radius >= 0) & (xy[:, 0] - radius <= W - 1) & \
             (xy[:, 1] + radius >= 0) & (xy[:, 1] - radius <= H - 1)
        visible = in_front & not_grazing & (op >= ALPHA_MIN) & on
        radius = torch.where(visible, radius, torch.zeros_like(radius))
    return dict(xy=xy, conic=conic, opacity=opacities, plane=plane, qmin=qmin, normal=n_w, depth=z,
                visible=visible, radii=radius, fx=fx, fy=fy, cx=cx, cy=cy)


def render_reference(camera: Camera, means, quats, scales, opacities, features, background=None,
                     near: float = 0.2, band: float = 2e-3, level: float = 0.5) -> ReferenceOutput:
    """Dense float64 rendering; all inputs torch tensors ([N,3], [N,4], [N,2], [N], [N,C]). ``level``: the
    transmittance whose first crossing gives ``median_depth`` (0.5: the median depth).

    ``band`` is the relative width of the tolerance band around each discrete threshold used to build
    the ``ambiguous`` pixel mask (tests zero their cotangents there instead of loosening tolerances).
    """
    dt = torch.float64
    N, C = features.shape
    W, H = camera.width, camera.height
    pr = project_reference(camera, means, quats, scales, opacities, near)
    order = torch.argsort(pr["depth"].detach(), stable=True)
    v, u = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    rx = (u - pr["cx"]) / pr["fx"]
    ry = (v - pr["cy"]) / pr["fy"]

    T = torch.ones(H, W, dtype=dt)
    done = torch.zeros(H, W, dtype=torch.bool)
    amb = torch.zeros(H, W, dtype=torch.bool)
    F = torch.zeros(H, W, C, dtype=dt)
    D = torch.zeros(H, W, dtype=dt)
    D2 = torch.zeros(H, W, dtype=dt)
    Nrm = torch.zeros(H, W, 3, dtype=dt)
    MD = torch.zeros(H, W, dtype=dt)
    crossed = torch.zeros(H, W, dtype=torch.bool)
    amb_md = torch.zeros(H, W, dtype=torch.bool)
    for i in order.tolist():
        if not bool(pr["visible"][i]):
            continue
        x, y = pr["xy"][i]
        ca, cb, cc = pr["conic"][i]
        dx, dy = x - u, y - v
        power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
        oG = pr["opacity"][i] * torch.exp(power)
        alpha = torch.clamp(oG, max=ALPHA_MAX)
        ok = (power <= 0) & (alpha >= ALPHA_MIN) & ~done
        test_T = T * (1 - alpha)
        with torch.no_grad():
            live = ~done
            amb |= live & ((oG - ALPHA_MIN).abs() < band * ALPHA_MIN)
            amb |= live & ((oG - ALPHA_MAX).abs() < band * ALPHA_MAX)
            amb |= ok & ((test_T - T_MIN).abs() < band * T_MIN)
        stop = ok & (test_T < T_MIN)
        done = done | stop
        ok = ok & ~stop
        w = alpha * T
        inv = pr["plane"][i, 0] * rx + pr["plane"][i, 1] * ry + pr["plane"][i, 2]
        with torch.no_grad():
            amb |= ok & ((inv - pr["qmin"][i]).abs() < band * pr["qmin"][i])
        depth = 1.0 / torch.maximum(inv, pr["qmin"][i])
        wk = torch.where(ok, w, torch.zeros_like(w))
        F = F + wk[..., None] * features[i]
        D = D + wk * depth
        D2 = D2 + wk * depth * depth
        Nrm = Nrm + wk[..., None] * pr["normal"][i]
        with torch.no_grad():
            cross = ok & ~crossed & (test_T < level)
            MD = torch.where(cross, depth.detach(), MD)
            crossed |= cross
            amb_md |= ok & ((test_T - level).abs() < band * level)
        T = torch.where(ok, test_T, T)
    if background is not None:
        bg = torch.as_tensor(np.asarray(background, dtype=np.float64), dtype=dt).reshape(C)
        F = F + T[..., None] * bg
    return ReferenceOutput(F, 1 - T, D, Nrm, pr["visible"], pr["radii"], amb, done, MD, amb | amb_md, D2)


def render_reference_tiled(camera: Camera, means, quats, scales, opacities, features, tile: int = 8,
                           batch: int = 64):
    """The same image computed tile by tile (8x8) in torch: the 'dense torch tiled rasterizer' used as
    the speed baseline in ``bench/raster.py``. Vectorized over (batches of 64 tiles x tile pixels x
    surfels in the padded tile lists) with a cumulative product for transmittance; honours 1/255 and 0.99 but, like most torch
    implementations, not the early T < 1e-4 stop (it is a baseline for speed, not for exactness)."""
    dt = means.dtype
    N, C = features.shape
    W, H = camera.width, camera.height
    pr = project_reference(camera, means, quats, scales, opacities)
    order = torch.argsort(pr["depth"].detach(), stable=True)
    vis = pr["visible"][order]
    order = order[vis]
    xy, conic, op = pr["xy"][order], pr["conic"][order], pr["opacity"][order]
    plane, qmin, nrm, feat = pr["plane"][order], pr["qmin"][order], pr["normal"][order], features[order]
    rad = pr["radii"][order]
    # one packed [Nv, 12 + C] tensor so each tile does a single index op (and autograd a single
    # index backward) instead of one per quantity
    P = torch.cat([xy, conic, op[:, None], plane, qmin[:, None], nrm, feat], 1)
    ntx, nty = (W + tile - 1) // tile, (H + tile - 1) // tile
    lists = []
    with torch.no_grad():
        for ty in range(nty):
            for tx in range(ntx):
                x0, y0 = tx * tile, ty * tile
                x1, y1 = x0 + tile - 1, y0 + tile - 1
                lists.append(((xy[:, 0] + rad >= x0) & (xy[:, 0] - rad <= x1) &
                              (xy[:, 1] + rad >= y0) & (xy[:, 1] - rad <= y1)).nonzero()[:, 0])
    lv, lu = torch.meshgrid(torch.arange(tile, dtype=dt), torch.arange(tile, dtype=dt), indexing="ij")
    lu, lv = lu.reshape(1, -1, 1), lv.reshape(1, -1, 1)
    tiles = []
    for b0 in range(0, len(lists), batch):  # batches of tiles, lists padded to the longest one
        ls = lists[b0:b0 + batch]
        S = max(1, max(len(x) for x in ls))
        idx = torch.zeros(len(ls), S, dtype=torch.long)
        valid = torch.zeros(len(ls), S, dtype=torch.bool)
        for j, x in enumerate(ls):
            idx[j, :len(x)] = x
            valid[j, :len(x)] = True
        t = torch.arange(b0, b0 + len(ls))
        u = lu + (t % ntx * tile).to(dt).reshape(-1, 1, 1)  # [B, 64, 1]
        v = lv + (t // ntx * tile).to(dt).reshape(-1, 1, 1)
        q = P[idx]  # [B, S, 12 + C]
        dx, dy = q[None, :, :, 0].squeeze(0)[:, None, :] - u, q[:, None, :, 1] - v
        power = -0.5 * (q[:, None, :, 2] * dx * dx + q[:, None, :, 4] * dy * dy) - q[:, None, :, 3] * dx * dy
        alpha = torch.clamp(q[:, None, :, 5] * torch.exp(power), max=ALPHA_MAX)
        alpha = torch.where((alpha >= ALPHA_MIN) & (power <= 0) & valid[:, None, :], alpha, torch.zeros_like(alpha))
        Tm = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1 - alpha[..., :-1]], -1), -1)
        w = alpha * Tm  # [B, 64, S]
        rx = (u - pr["cx"]) / pr["fx"]
        ry = (v - pr["cy"]) / pr["fy"]
        inv = q[:, None, :, 6] * rx + q[:, None, :, 7] * ry + q[:, None, :, 8]
        depth = 1.0 / torch.maximum(inv, q[:, None, :, 9])
        tiles.append(torch.cat([w @ q[..., 13:], w.sum(-1, keepdim=True), (w * depth).sum(-1, keepdim=True),
                                w @ q[..., 10:13]], -1))
    img = torch.cat(tiles).reshape(nty, ntx, tile, tile, C + 5).permute(0, 2, 1, 3, 4)
    img = img.reshape(nty * tile, ntx * tile, C + 5)[:H, :W]
    out_f, out_a, out_d, out_n = img[..., :C], img[..., C], img[..., C + 1], img[..., C + 2:]
    return out_f, out_a, out_d, out_n
