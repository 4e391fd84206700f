"""Learned environment cubemap of PolGS: seamless bilinear lookup, differentiable in Dr.Jit.

Why: PolGS models the specular radiance L_r as an environment map looked up along the reflected
view direction (3DGS-DR style). The official code uses a CUDA cube-map encoder (6 x 128^2 texels,
RGB, raw parameters uniform in [-5, 5], bilinear filtering with sample-level face wrapping,
sigmoid applied *after* interpolation, Adam lr 0.05). This module is the Dr.Jit equivalent.

Seams: each face is padded with a one-texel border copied from the neighbouring faces (the
nearest texel of the neighbour across the edge; the corner pad is the mean of the three texels
meeting at the cube corner). A plain 4-tap bilinear lookup inside the padded face is then
continuous across every edge and corner for *any* texel values: at an edge both faces blend the
same two texels with weight 1/2, at a corner all three faces give the mean of the three corner
texels. The padding is one gather over 6 (R+2)^2 texels from a precomputed index table (three
tables, averaged, for the corners), rebuilt on every lookup so gradients flow to the texels.
Plain `dr.gather` was chosen over `dr.Texture`: on LLVM textures are not hardware-accelerated
anyway, and the gather path differentiates w.r.t. both the texels and the direction (the
bilinear weights), which s0 needs (L_r depends on the normal through the reflected direction).

Cube faces: 0..5 = +X, -X, +Y, -Y, +Z, -Z with the OpenGL (s, t) table: for major axis m,
+X: (-z, -y), -X: (z, -y), +Y: (x, z), -Y: (x, -z), +Z: (x, -y), -Z: (-x, -y), divided by |m|.
Texel (row, col) of face f covers s in [-1 + 2col/R, -1 + 2(col+1)/R], t likewise with row.
Storage: one flat Float [6 * R * R * 3] of raw values, layout [face, row, col, channel].

Lat-long images: `from_latlong` / `to_latlong` read and write both layouts of polgs.latlong
(polgs's world-z-up layout, or Mitsuba's envmap layout with its `to_world` rotation).
"""

from __future__ import annotations

from typing import Literal

import drjit as dr
import numpy as np

from polgs._xp import array_module, is_drjit, xp
from polgs.activation import expit, inverse_sigmoid, sigmoid

Activation = Literal["sigmoid", "exp", "none"]


# ------------------------------------------------------------------------ direction <-> face/(s,t)
def dir_to_face_st(x, y, z):
    """Cube face index and face coordinates (s, t) in [-1, 1] of direction components x, y, z.

    Works on numpy arrays (face: int64) or Dr.Jit Floats (face: the matching UInt32). The one home of the
    face choice (docs/conventions.md, "Cube maps"): the major axis is the largest |component|, ties going
    to x over y over z; its sign picks the face, a zero component counting as positive, so the zero
    direction maps to face +X with (s, t) = (0, 0).
    """
    ops = xp(x, y, z)
    x, y, z = ops.asarray(x), ops.asarray(y), ops.asarray(z)
    ax, ay, az = ops.abs(x), ops.abs(y), ops.abs(z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    pos_x, pos_y, pos_z = x >= 0, y >= 0, z >= 0
    ma = ops.where(is_x, ax, ops.where(is_y, ay, az))
    inv = 1.0 / ops.maximum(ma, 1e-30)
    sc = ops.where(is_x, ops.where(pos_x, -z, z), ops.where(is_y, x, ops.where(pos_z, x, -x)))
    tc = ops.where(is_x, -y, ops.where(is_y, ops.where(pos_y, z, -z), -y))
    face_f = ops.where(
        is_x, ops.where(pos_x, 0.0, 1.0), ops.where(is_y, ops.where(pos_y, 2.0, 3.0), ops.where(pos_z, 4.0, 5.0))
    )
    if ops.is_dr:
        face = array_module(face_f).UInt32(face_f)
    else:
        face = face_f.astype(np.int64)
    return face, sc * inv, tc * inv


def face_st_to_dir(face, s, t):
    """Unnormalized direction (x, y, z) on the cube surface for face index and coordinates (s, t).

    s, t may lie outside [-1, 1] (points on the face plane beyond its edges); numpy or Dr.Jit.
    """
    ops = xp(s, t)
    s, t = ops.asarray(s), ops.asarray(t)
    one = s * 0.0 + 1.0
    f = [face == k for k in range(6)]
    x = ops.where(f[0], one, ops.where(f[1], -one, ops.where(f[5], -s, s)))
    y = ops.where(f[0] | f[1] | f[4] | f[5], -t, ops.where(f[2], one, -one))
    z = ops.where(f[0], -s, ops.where(f[1], s, ops.where(f[2], t, ops.where(f[3], -t, ops.where(f[4], one, -one)))))
    return x, y, z


def reflect(d, n):
    """Mirror reflection d - 2 (d.n) n of direction d about unit normal n.

    numpy arrays [..., 3] or Dr.Jit 3-vectors.
    """
    if is_drjit(d, n):
        return d - 2.0 * dr.dot(d, n) * n
    d = np.asarray(d, np.float64)
    n = np.asarray(n, np.float64)
    return d - 2.0 * np.sum(d * n, -1, keepdims=True) * n


# --------------------------------------------------------------------------------- padding tables
def texel_directions(resolution: int) -> np.ndarray:
    """Unit directions of all texel centres, [6, R, R, 3] float64 (layout face, row, col)."""
    R = resolution
    c = (np.arange(R) + 0.5) / R * 2.0 - 1.0
    t, s = np.meshgrid(c, c, indexing="ij")  # row -> t, col -> s
    out = np.empty((6, R, R, 3))
    for f in range(6):
        x, y, z = face_st_to_dir(np.full(s.shape, f), s, t)
        v = np.stack([x, y, z], -1)
        out[f] = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return out


def _st_to_texel(s, t, R):
    col = np.clip(np.floor((s + 1.0) * 0.5 * R), 0, R - 1).astype(np.int64)
    row = np.clip(np.floor((t + 1.0) * 0.5 * R), 0, R - 1).astype(np.int64)
    return row, col


def padding_tables(resolution: int) -> np.ndarray:
    """Source texel (flat index face*R*R + row*R + col) of each padded texel, [3, 6, R+2, R+2] int64.

    Interior and edge pads repeat one source three times; corner pads list the three texels that
    meet at the cube corner (the padded value is the mean of the three).
    """
    R = resolution
    P = R + 2
    idx = np.empty((3, 6, P, P), np.int64)
    cp = (np.arange(P) - 1 + 0.5) / R * 2.0 - 1.0  # padded centre coordinates, beyond +-1 at the pads
    tt, ss = np.meshgrid(cp, cp, indexing="ij")
    for f in range(6):
        x, y, z = face_st_to_dir(np.full(ss.shape, f), ss, tt)
        g, s2, t2 = dir_to_face_st(x, y, z)
        row, col = _st_to_texel(s2, t2, R)
        flat = g * R * R + row * R + col
        inside = (np.abs(ss) < 1) & (np.abs(tt) < 1)
        r_in, c_in = np.meshgrid(np.arange(P) - 1, np.arange(P) - 1, indexing="ij")
        flat = np.where(inside, f * R * R + np.clip(r_in, 0, R - 1) * R + np.clip(c_in, 0, R - 1), flat)
        idx[:, f] = flat
        for pr, pc in ((0, 0), (0, P - 1), (P - 1, 0), (P - 1, P - 1)):
            ir = 1 if pr == 0 else P - 2  # adjacent interior row / col
            ic = 1 if pc == 0 else P - 2
            idx[0, f, pr, pc] = flat[ir, ic]  # own corner texel
            idx[1, f, pr, pc] = flat[pr, ic]  # neighbour across the row edge
            idx[2, f, pr, pc] = flat[ir, pc]  # neighbour across the column edge
    return idx


# ------------------------------------------------------------------------------ the mip pyramid
def mip_resolutions(resolution: int) -> list[int]:
    """Face sizes of the pre-filtered pyramid: R, R/2, ... while the size halves exactly, down to 1."""
    out = [int(resolution)]
    while out[-1] % 2 == 0:
        out.append(out[-1] // 2)
    return out


def mip_child_tables(resolution: int) -> np.ndarray:
    """The four children (flat texel index of the size-R level) of each texel of the R/2 level, [4, 6 (R/2)^2].

    Texel (f, r, c) of the coarser level is the mean of (f, 2r + i, 2c + j), i, j in {0, 1}: a box filter
    that keeps the mean radiance of each face (docs/method.md, "Roughness").
    """
    R = int(resolution)
    if R % 2:
        raise ValueError(f"a mip level needs an even face size, got {R}")
    h = R // 2
    f, r, c = np.meshgrid(np.arange(6), np.arange(h), np.arange(h), indexing="ij")
    return np.stack([(f * R + 2 * r + i) * R + 2 * c + j for i in (0, 1) for j in (0, 1)]).reshape(4, -1)


def roughness_to_level(alpha, resolution: int, n_levels: int):
    """Continuous mip level of GGX roughness alpha for a cube map of face size `resolution`.

    A texel of level k spans 2^k (pi/2)/R radians; the reflected lobe of GGX roughness alpha is a few
    alpha wide with a long tail. k = log2(1 + 2 alpha R) matches the box pyramid to a Monte-Carlo GGX
    pre-filtered reference (tests/test_envmap_mip.py; docs/method.md, "Roughness"); the 1 + keeps the
    level (and its gradient) smooth down to alpha = 0, where it is the base map. numpy or Dr.Jit.
    """
    ops = xp(alpha)
    a = ops.maximum(ops.asarray(alpha), 0.0)
    lv = ops.log(1.0 + a * (2.0 * resolution)) * (1.0 / np.log(2.0))
    return ops.minimum(lv, float(n_levels - 1))


# ------------------------------------------------------------------------------- lat-long helpers
def _latlong_layout(convention, to_world):
    """(directions(height, width), lookup(img, dirs)) of one of polgs.latlong's two lat-long layouts."""
    from . import latlong

    if convention == "polgs":
        if to_world is not None:
            raise ValueError("to_world applies to the 'mitsuba' lat-long convention only")
        return (lambda h, w: latlong.latlong_directions(height=h, width=w),
                lambda img, d: latlong.latlong_lookup(img, d).astype(np.float64))
    if convention == "mitsuba":
        return (lambda h, w: latlong.mitsuba_latlong_directions(height=h, width=w, to_world=to_world),
                lambda img, d: latlong.mitsuba_latlong_lookup(img, d, to_world=to_world))
    raise ValueError(f"unknown lat-long convention {convention!r}")


# ---------------------------------------------------------------------------------- the activation
def initial_raw_range(activation: Activation) -> tuple[float, float]:
    """(lo, hi): a new cube map's raw texels are uniform in it. sigmoid: [-5, 5] (official); exp: radiance
    in [e^-2, 1]."""
    return (-2.0, 0.0) if activation == "exp" else (-5.0, 5.0)


def activate(raw, activation: Activation):
    """The cube map's activation of raw texel values, numpy or Dr.Jit: "exp" (HDR radiance), "sigmoid"
    (radiance in (0, 1), official) or "none"."""
    if activation == "none":
        return raw
    if is_drjit(raw):
        return dr.exp(raw) if activation == "exp" else sigmoid(raw)
    return np.exp(raw) if activation == "exp" else expit(raw)


def deactivate(values: np.ndarray, activation: Activation) -> np.ndarray:
    """Raw values whose activation is `values` (numpy), clipped to the activation's range first: [1e-4,
    1 - 1e-4] for the sigmoid, >= 1e-4 for exp."""
    if activation == "sigmoid":
        return inverse_sigmoid(values, 1e-4)
    return np.log(np.maximum(values, 1e-4)) if activation == "exp" else values


# ---------------------------------------------------------------------------------------- the map
class EnvironmentCubemap:
    """A learnable RGB cube map: `texels` (raw, AD leaf), seamless bilinear `lookup`, lat-long I/O.

    resolution: texels per face edge R (official 128). activation, applied after interpolation:
    "sigmoid" (official: radiance in (0, 1)), "exp" (HDR: any positive radiance, as real environments
    and the built-in scenes' skies, which reach 100; the physically based lobe needs it because R+ is
    only 0.04 at normal incidence) or "none". dtype: "float32" (training) or "float64" (reference tests).
    """

    def __init__(
        self,
        resolution: int = 128,
        activation: Activation = "sigmoid",
        texels: np.ndarray | None = None,  # raw values [6, R, R, 3]; None: random (see below)
        seed: int = 0,
        dtype: Literal["float32", "float64"] = "float32",
    ):
        from polgs import backend

        if resolution < 2:
            raise ValueError(f"cubemap resolution must be >= 2, got {resolution}")
        if activation not in ("sigmoid", "exp", "none"):
            raise ValueError(f"unknown activation {activation!r}")
        self.resolution = R = int(resolution)
        self.activation = activation
        m = backend.ad()
        self._m = m
        f64 = dtype == "float64"
        self._Float = m.Float64 if f64 else m.Float
        self._Vec = m.Array3f64 if f64 else m.Array3f
        if texels is None:
            lo, hi = initial_raw_range(activation)
            texels = np.random.default_rng(seed).uniform(lo, hi, size=(6, R, R, 3))
        texels = np.asarray(texels, np.float64)
        if texels.shape != (6, R, R, 3):
            raise ValueError(f"texels must be [6, {R}, {R}, 3], got {texels.shape}")
        self.texels = self._leaf(texels.reshape(-1))
        self._pad = self._pad_tables(R)
        self._pad_idx, self._pad_w, self._corner = self._pad
        self._mip = None  # pyramid tables, built on the first rough lookup

    def _pad_tables(self, R: int):
        """Gather tables of the seam border of one face size: (3 index tables, weights, corner mask)."""
        m = self._m
        tab = padding_tables(R).reshape(3, -1)
        ch = np.arange(3)
        # flat Float indices of the padded [6, R+2, R+2, 3] array, one table per corner source
        idx = [m.UInt32((3 * t[:, None] + ch[None]).reshape(-1).astype(np.uint32)) for t in tab]
        corner = (tab[0] != tab[1]).repeat(3)
        return idx, self._Float(np.where(corner, 1.0 / 3.0, 1.0)), m.Bool(corner)

    # -- construction from / export to images
    @classmethod
    def from_latlong(
        cls,
        img: np.ndarray,  # [H, W, 3] linear RGB
        resolution: int = 128,
        activation: Activation = "sigmoid",
        to_world: np.ndarray | None = None,
        dtype: Literal["float32", "float64"] = "float32",
        convention: Literal["polgs", "mitsuba"] = "polgs",
    ) -> "EnvironmentCubemap":
        """A cube map whose activated texels equal a lat-long image sampled at the texel centres.

        convention: "polgs" (polgs.latlong, world z up: datasets' and runs' envmap.exr) or "mitsuba"
        (Mitsuba's envmap layout, local +y up, placed in the world by `to_world`).
        With the sigmoid activation the values are clipped to [1e-4, 1 - 1e-4] (the sigmoid's range).
        """
        img = np.asarray(img, np.float64)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"lat-long image must be [H, W, 3], got {img.shape}")
        _, sample = _latlong_layout(convention, to_world)
        raw = deactivate(sample(img, texel_directions(resolution)), activation)
        return cls(resolution, activation, texels=raw, dtype=dtype)

    def to_latlong(self, height: int = 256, width: int | None = None, to_world: np.ndarray | None = None,
                   convention: Literal["polgs", "mitsuba"] = "polgs") -> np.ndarray:
        """The activated map as a lat-long image [H, W, 3] float32 (numpy, no gradient), for EXR export.

        convention as in `from_latlong` (default: polgs.latlong, the layout of every envmap.exr we write).
        """
        width = 2 * height if width is None else width
        directions, _ = _latlong_layout(convention, to_world)
        d = directions(height, width).reshape(-1, 3)
        with dr.suspend_grad():
            v = self.lookup(self._Vec(d[:, 0], d[:, 1], d[:, 2]))
            out = np.stack([np.asarray(v[i].numpy()) for i in range(3)], -1)
        return out.reshape(height, width, 3).astype(np.float32)

    def texel_values(self) -> np.ndarray:
        """Activated texel values [6, R, R, 3] (numpy)."""
        raw = self.texels.numpy().astype(np.float64).reshape(6, self.resolution, self.resolution, 3)
        return activate(raw, self.activation)

    # -- lookup
    def padded(self, values=None, tables=None):
        """Texels with the one-texel seam border, flat Float [6 * (R+2)^2 * 3] (differentiable).

        values: flat texel values of one level (default: the raw texels); tables: that level's
        `_pad_tables` (default: the base level's).
        """
        values = self.texels if values is None else values
        idx, w, corner = self._pad if tables is None else tables
        g0 = dr.gather(self._Float, values, idx[0])
        g1 = dr.gather(self._Float, values, idx[1], corner)
        g2 = dr.gather(self._Float, values, idx[2], corner)
        return (g0 + g1 + g2) * w

    @property
    def n_levels(self) -> int:
        """Levels of the pre-filtered pyramid (face sizes R, R/2, ..., see mip_resolutions)."""
        return len(mip_resolutions(self.resolution))

    def _mip_tables(self):
        if self._mip is None:
            m = self._m
            sizes = mip_resolutions(self.resolution)
            ch = np.arange(3)
            children = [[m.UInt32((3 * t[:, None] + ch[None]).reshape(-1).astype(np.uint32))
                         for t in mip_child_tables(R)] for R in sizes[:-1]]
            pads = [self._pad_tables(R) for R in sizes]
            offsets = np.cumsum([0] + [6 * (R + 2) ** 2 for R in sizes])[:-1]  # in texels
            self._mip = (sizes, children, pads, m.UInt32(offsets.astype(np.uint32)),
                         self._Float(np.asarray(sizes, np.float64)))
        return self._mip

    def pyramid(self):
        """Pre-filtered pyramid of the activated map: every level padded, concatenated, flat Float.

        Level 0 is the activated texels; level k + 1 is the 2x2 box mean of level k (mip_child_tables).
        Filtering happens on radiance (after the activation), so a coarse level keeps the mean radiance.
        """
        sizes, children, pads, _, _ = self._mip_tables()
        level = activate(self.texels, self.activation)
        out = [self.padded(level, pads[0])]
        for k in range(1, len(sizes)):
            c = children[k - 1]
            level = 0.25 * (dr.gather(self._Float, level, c[0]) + dr.gather(self._Float, level, c[1])
                            + dr.gather(self._Float, level, c[2]) + dr.gather(self._Float, level, c[3]))
            out.append(self.padded(level, pads[k]))
        return dr.concat(out)

    def _bilinear(self, tex, dirs, size, offset):
        """Seamless bilinear lookup in padded faces of size `size` (an int, or Float [N] per direction) starting
        at texel `offset` (likewise): the raw interpolated values, no activation."""
        m = self._m
        face, s, t = dir_to_face_st(dirs[0], dirs[1], dirs[2])
        u = (s + 1.0) * (0.5 * size) + 0.5  # + 1 (border) - 0.5 (texel centre)
        v = (t + 1.0) * (0.5 * size) + 0.5
        c0f = dr.clip(dr.floor(dr.detach(u)), 0, size)
        r0f = dr.clip(dr.floor(dr.detach(v)), 0, size)
        fu = dr.clip(u - c0f, 0.0, 1.0)
        fv = dr.clip(v - r0f, 0.0, 1.0)
        P = m.UInt32(size) + 2
        base = offset + face * (P * P) + m.UInt32(r0f) * P + m.UInt32(c0f)
        V = self._Vec
        t00 = dr.gather(V, tex, base)
        t01 = dr.gather(V, tex, base + 1)
        t10 = dr.gather(V, tex, base + P)
        t11 = dr.gather(V, tex, base + P + 1)
        return (t00 * (1.0 - fu) + t01 * fu) * (1.0 - fv) + (t10 * (1.0 - fu) + t11 * fu) * fv

    def lookup_level(self, dirs, level):
        """Radiance of the pre-filtered map along `dirs` at continuous mip level `level` (Float [N]).

        Trilinear: bilinear in the two levels around `level`, blended linearly; differentiable w.r.t. the
        texels, the directions and the level. Level 0 is bilinear on the activated texels (`lookup`
        interpolates before the activation, so the two differ slightly at level 0).
        """
        m = self._m
        _, _, _, offsets, sizes = self._mip_tables()
        L = self.n_levels
        tex = self.pyramid()
        lv = dr.clip(level, 0.0, float(L - 1))
        k0 = dr.minimum(m.UInt32(dr.floor(dr.detach(lv))), max(L - 2, 0))
        k1 = dr.minimum(k0 + 1, L - 1)
        w1 = dr.clip(lv - self._Float(k0), 0.0, 1.0)
        a = self._bilinear(tex, dirs, dr.gather(self._Float, sizes, k0), dr.gather(m.UInt32, offsets, k0))
        b = self._bilinear(tex, dirs, dr.gather(self._Float, sizes, k1), dr.gather(m.UInt32, offsets, k1))
        return a * (1.0 - w1) + b * w1

    def lookup(self, dirs):
        """RGB radiance along world directions `dirs` (Array3f [N], any non-zero length) -> Array3f [N]:
        seamless bilinear interpolation of the raw texels, then the activation (the official order).
        Differentiable w.r.t. `texels` and `dirs`."""
        return activate(self._bilinear(self.padded(), dirs, self.resolution, 0), self.activation)

    def specular(self, ray_d, normal, roughness=None):
        """L_r along reflect(d, n) for unit Array3f ray directions and normals [N].

        roughness None: the sharp map (`lookup`); else GGX roughness per ray (Float [N]) picks the
        pre-filtered level (`roughness_to_level`, `lookup_level`).
        """
        r = reflect(ray_d, normal)
        if roughness is None:
            return self.lookup(r)
        return self.lookup_level(r, roughness_to_level(roughness, self.resolution, self.n_levels))

    @property
    def params(self) -> dict:
        """The environment's parameter by name: {"envmap": the raw texels}; the optimizer keeps only its
        state, new values come back through `assign` (polgs.optim.update_params)."""
        return {"envmap": self.texels}

    def assign(self, values: dict) -> None:
        """Take a new value of the texels (values: {"envmap": flat Float AD leaf})."""
        unknown = [k for k in values if k != "envmap"]
        if unknown:
            raise KeyError(f"the environment has no parameter {', '.join(unknown)}")
        self.texels = values["envmap"]

    def state_dict(self) -> dict:
        """The raw texels [6, R, R, 3] on the host, with the resolution and activation they mean."""
        R = self.resolution
        return {"texels": np.array(self.texels.numpy(), copy=True).reshape(6, R, R, 3),
                "resolution": R, "activation": self.activation}

    def load_state_dict(self, state: dict) -> None:
        """Replace the texels (ValueError when they are of another resolution or activation, or not finite)."""
        R = self.resolution
        for key, mine in (("resolution", R), ("activation", self.activation)):
            if key in state and state[key] != mine:
                raise ValueError(f"the environment state has {key} {state[key]!r}, this cube map {mine!r}")
        tex = np.asarray(state["texels"])
        if tex.size != 6 * R * R * 3:
            raise ValueError(f"the environment state holds {tex.size} texel values, a {R}^2 cube map "
                             f"{6 * R * R * 3}")
        if not np.isfinite(tex).all():
            raise ValueError("the environment state contains NaN or inf")
        dtype = np.float64 if self._Float is self._m.Float64 else np.float32
        self.texels = self._leaf(np.array(tex, dtype).reshape(-1))

    def _leaf(self, values: np.ndarray):
        """Flat host values as the texels' Dr.Jit type, an AD leaf (the texels are trained)."""
        t = self._Float(values)
        dr.enable_grad(t)
        return t
