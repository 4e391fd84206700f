"""Differentiable Gaussian-surfel tile rasterizer (Dr.Jit; LLVM on the CPU, CUDA on a GPU).

Stages (public, separately tested, gsplat style) and the chain that uses them::

    cam  = camera_params(camera)                                  # opaque Dr.Jit scalars
    proj = project(cam, means, quats, scales, opacities)          # plain Dr.Jit AD
    bins = bin_tiles(proj, cam)                                   # tiles, depth order
    out  = rasterize(proj, bins, cam, features, background)       # dr.CustomOp (fwd + bwd)
    out  = render(camera, means, quats, scales, opacities, features, background=None)  # all of it

Contract of :func:`render` (the solver is written against it)
------------------------------------------------------------
Inputs (N surfels, C >= 0 feature channels, N may be 0)::

    means      Array3f [N]     world-space centres
    quats      Array4f [N]     rotation quaternions (w, x, y, z), any non-zero norm (normalized here)
    scales     Array2f [N]     the two in-plane standard deviations, positive, already activated
    opacities  Float   [N]     already in [0, 1]
    features   TensorXf [N, C] anything to alpha-blend (colours, SH-evaluated radiance, ...)
    background None or C floats, added as T_final * background to ``features`` only

Outputs (``RenderOutput``), every field differentiable w.r.t. every input through Dr.Jit AD::

    features  TensorXf [H, W, C]  sum_i w_i f_i + T_final * background
    alpha     TensorXf [H, W]     1 - T_final = sum_i w_i
    depth     TensorXf [H, W]     sum_i w_i z_i(pixel): NOT normalized by alpha (divide by
                                  max(alpha, eps) for the expected surface depth, see
                                  ``RenderOutput.normalized_depth``). z_i(pixel) is the camera z of
                                  the pixel ray's intersection with surfel i's plane.
    normal    TensorXf [H, W, 3]  sum_i w_i n_i, WORLD-space unit normals flipped to face the camera;
                                  NOT normalized (neither by alpha nor to unit length)
    meta      RenderMeta          radii [N] (Float pixels, 0 = culled), visible [N] (Bool),
                                  ``mean2d_grad_norm()`` after dr.backward (densification statistic)
    depth2    TensorXf [H, W]     sum_i w_i z_i(pixel)², only with render(..., depth2=True) (None
                                  otherwise): with alpha and depth it gives the depth distortion
                                  sum_ij w_i w_j (z_i - z_j)² / 2 = alpha depth2 - depth²

with w_i = alpha_i * T_i, T_i = prod_{j<i} (1 - alpha_j) over the surfels that contributed to the
pixel, front to back by centre depth.

Definitions (following Gaussian Surfels' CUDA rasterizer; departures are marked *)
--------------------------------------------------------------------------------
- Rotation R from the normalized quaternion; tangent axes R[:,0]*s0, R[:,1]*s1; normal R[:,2].
- 2D covariance: 3DGS EWA projection of the flat (rank-2) covariance, J = d(pixel)/d(camera point)
  at the centre, whose x/z and y/z are clamped to the image extent +-15% (3DGS's 1.3 tan(fov)
  clamp, *generalized to off-centre principal points), plus the 0.3 px^2 low-pass dilation.
- Pixel (u, v) is evaluated at continuous index coordinates (u, v) (its centre, camera.py's
  convention); G = exp(-0.5 d^T conic d), d = centre - pixel.
- alpha = min(0.99, opacity * G); skipped if alpha < 1/255; a pixel stops before the surfel that
  would bring T below 1e-4 (that surfel is not blended). d alpha / d(opacity*G) is 0 where the 0.99
  clamp is active (*3DGS passes the gradient through the clamp).
- Depth order: by camera z of the centre, stable by index.
- Near plane: z <= 0.2 culls (as Gaussian Surfels). Grazing: |cos(normal, ray to centre)| < 0.01
  culls (Gaussian Surfels' grazing test).
- *Back faces are not culled: the normal is flipped to face the camera (two-sided surfels).
  Gaussian Surfels culls surfels whose normal faces away.
- *Per-pixel depth is the exact ray/plane intersection: inverse depth is affine in the normalized
  ray r = ((u-cx)/fx, (v-cy)/fy, 1), 1/z = m . r with m = n_c / (n_c . p_c), clamped so the depth is
  at most 5x the centre depth (near-grazing rays). Gaussian Surfels linearizes the same
  intersection around the centre (local homography).
- *Screen radius: the ellipse where opacity * G = 1/255 (sqrt(2 ln(255 o) lambda_max)) instead of
  3 sigma, so tile lists hold every pixel with alpha >= 1/255 and nothing the 1/255 test drops.
- Densification statistic: ``meta.mean2d_grad_norm()`` is |dL/d(xy)| with the pixel gradient
  scaled by (W/2, H/2), i.e. the gradient w.r.t. NDC-like coordinates that 3DGS / Gaussian Surfels
  accumulate (their "viewspace_points.grad[:, :2]" norm), so their threshold (1e-4 in PolGS) carries
  over. It holds the rasterizer's contribution only (not gradients that reach xy another way).

Sizes and camera values are passed with ``dr.opaque``, so a new camera or N does not recompile
(the backward's gradient buffer grows in buckets of 2^k / 1.5*2^k rows on LLVM, so N crossing a
bucket compiles once). Keep parameters as Dr.Jit-owned arrays: arrays wrapping numpy memory can be
unaligned, and Dr.Jit compiles alignment-specialized kernel variants for them.
NaN/inf inputs raise ValueError (unless ``render(..., check_finite=False)``); forward-mode AD (dr.forward)
through the rasterizer is not implemented (reverse mode only). ``render(..., near=0.2)`` sets the near
plane (world units);
A tile lists a surfel only where its cut-off ellipse meets the tile (:func:`bin_tiles`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from .. import backend as _b
from ..camera import Camera
from ._binning import Bins, bin_tiles
from ._project import LOWPASS, CameraParams, Projected, camera_params, project, tile_layout

__all__ = ["render", "project", "bin_tiles", "rasterize", "camera_params", "RenderOutput", "RenderMeta",
           "Projected", "Bins", "CameraParams", "tile_layout"]


@dataclass
class RenderMeta:
    """Per-surfel side outputs of one render."""

    radii: object  # Float [N] screen radius in pixels (0 where culled)
    visible: object  # Bool [N]
    width: int
    height: int
    n_entries: int = 0  # number of (tile, surfel) pairs
    projected: Projected | None = None
    bins: Bins | None = None
    cam: CameraParams | None = None
    _xy_grad: object = field(default=None, repr=False)

    def _add_xy_grad(self, g) -> None:
        self._xy_grad = g if self._xy_grad is None else self._xy_grad + g

    def mean2d_grad(self):
        """Array2f [N]: dL/d(projected centre) in pixel units, filled by dr.backward (zeros before)."""
        m = _b.ad()
        if self._xy_grad is None:
            return dr.zeros(m.Array2f, dr.width(self.radii))
        return self._xy_grad

    def mean2d_grad_norm(self, image_size: tuple[int, int] | None = None):
        """Float [N]: |dL/d xy| in 3DGS's NDC-scaled units (pixel gradient times (W/2, H/2)). image_size:
        the (W, H) of those units (None: this render's; a render of a window of a larger image, as
        `polgs fit --render-crop` makes, passes the whole image's, so the statistic does not depend on the window)."""
        W, H = (self.width, self.height) if image_size is None else image_size
        g = self.mean2d_grad()
        gx, gy = g.x * (0.5 * W), g.y * (0.5 * H)
        return dr.sqrt(gx * gx + gy * gy)


@dataclass
class RenderOutput:
    features: object  # TensorXf [H, W, C]
    alpha: object  # TensorXf [H, W]
    depth: object  # TensorXf [H, W], alpha-weighted sum (not normalized)
    normal: object  # TensorXf [H, W, 3], alpha-weighted sum of world normals (not normalized)
    meta: RenderMeta
    depth2: object = None  # TensorXf [H, W], sum w_i d_i² (render(..., depth2=True) only)

    def normalized_depth(self, eps: float = 1e-6):
        """depth / max(alpha, eps) (expected depth of the visible surface)."""
        return self.depth / dr.maximum(self.alpha, eps)

    def median_depth(self, level: float = 0.5):
        """TensorXf [H, W], no gradient: the depth at which the transmittance first drops below `level`
        (2DGS's median depth; 0 where alpha never reaches 1 - level). For meshing: unlike the expected
        depth it is not pulled behind the surface by what a semi-transparent front lets through."""
        return self.surface_probe(level)[0]

    def surface_probe(self, level: float = 0.5):
        """(median depth, first-hit opacity, first-hit depth), TensorXf [H, W] each, no gradient:
        `median_depth`, and the opacity and depth of the first surfel each ray meets (0 where none
        contributes; for the depth-bias diagnostics of `polgs eval`)."""
        from ._kernels import pack, per_entry, surface_probe_kernel

        m = _b.ad()
        meta, W, H = self.meta, self.meta.width, self.meta.height
        P, bins = meta.projected, meta.bins
        if P is None or bins is None or meta.cam is None or bins.n_entries == 0:
            return tuple(dr.zeros(m.TensorXf, (H, W)) for _ in range(3))
        with dr.suspend_grad():
            G, _ = pack(P.xy, P.conic, P.opacity, P.plane, P.qmin, P.normal, m.Float(0.0), 0, bins.rank_of)
            probes = surface_probe_kernel(per_entry(G, bins.ids), bins, meta.cam, level)
        return tuple(m.TensorXf(x, (H, W)) for x in probes)


def _check_finite(name, arr) -> None:
    if dr.width(arr) == 0:
        return
    comps = [arr] if dr.depth_v(arr) == 1 else [arr[i] for i in range(len(arr))]
    ok = None
    for c in comps:
        f = dr.isfinite(dr.detach(c))
        ok = f if ok is None else ok & f
    if ok is not None and dr.width(ok) > 0 and not bool(dr.all(ok)):
        raise ValueError(f"polgs.raster.render: {name} contains NaN or inf")


def _validate(means, quats, scales, opacities, features, finite: bool = True):
    """(N, C) after the type and size checks (host side), and with `finite` the one-sync test that no value
    is NaN or inf and no quaternion zero (ValueError naming the input)."""
    m = _b.ad()
    N = dr.width(opacities)
    for name, a, t in (("means", means, m.Array3f), ("quats", quats, m.Array4f), ("scales", scales, m.Array2f),
                       ("opacities", opacities, m.Float)):
        if not isinstance(a, t):
            raise TypeError(f"polgs.raster.render: {name} must be {t.__name__}, got {type(a).__name__}")
        if dr.width(a) != N and N > 0:
            raise ValueError(f"polgs.raster.render: {name} has {dr.width(a)} entries, opacities has {N}")
    if not isinstance(features, m.TensorXf) or features.ndim != 2 or features.shape[0] != N:
        shape = getattr(features, "shape", None)
        raise ValueError(f"polgs.raster.render: features must be TensorXf [N={N}, C], got {type(features).__name__} {shape}")
    if not finite:
        return N, features.shape[1]
    # one combined check (one host sync) on the common path; name the culprit only on failure
    per_surfel = (means, quats, scales, opacities)
    nonzero_q = dr.squared_norm(dr.detach(quats)) > 0 if N > 0 else None
    if N > 0:
        ok = nonzero_q
        for a in per_surfel:
            for c in ([a] if dr.depth_v(a) == 1 else [a[i] for i in range(len(a))]):
                ok = ok & dr.isfinite(dr.detach(c))
        fine = dr.all(ok)
        if dr.width(features.array) > 0:
            fine = fine & dr.all(dr.isfinite(dr.detach(features.array)))
        if bool(fine):
            return N, features.shape[1]
        for name, a in zip(("means", "quats", "scales", "opacities"), per_surfel):
            _check_finite(name, a)
    _check_finite("features", features.array)
    if N > 0 and not bool(dr.all(nonzero_q)):
        raise ValueError("polgs.raster.render: quats contains a zero quaternion")
    return N, features.shape[1]


class _Sink:
    """Opaque holder (not a dataclass, so dr.custom passes it through untouched) through which the
    CustomOp's backward reports the screen-space gradient to the RenderMeta."""

    def __init__(self, meta):
        self.meta = meta

    def _add_xy_grad(self, g):
        if self.meta is not None:
            self.meta._add_xy_grad(g)


def rasterize(proj: Projected, bins: Bins, cam: CameraParams, features, background=None,
              meta: RenderMeta | None = None, depth2: bool = False):
    """Composite the binned surfels (dr.CustomOp). Returns TensorXf (features [H,W,C], alpha [H,W],
    depth [H,W], normal [H,W,3]) and with `depth2` also sum w_i d_i² [H,W] (the second depth moment of
    the depth-distortion loss, differentiable like the depth); see the module docstring."""
    from ._kernels import RasterOp

    m = _b.ad()
    W, H = cam.width, cam.height
    C = features.shape[1]
    bg_np = np.zeros(C) if background is None else np.asarray(background, dtype=np.float64).reshape(-1)
    if bg_np.size != C:
        raise ValueError(f"polgs.raster: background has {bg_np.size} values, features have C={C}")
    if not np.isfinite(bg_np).all():
        raise ValueError("polgs.raster: background contains NaN or inf")
    bg = [dr.opaque(m.Float, float(v)) for v in bg_np]
    N = dr.width(proj.opacity)
    if N == 0 or bins.n_entries == 0:
        fill = np.broadcast_to(bg_np.astype(np.float32), (H, W, C)).copy()
        feats = m.TensorXf(fill) if C > 0 else dr.zeros(m.TensorXf, (H, W, 0))
        out = [feats, dr.zeros(m.TensorXf, (H, W)), dr.zeros(m.TensorXf, (H, W)), dr.zeros(m.TensorXf, (H, W, 3))]
        if depth2:
            out.append(dr.zeros(m.TensorXf, (H, W)))
        if N > 0:
            # keep every output connected to every input (with zero derivative), so dr.backward works
            # on a view where nothing is visible
            z = dr.sum(proj.xy.x + proj.xy.y + proj.conic.x + proj.conic.y + proj.conic.z + proj.opacity +
                       proj.plane.x + proj.plane.y + proj.plane.z + proj.qmin +
                       proj.normal.x + proj.normal.y + proj.normal.z)
            if C > 0:
                z = z + dr.sum(features.array)
            z = z * dr.opaque(m.Float, 0.0)  # opaque: a literal 0 would be folded away with the edge
            out = [o + z for o in out]
        return tuple(out)
    f, a, d, n, *d2 = dr.custom(RasterOp, proj.xy, proj.conic, proj.opacity, proj.plane, proj.qmin, proj.normal,
                                features.array, C, bins, cam, bg, _Sink(meta), depth2)
    ft = m.TensorXf(f, (H, W, C)) if C > 0 else dr.zeros(m.TensorXf, (H, W, 0))
    return (ft, m.TensorXf(a, (H, W)), m.TensorXf(d, (H, W)), m.TensorXf(n, (H, W, 3))) + \
        tuple(m.TensorXf(x, (H, W)) for x in d2)


def render(camera: Camera, means, quats, scales, opacities, features, background=None,
           near: float = 0.2, lowpass: float = LOWPASS, depth2: bool = False,
           antialiased: bool = False, dilation: str = "add", check_finite: bool = True) -> RenderOutput:
    """Render N Gaussian surfels into ``camera``; see the module docstring for the full contract.
    check_finite=False leaves out the NaN/inf test of the inputs (a host sync: the device is waited for
    before projection) for a caller that guards its values itself (polgs.fit: a non-finite loss stops
    training before any update)."""
    m = _b.ad()
    N, C = _validate(means, quats, scales, opacities, features, check_finite)
    cam = camera_params(camera, near)
    if N == 0:
        meta = RenderMeta(radii=m.Float(), visible=m.Bool(), width=cam.width, height=cam.height)
        empty = Projected(*(None,) * 9)
        empty.opacity = m.Float()
        ntx, nty, _, _ = cam.layout.counts(cam.width, cam.height)
        none = Bins(m.UInt32(), m.UInt32(), m.UInt32(), m.UInt32(), m.UInt32(), ntx, nty, 0, cam.layout)
        f, a, d, n, *d2 = rasterize(empty, none, cam, features, background, meta, depth2)
        return RenderOutput(f, a, d, n, meta, *d2)
    proj = project(cam, means, quats, scales, opacities, lowpass, antialiased, dilation)
    # evaluate once: binning, packing and the AD graph all read these
    dr.eval(proj.xy, proj.conic, proj.opacity, proj.plane, proj.qmin, proj.normal, proj.depth, proj.radius,
            proj.visible)
    bins = bin_tiles(proj, cam)
    meta = RenderMeta(radii=proj.radius, visible=proj.visible, width=cam.width, height=cam.height,
                      n_entries=bins.n_entries, projected=proj, bins=bins, cam=cam)
    f, a, d, n, *d2 = rasterize(proj, bins, cam, features, background, meta, depth2)
    return RenderOutput(f, a, d, n, meta, *d2)
