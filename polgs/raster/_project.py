"""Differentiable per-surfel preprocess (plain Dr.Jit AD): world -> camera -> screen."""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr

from .. import backend as _b
from ..camera import Camera

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
LOWPASS = 0.3
GRAZING_COS = 0.01
DEPTH_RATIO_MAX = 5.0


@dataclass
class CameraParams:
    """Every camera value as an opaque Dr.Jit scalar, so a new camera never recompiles a kernel."""

    fx: object
    fy: object
    cx: object
    cy: object
    R: list  # 3x3 nested list of opaque Floats (world -> camera rotation)
    t: list  # 3 opaque Floats
    width: int  # Python ints for host-side sizing only
    height: int
    W: object  # opaque UInt32
    H: object
    ntx: object  # opaque UInt32: tiles per row
    lim: tuple  # opaque (lo_x, hi_x, lo_y, hi_y) for the EWA frustum clamp
    near: object
    layout: "TileLayout"  # the backend's tile layout (Python: it shapes the kernels)
    ngx: object  # opaque UInt32: tile groups per row


@dataclass(frozen=True)
class TileLayout:
    """How pixels are cut into tiles and tiles into SIMD lanes (docs/raster.md "Tile layout").

    ``tile``: pixels per tile side (a power of 2); every tile has its own depth-sorted surfel list.
    ``group``: tiles per side of a group; tile ids run row-major inside a group of group x group tiles
    and groups run row-major over the image, so consecutive ids (one SIMD packet of lanes) cover a
    square patch of the image. group = 1 is plain row-major numbering.
    ``k_fwd`` / ``k_bwd``: pixels each lane walks in the forward / backward pass (tile * tile / k lanes
    per tile)."""

    tile: int
    group: int
    k_fwd: int
    k_bwd: int

    def __str__(self) -> str:
        """'tile/group/k_fwd/k_bwd', the notation :meth:`parse` reads (bench/ --layout)."""
        return f"{self.tile}/{self.group}/{self.k_fwd}/{self.k_bwd}"

    @classmethod
    def parse(cls, text: str) -> "TileLayout":
        """A layout from 'T/G/KF/KB' (tile, group, pixels per lane forward / backward); ValueError naming
        what is wrong otherwise."""
        try:
            t, g, kf, kb = (int(v) for v in text.split("/"))
        except ValueError:
            raise ValueError(f"{text!r}: expected T/G/KF/KB (e.g. 4/4/16/16)") from None
        if t < 1 or t & (t - 1) or g < 1 or kf < 1 or kb < 1 or t * t % kf or t * t % kb:
            raise ValueError(f"{text!r}: the tile size must be a power of 2, the group >= 1 and each K divide tile²")
        return cls(t, g, kf, kb)

    def groups(self, ntx: int, nty: int) -> tuple[int, int]:
        """(groups per row, groups per column) of ntx x nty tiles."""
        return -(-ntx // self.group), -(-nty // self.group)

    def counts(self, width: int, height: int) -> tuple[int, int, int, int]:
        """(tiles per row, tiles per column, groups per row, groups per column) of a width x height image."""
        ntx, nty = -(-width // self.tile), -(-height // self.tile)
        return (ntx, nty, *self.groups(ntx, nty))

    def n_slots_of(self, ntx: int, nty: int) -> int:
        """Tile ids in use for ntx x nty tiles: whole groups, so the last ones may lie (partly) outside
        the image."""
        ngx, ngy = self.groups(ntx, nty)
        return ngx * ngy * self.group * self.group

    def tile_id(self, tx, ty, ngx):
        """Id of tile (tx, ty) (ints or Dr.Jit UInt32 arrays; ngx = groups per row)."""
        g = self.group
        if g == 1:
            return ty * ngx + tx
        return ((ty // g) * ngx + tx // g) * (g * g) + (ty % g) * g + tx % g

    def tile_xy(self, t, ngx):
        """Inverse of :meth:`tile_id`: (tx, ty) of tile id t."""
        g = self.group
        if g == 1:
            return t % ngx, t // ngx
        grp, sub = t // (g * g), t % (g * g)
        return (grp % ngx) * g + sub % g, (grp // ngx) * g + sub // g


# LLVM: 4x4 tiles in 4x4 groups; how many of a tile's 16 pixels one lane walks depends on the packet width.
# 16-lane (AVX-512) packets: one lane of 16 pixels per tile, a packet = 4x4 tiles = a 16x16 patch (measured
# on an AVX-512 Xeon). 8-lane (AVX2) and narrower packets: four lanes of 4 pixels per tile, a packet = 2
# tiles (measured on an AVX2 EPYC: 0.87-0.91x the step of one lane per tile; 4-lane NEON by the rule, unmeasured).
# docs/raster.md "Tile layout".
# CUDA: 8x8 row-major tiles, one thread per pixel, 64 threads per tile (a warp = half a tile, in lockstep).
LLVM_WIDE = TileLayout(tile=4, group=4, k_fwd=16, k_bwd=16)  # packets of >= 16 lanes
LLVM_NARROW = TileLayout(tile=4, group=4, k_fwd=4, k_bwd=4)  # packets of <= 8 lanes
LAYOUTS = {"cuda": TileLayout(tile=8, group=1, k_fwd=1, k_bwd=1)}  # "llvm": set by tile_layout() on first use


def llvm_layout(width: int | None) -> TileLayout:
    """The LLVM tile layout for packets of `width` lanes (None, an unknown width: the wide layout)."""
    return LLVM_NARROW if width is not None and width <= 8 else LLVM_WIDE


def tile_layout() -> TileLayout:
    """The tile layout of the active backend (LLVM: for this CPU's packet width, polgs.llvm_target)."""
    b = _b.backend()
    if b not in LAYOUTS:
        from ..llvm_target import vector_width

        LAYOUTS[b] = llvm_layout(vector_width())
    return LAYOUTS[b]


def layout_named(text: str) -> TileLayout:
    """'default' (the active backend's layout) or a layout in TileLayout.parse's notation (ValueError)."""
    return tile_layout() if text == "default" else TileLayout.parse(text)


def camera_params(camera: Camera, near: float = 0.2) -> CameraParams:
    m = _b.ad()
    Fl, U = m.Float, m.UInt32
    K, w2c = camera.K, camera.w2c
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    W, H = int(camera.width), int(camera.height)
    layout = tile_layout()
    ntx, _, ngx, _ = layout.counts(W, H)
    o = lambda v: dr.opaque(Fl, float(v))  # noqa: E731
    lim = ((-0.15 * W - cx) / fx, (1.15 * W - cx) / fx, (-0.15 * H - cy) / fy, (1.15 * H - cy) / fy)
    return CameraParams(
        fx=o(fx), fy=o(fy), cx=o(cx), cy=o(cy),
        R=[[o(w2c[i, j]) for j in range(3)] for i in range(3)],
        t=[o(w2c[i, 3]) for i in range(3)],
        width=W, height=H, W=dr.opaque(U, W), H=dr.opaque(U, H),
        ntx=dr.opaque(U, ntx), lim=tuple(o(v) for v in lim), near=o(near), layout=layout, ngx=dr.opaque(U, ngx),
    )


@dataclass
class Projected:
    """Per-surfel screen-space quantities; all [N]. Differentiable fields carry Dr.Jit AD."""

    xy: object  # Array2f: projected centre, pixel-index coordinates (pixel (u,v) centre = (u, v))
    conic: object  # Array3f: (a, b, c) of the inverse 2D covariance [[a, b], [b, c]]
    opacity: object  # Float
    plane: object  # Array3f: m = n_c / (n_c . p_c); inverse depth along r=(x',y',1) is m . r
    qmin: object  # Float: lower bound on the inverse depth, 1 / (5 z_centre)
    normal: object  # Array3f: world-space unit normal, flipped to face the camera
    depth: object  # Float: camera z of the centre (sort key)
    radius: object  # Float (no AD): screen radius in pixels, 0 where invisible
    visible: object  # Bool


def _quat_to_rotmat(q):
    q = dr.normalize(q)
    w, x, y, z = q.x, q.y, q.z, q.w  # Array4f stores (w, x, y, z) in slots (x, y, z, w)
    c0 = (1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y))
    c1 = (2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x))
    c2 = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    return c0, c1, c2


def _rot(R, v):
    return tuple(R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2] for i in range(3))


def area_dilation(trace, det, lowpass):
    """The least d >= 0 with det(Σ + d I) = det + d trace + d² >= lowpass² for a 2x2 covariance of that trace
    and determinant: 0 where det >= lowpass², else the positive root (-trace + sqrt(trace² + 4 (lowpass² -
    det))) / 2, written as 2 c / (trace + sqrt(trace² + 4 c)) with c = lowpass² - det > 0 so it has no
    cancellation when trace² >> c (an edge-on line: d ~ c / trace). Continuous (0 at det = lowpass²),
    at most lowpass (det(Σ + lowpass I) >= lowpass²) and differentiable in Σ away from that boundary."""
    c = dr.maximum(lowpass * lowpass - det, 0.0)
    return 2.0 * c / (trace + dr.sqrt(trace * trace + 4.0 * c) + 1e-30)


def project(camera: Camera | CameraParams, means, quats, scales, opacities, lowpass: float = LOWPASS,
            antialiased: bool = False, dilation: str = "add") -> Projected:
    """World -> screen for every surfel (differentiable w.r.t. means, quats, scales, opacities).

    means Array3f [N], quats Array4f [N] (w,x,y,z; normalized here), scales Array2f [N] (>0),
    opacities Float [N] in [0,1]; lowpass: px² added to the projected covariance's diagonal (3DGS's
    dilation, 0.3; docs/raster.md "Definitions"); antialiased: scale each opacity by
    sqrt(det Σ / det(Σ + lowpass I)) so the dilation keeps the splat's integral instead of widening it
    (Mip-Splatting's 2D filter, gsplat's "antialiased" mode; docs/raster.md "Definitions"); dilation
    "area": instead of lowpass on the diagonal, the least d >= 0 with det(Σ + d I) >= lowpass², so a
    sub-pixel splat grows to the area of the 0.3 px² kernel but a splat of that area or more, an edge-on
    line included, keeps its own shape (`area_dilation`; docs/raster.md "Definitions").
    Returns :class:`Projected`.
    """
    m = _b.ad()
    cp = camera if isinstance(camera, CameraParams) else camera_params(camera)
    c0, c1, c2 = _quat_to_rotmat(quats)
    p = _rot(cp.R, (means.x, means.y, means.z))
    p = (p[0] + cp.t[0], p[1] + cp.t[1], p[2] + cp.t[2])
    z = p[2]
    in_front = z > cp.near
    zs = dr.select(in_front, z, 1.0)
    ps = (p[0], p[1], zs)
    tu = _rot(cp.R, tuple(c * scales.x for c in c0))
    tv = _rot(cp.R, tuple(c * scales.y for c in c1))
    nw = c2
    nc = _rot(cp.R, nw)

    pn = dr.sqrt(ps[0] * ps[0] + ps[1] * ps[1] + ps[2] * ps[2])
    npd = nc[0] * ps[0] + nc[1] * ps[1] + nc[2] * ps[2]
    cosv = npd / pn
    sgn = dr.select(cosv > 0, -1.0, 1.0)
    nc = tuple(sgn * c for c in nc)
    nw = tuple(sgn * c for c in nw)
    npd = sgn * npd
    not_grazing = dr.abs(cosv) >= GRAZING_COS

    inv_z = 1.0 / zs
    xn = dr.clip(p[0] * inv_z, cp.lim[0], cp.lim[1])
    yn = dr.clip(p[1] * inv_z, cp.lim[2], cp.lim[3])
    fxz, fyz = cp.fx * inv_z, cp.fy * inv_z
    ax, ay = fxz * (tu[0] - xn * tu[2]), fyz * (tu[1] - yn * tu[2])
    bx, by = fxz * (tv[0] - xn * tv[2]), fyz * (tv[1] - yn * tv[2])
    sxx, sxy, syy = ax * ax + bx * bx, ax * ay + bx * by, ay * ay + by * by
    if dilation == "add":
        d = lowpass
    elif dilation == "area":
        d = area_dilation(sxx + syy, sxx * syy - sxy * sxy, lowpass)
    else:
        raise ValueError(f"dilation must be 'add' or 'area', got {dilation!r}")
    cxx, cxy, cyy = sxx + d, sxy, syy + d
    det = cxx * cyy - cxy * cxy
    idet = 1.0 / det
    if antialiased:
        det0 = sxx * syy - sxy * sxy
        opacities = opacities * dr.sqrt(dr.clip(det0 * idet, 0.0, 1.0))
    conic = m.Array3f(cyy * idet, -cxy * idet, cxx * idet)
    xy = m.Array2f(cp.fx * p[0] * inv_z + cp.cx, cp.fy * p[1] * inv_z + cp.cy)

    npd_s = dr.select(npd != 0, npd, -1.0)
    inp = 1.0 / npd_s
    plane = m.Array3f(nc[0] * inp, nc[1] * inp, nc[2] * inp)
    qmin = inv_z * (1.0 / DEPTH_RATIO_MAX)

    # Screen radius (no derivative): the ellipse where opacity * G reaches 1/255, so no pixel with
    # alpha >= 1/255 lies outside it (tile lists are exact, not a 3-sigma truncation).
    cxx_d, cyy_d, det_d = dr.detach(cxx), dr.detach(cyy), dr.detach(det)
    mid = 0.5 * (cxx_d + cyy_d)
    lam = mid + dr.sqrt(dr.maximum(mid * mid - det_d, 0.1))
    op = dr.detach(opacities)
    ln = dr.log(dr.maximum(op * 255.0, 1.0))
    radius = dr.sqrt(2.0 * ln * lam)
    x_d, y_d = dr.detach(xy.x), dr.detach(xy.y)
    Wf, Hf = m.Float(cp.W) - 1.0, m.Float(cp.H) - 1.0
    on = (x_d + radius >= 0) & (x_d - radius <= Wf) & (y_d + radius >= 0) & (y_d - radius <= Hf)
    visible = dr.detach(in_front & not_grazing) & (op >= ALPHA_MIN) & on
    radius = dr.select(visible, radius, 0.0)
    return Projected(xy=xy, conic=conic, opacity=opacities, plane=plane, qmin=qmin,
                     normal=m.Array3f(*nw), depth=z, radius=radius, visible=visible)
