"""Occlusion of the specular lobe: an occupancy grid of the surfels, and reflected rays traced through it.

Where a pixel's mirror ray hits the object itself (the inside of a bowl, one tube of a knot seen in
another) the cube map is the wrong incident radiance. `OccupancyGrid.from_surfels` voxelizes the current
surfels into voxel opacities (each surfel's opacity at the centre and four rim points of its disc; the
surfels in a voxel composite: 1 - prod(1 - opacity)); `GridTracer.visible` walks rays through it voxel by
voxel (Amanatides & Woo's traversal: every voxel a ray passes through is visited once, none is skipped)
and returns their transmittance V. The trainer uses it in the shading stage (polgs/fit.py
`occluded_specular`): L = V · L_env + (1 - V) · L_ind, with L_ind a learned per-surfel radiance blended
like the colour. The derivation, the choices and the measurements: docs/method.md
"Occlusion-aware specular".

`march_reference` is the slow, obviously-correct counterpart (numpy, fixed sub-voxel steps) that
tests/test_occlusion.py compares the traversal with.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from . import backend

RIM = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))  # disc points (in scale units) besides the centre
SHELL = 0.5  # voxels at least this opaque make up the shell a ray starts in (GridTracer.visible)
T_MIN = 1e-3  # transmittance below this is 0 (the traversal stops)


@dataclass
class OccupancyGrid:
    """Cubic voxels: alpha[i, j, k], the opacity of the voxel lo + voxel * ([i, i+1] x [j, j+1] x [k, k+1])
    (0: empty, 1: opaque)."""

    alpha: np.ndarray  # [R, R, R] float32 in [0, 1]
    lo: np.ndarray  # [3] float64, the grid's corner
    voxel: float  # edge length
    color: np.ndarray | None = None  # [R, R, R, 3] float32: the opacity-weighted mean colour of the voxel's points

    @property
    def resolution(self) -> int:
        return int(self.alpha.shape[0])

    @property
    def occupied(self) -> np.ndarray:
        """[R, R, R] bool: alpha >= SHELL (the voxels a ray's own shell is made of)."""
        return self.alpha >= SHELL

    @staticmethod
    def from_points(points: np.ndarray, weights: np.ndarray, resolution: int, ids: np.ndarray | None = None,
                    dilate: int = 0, pad: int = 2, colors: np.ndarray | None = None) -> "OccupancyGrid":
        """The voxels' opacity from points carrying an opacity each (weights in [0, 1]): 1 - prod(1 - w) over
        the distinct ids in a voxel (points of one id, the samples of one surfel, count once: their
        largest weight; ids None: every point its own), so voxels composite like the surfels in them.
        dilate: that many 26-neighbourhood max filters. The cube holds resolution³ voxels around the
        points, `pad` voxels of margin on every side. colors ([n, 3], optional): each voxel also gets the
        weight-averaged colour of its entries (`color`; 0 where empty)."""
        R = int(resolution)
        if R < 2 * pad + 2:
            raise ValueError(f"occupancy grid resolution must be >= {2 * pad + 2}, got {R}")
        p = np.asarray(points, np.float64).reshape(-1, 3)
        w = np.clip(np.asarray(weights, np.float64).reshape(-1), 0.0, 1.0 - 1e-7)
        if len(p) == 0:
            return OccupancyGrid(np.zeros((R, R, R), np.float32), np.zeros(3), 1.0)
        lo, hi = p.min(0), p.max(0)
        size = max(float((hi - lo).max()), 1e-9)
        voxel = size / (R - 2 * pad)
        lo = (lo + hi) / 2 - voxel * R / 2  # the points centred in the cube
        ijk = np.clip(np.floor((p - lo) / voxel).astype(np.int64), 0, R - 1)
        flat = (ijk[:, 0] * R + ijk[:, 1]) * R + ijk[:, 2]
        col = None if colors is None else np.asarray(colors, np.float64).reshape(-1, 3)
        if ids is not None:  # one entry per (id, voxel): its largest weight
            key = np.asarray(ids, np.int64).reshape(-1) * R ** 3 + flat
            order = np.lexsort((-w, key))
            first = np.ones(len(order), bool)
            first[1:] = key[order][1:] != key[order][:-1]
            flat, w = flat[order][first], w[order][first]
            col = None if col is None else col[order][first]
        log_t = np.bincount(flat, weights=np.log1p(-w), minlength=R ** 3).reshape(R, R, R)
        alpha = -np.expm1(log_t)
        color = None
        if col is not None:
            wsum = np.bincount(flat, weights=w, minlength=R ** 3)
            color = np.stack([np.bincount(flat, weights=w * col[:, c], minlength=R ** 3) for c in range(3)], -1)
            color = (color / np.maximum(wsum, 1e-12)[:, None]).reshape(R, R, R, 3).astype(np.float32)
        if dilate > 0:
            from scipy.ndimage import maximum_filter

            for _ in range(dilate):
                alpha = maximum_filter(alpha, size=3, mode="constant")
        return OccupancyGrid(alpha.astype(np.float32), lo, voxel, color)

    @staticmethod
    def from_surfels(host: dict, resolution: int) -> "OccupancyGrid":
        """The grid of activated surfels (SurfelModel.host_activated: means, quats (w, x, y, z), scales,
        opacities, colors): each puts its opacity (and its diffuse colour, `color`) into the voxels of its
        centre and of the four rim points ±scale along its tangent axes (once per voxel)."""
        from .rotation import quat_to_matrix

        means = np.asarray(host["means"], np.float64)
        R = quat_to_matrix(np.asarray(host["quats"], np.float64))  # [N, 3, 3], columns: tangents, normal
        s = np.asarray(host["scales"], np.float64)
        o = np.asarray(host["opacities"], np.float64)
        pts = [means]
        for a, b in RIM:
            pts.append(means + R[:, :, 0] * (a * s[:, :1]) + R[:, :, 1] * (b * s[:, 1:2]))
        ids = np.tile(np.arange(len(means)), len(pts))
        col = np.tile(np.asarray(host["colors"], np.float64), (len(pts), 1)) if "colors" in host else None
        return OccupancyGrid.from_points(np.concatenate(pts), np.tile(o, len(pts)), resolution, ids=ids, colors=col)

    def state_dict(self) -> dict[str, np.ndarray]:
        st = {"alpha": self.alpha.astype(np.float32), "lo": self.lo.astype(np.float64),
              "voxel": np.array([self.voxel], np.float64)}
        if self.color is not None:
            st["color"] = self.color.astype(np.float32)
        return st

    @staticmethod
    def from_state(state: dict) -> "OccupancyGrid":
        a = np.asarray(state["alpha"], np.float32)
        if a.ndim != 3 or len(set(a.shape)) != 1:
            raise ValueError(f"the occupancy grid is {a.shape}, not a cube")
        color = None if "color" not in state else np.asarray(state["color"], np.float32).reshape(*a.shape, 3)
        return OccupancyGrid(a, np.asarray(state["lo"], np.float64).reshape(3),
                             float(np.asarray(state["voxel"]).reshape(-1)[0]), color)


class GridTracer:
    """An OccupancyGrid on the Dr.Jit backend; `visible` traces rays through it (no gradients)."""

    def __init__(self, grid: OccupancyGrid):
        m = backend.ad()
        self.grid = grid
        self.R = grid.resolution
        self._alpha = m.Float(np.ascontiguousarray(grid.alpha.reshape(-1), np.float32))
        self._color = None if grid.color is None else m.Float(np.ascontiguousarray(grid.color.reshape(-1), np.float32))
        self._lo = m.Array3f(*(dr.opaque(m.Float, float(c)) for c in grid.lo))
        self._voxel = dr.opaque(m.Float, float(grid.voxel))

    def visible(self, origin, direction, active=True, normal=None, clearance: float = 2.0):
        """Float [N]: the transmittance of `trace` (its rules), without the colours."""
        return self.trace(origin, direction, active, normal, clearance, colors=False)[0]

    def trace(self, origin, direction, active=True, normal=None, clearance: float = 2.0, colors: bool = True):
        """(T Float [N], C Array3f [N] or None). T in [0, 1]: the transmittance of the ray origin + t direction (t > 0) through the grid,
        the product of (1 - alpha) over the voxels it passes (a ray that leaves the grid through empty
        voxels: 1; one that meets an opaque voxel: 0; below T_MIN it counts as 0).

        Two rules keep a surface from blocking its own reflections. The voxels a ray starts in, up to its
        first one below SHELL, are its own surface's shell and do not count (a surface rendered a little
        behind its surfels, or a thick shell, does not block its rays; a grazing ray that stays inside
        its own shell until it leaves the grid is visible). With `normal` (Array3f [N], unit: the
        surface's at the origin) a voxel counts only where the ray has risen `clearance` voxels above the
        origin's tangent plane when it enters it: a curved or bumpy surface's voxels reach above its
        tangent plane by about the voxel diagonal. origin, direction: Array3f [N] (direction any non-zero
        length); active: Bool [N] (inactive rays: 1). C (with colors; 0 where the grid has none): the
        voxels' colours composited front to back along the ray with the same weights, sum T_before alpha
        color (what the ray sees of the object; T + its weights sum to 1)."""
        m = backend.ad()
        Float, Int = m.Float, m.Int32
        o = dr.detach(m.Array3f(origin))
        d = dr.detach(m.Array3f(direction))
        d = d / dr.maximum(dr.norm(d), 1e-20)
        R, vox, lo = self.R, self._voxel, self._lo
        hi = lo + vox * R
        # clip to the grid's box (slabs); rays that miss it are visible
        big = 1e30
        inv = m.Array3f(*(dr.select(dr.abs(d[i]) > 1e-12, 1.0 / d[i], big) for i in range(3)))
        t_a, t_b = (lo - o) * inv, (hi - o) * inv
        t_in = dr.maximum(dr.max(dr.minimum(t_a, t_b)), 0.0)
        t_out = dr.min(dr.maximum(t_a, t_b))
        live = m.Bool(active) & (t_in < t_out)
        p = o + d * (t_in + vox * 1e-4)  # just inside the box
        cell = [dr.clip(Int(dr.floor((p[i] - lo[i]) / vox)), 0, R - 1) for i in range(3)]
        step = [dr.select(d[i] > 0, Int(1), Int(-1)) for i in range(3)]
        # t at which the ray crosses the next boundary of its cell, per axis, and the t between crossings
        t_next = [dr.select(dr.abs(d[i]) > 1e-12,
                            (lo[i] + vox * Float(cell[i] + dr.select(d[i] > 0, Int(1), Int(0))) - o[i]) * inv[i],
                            big) for i in range(3)]
        t_delta = [dr.select(dr.abs(d[i]) > 1e-12, vox * dr.abs(inv[i]), big) for i in range(3)]
        alpha = self._alpha
        if normal is None:
            rise, need = Float(1.0), Float(-1.0)  # no clearance: every t >= 0 qualifies
        else:
            rise, need = dr.dot(d, dr.detach(m.Array3f(normal))), vox * clearance

        color = self._color if colors else None
        zero3 = m.Array3f(0.0)

        def cond(t, cx, cy, cz, tx, ty, tz, trans, seen, left, live):
            return live & (trans > T_MIN)

        def body(t, cx, cy, cz, tx, ty, tz, trans, seen, left, live):
            flat = m.UInt32((cx * R + cy) * R + cz)
            a = dr.gather(Float, alpha, flat, live)
            counts = left & (t * rise > need)
            if color is not None:
                c = dr.gather(m.Array3f, color, flat, live & counts)
                seen = dr.select(counts, seen + c * (trans * a), seen)
            trans = dr.select(counts, trans * (1.0 - a), trans)
            left = left | (a < SHELL)
            ax = (tx <= ty) & (tx <= tz)  # the axis whose boundary comes first
            ay = ~ax & (ty <= tz)
            az = ~ax & ~ay
            t = dr.minimum(dr.minimum(tx, ty), tz)  # where the next cell is entered
            cx = dr.select(ax, cx + step[0], cx)
            cy = dr.select(ay, cy + step[1], cy)
            cz = dr.select(az, cz + step[2], cz)
            tx = dr.select(ax, tx + t_delta[0], tx)
            ty = dr.select(ay, ty + t_delta[1], ty)
            tz = dr.select(az, tz + t_delta[2], tz)
            inside = (cx >= 0) & (cx < R) & (cy >= 0) & (cy < R) & (cz >= 0) & (cz < R)
            return t, cx, cy, cz, tx, ty, tz, trans, seen, left, live & inside

        state = dr.while_loop((Float(t_in), cell[0], cell[1], cell[2], t_next[0], t_next[1], t_next[2], Float(1.0),
                               m.Array3f(zero3), m.Bool(False), live), cond, body,
                              labels=("t", "cx", "cy", "cz", "tx", "ty", "tz", "trans", "seen", "left", "live"),
                              label="occlusion")
        trans = state[7]
        if not colors:
            return dr.select(trans > T_MIN, trans, 0.0), None
        return dr.select(trans > T_MIN, trans, 0.0), state[8]  # zeros where the grid has no colours


def march_reference(grid: OccupancyGrid, origin: np.ndarray, direction: np.ndarray, normal=None,
                    clearance: float = 2.0, substeps: int = 16, colors: bool = False):
    """The slow reference of GridTracer.visible (numpy, float64), [N]: samples every voxel/substeps along
    each ray from its entry into the grid to its exit, takes the voxels in the order the samples meet
    them (a voxel's entry t: its first sample's, less half a step) and applies visible's rules to that
    list: [N] transmittances, or with colors (T [N], C [N, 3]) as GridTracer.trace. It can miss a voxel
    that a ray clips by less than a step (tests allow for that)."""
    o = np.asarray(origin, np.float64).reshape(-1, 3)
    d = np.asarray(direction, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    nrm = None if normal is None else np.asarray(normal, np.float64).reshape(-1, 3)
    R, vox = grid.resolution, grid.voxel
    lo, hi = grid.lo, grid.lo + vox * R
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.abs(d) > 1e-12, 1.0 / d, 1e30)
    t_a, t_b = (lo - o) * inv, (hi - o) * inv
    t_in = np.maximum(np.minimum(t_a, t_b).max(1), 0.0)
    t_out = np.maximum(t_a, t_b).min(1)
    out = np.ones(len(o))
    seen = np.zeros((len(o), 3))
    dt = vox / substeps
    for n in range(len(o)):
        if t_in[n] >= t_out[n]:
            continue
        t = np.arange(t_in[n] + dt / 2, t_out[n], dt)
        ijk = np.floor((o[n] + t[:, None] * d[n] - lo) / vox).astype(np.int64)
        ok = ((ijk >= 0) & (ijk < R)).all(1)
        ijk, t = ijk[ok], t[ok]
        new = np.ones(len(ijk), bool)
        new[1:] = (ijk[1:] != ijk[:-1]).any(1)
        rise = 1.0 if nrm is None else float(d[n] @ nrm[n])
        need = -1.0 if nrm is None else vox * clearance
        trans, left = 1.0, False
        for (i, j, k), te in zip(ijk[new], np.maximum(t[new] - dt / 2, t_in[n])):
            a = float(grid.alpha[i, j, k])
            if left and te * rise > need:
                if colors:
                    seen[n] += trans * a * grid.color[i, j, k]
                trans *= 1.0 - a
            left = left or a < SHELL
            if trans <= T_MIN:
                trans = 0.0
                break
        out[n] = trans
    return (out, seen) if colors else out
