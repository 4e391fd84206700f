"""Occlusion of the specular lobe: an occupancy grid of the surfels, and reflected rays traced through it.

Where a pixel's mirror ray hits the object itself (the inside of a bowl, one tube of a knot seen in
another) the cube map is the wrong incident radiance. `OccupancyGrid.from_surfels` voxelizes the current
surfels (their opacity deposited at the centre and four points on the rim of each disc, summed per voxel,
thresholded); `GridTracer.visible` walks rays through it
voxel by voxel (Amanatides & Woo's traversal: every voxel a ray passes through is visited once, none is
skipped) and says which reach the grid's boundary unblocked. The trainer uses it in the shading stage
(polgs/fit.py `shade_pixels`): L = V · L_env + (1 - V) · L_ind, with L_ind a learned per-surfel
radiance blended like the colour. The derivation, the choices and the measurements: docs/method.md
"Occlusion-aware specular".

`march_reference` is the slow, obviously-correct counterpart (numpy, fixed steps of 1/16 voxel) that
tests/test_occlusion.py compares the traversal with.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from . import backend

RIM = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))  # disc points (in scale units) besides the centre


@dataclass
class OccupancyGrid:
    """Cubic voxels: occupied[i, j, k] covers lo + voxel * ([i, i+1] x [j, j+1] x [k, k+1])."""

    occupied: np.ndarray  # [R, R, R] bool
    lo: np.ndarray  # [3] float64, the grid's corner
    voxel: float  # edge length

    @property
    def resolution(self) -> int:
        return int(self.occupied.shape[0])

    @staticmethod
    def from_points(points: np.ndarray, weights: np.ndarray, resolution: int, threshold: float = 0.5,
                    dilate: int = 0, pad: int = 2) -> "OccupancyGrid":
        """Voxels whose summed weight reaches `threshold`, dilated `dilate` times (26-neighbourhood), in a
        cube of `resolution`³ voxels around the points (`pad` voxels of margin on every side)."""
        from scipy.ndimage import binary_dilation

        R = int(resolution)
        if R < 2 * pad + 2:
            raise ValueError(f"occupancy grid resolution must be >= {2 * pad + 2}, got {R}")
        p = np.asarray(points, np.float64).reshape(-1, 3)
        w = np.asarray(weights, np.float64).reshape(-1)
        if len(p) == 0:
            return OccupancyGrid(np.zeros((R, R, R), bool), np.zeros(3), 1.0)
        lo, hi = p.min(0), p.max(0)
        size = max(float((hi - lo).max()), 1e-9)
        voxel = size / (R - 2 * pad)
        lo = (lo + hi) / 2 - voxel * R / 2  # the points centred in the cube
        ijk = np.clip(np.floor((p - lo) / voxel).astype(np.int64), 0, R - 1)
        flat = (ijk[:, 0] * R + ijk[:, 1]) * R + ijk[:, 2]
        acc = np.bincount(flat, weights=w, minlength=R ** 3).reshape(R, R, R)
        occ = acc >= threshold
        if dilate > 0 and occ.any():
            occ = binary_dilation(occ, structure=np.ones((3, 3, 3), bool), iterations=dilate)
        return OccupancyGrid(occ, lo, voxel)

    @staticmethod
    def from_surfels(host: dict, resolution: int, threshold: float = 0.5) -> "OccupancyGrid":
        """The grid of activated surfels (SurfelModel.host_activated: means, quats (w, x, y, z), scales,
        opacities): each deposits its opacity at its centre and at the four rim points ±scale along its
        tangent axes."""
        from .rotation import quat_to_matrix

        means = np.asarray(host["means"], np.float64)
        R = quat_to_matrix(np.asarray(host["quats"], np.float64))  # [N, 3, 3], columns: tangents, normal
        s = np.asarray(host["scales"], np.float64)
        o = np.asarray(host["opacities"], np.float64)
        pts = [means]
        for a, b in RIM:
            pts.append(means + R[:, :, 0] * (a * s[:, :1]) + R[:, :, 1] * (b * s[:, 1:2]))
        return OccupancyGrid.from_points(np.concatenate(pts), np.tile(o, len(pts)), resolution, threshold)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"occupied": self.occupied.astype(np.uint8), "lo": self.lo.astype(np.float64),
                "voxel": np.array([self.voxel], np.float64)}

    @staticmethod
    def from_state(state: dict) -> "OccupancyGrid":
        occ = np.asarray(state["occupied"]).astype(bool)
        if occ.ndim != 3 or len(set(occ.shape)) != 1:
            raise ValueError(f"the occupancy grid is {occ.shape}, not a cube")
        return OccupancyGrid(occ, np.asarray(state["lo"], np.float64).reshape(3),
                             float(np.asarray(state["voxel"]).reshape(-1)[0]))


class GridTracer:
    """An OccupancyGrid on the Dr.Jit backend; `visible` traces rays through it (no gradients)."""

    def __init__(self, grid: OccupancyGrid):
        m = backend.ad()
        self.grid = grid
        self.R = grid.resolution
        self._occ = m.Float(np.ascontiguousarray(grid.occupied.reshape(-1), np.float32))
        self._lo = m.Array3f(*(dr.opaque(m.Float, float(c)) for c in grid.lo))
        self._voxel = dr.opaque(m.Float, float(grid.voxel))

    def visible(self, origin, direction, active=True, normal=None, clearance: float = 2.0):
        """Float [N]: 0 where the ray origin + t direction (t > 0) enters an occupied voxel after it has
        passed through a free one, else 1 (it leaves the grid unblocked). The voxels a ray starts in, up to
        its first free one, are its own surface's shell: a ray from a surface point must first leave the
        surface it starts on (so neither the shell's thickness nor a surface rendered a little off its
        surfels blocks it; a grazing ray that stays inside its own shell until it leaves the grid counts
        as visible). With `normal` (Array3f [N], unit: the surface's at the origin) an occupied voxel
        blocks only where the ray has risen `clearance` voxels above the origin's tangent plane when it
        enters it: the shell of a curved or bumpy surface reaches above its tangent plane by about its
        thickness (the voxel diagonal plus the dilation), and rays must not hit their own surface there.
        origin, direction: Array3f [N] (direction any non-zero length); active: Bool [N] (inactive rays
        count as visible)."""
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
        hit, left = m.Bool(False), m.Bool(False)
        occ = self._occ
        if normal is None:
            rise, need = Float(1.0), Float(-1.0)  # no clearance: every t > 0 qualifies
        else:
            rise, need = dr.dot(d, dr.detach(m.Array3f(normal))), vox * clearance

        def cond(t, cx, cy, cz, tx, ty, tz, hit, left, live):
            return live & ~hit

        def body(t, cx, cy, cz, tx, ty, tz, hit, left, live):
            flat = m.UInt32((cx * R + cy) * R + cz)
            o_here = dr.gather(Float, occ, flat, live) > 0.5
            hit = hit | (left & o_here & (t * rise > need))
            left = left | ~o_here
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
            return t, cx, cy, cz, tx, ty, tz, hit, left, live & inside

        state = dr.while_loop((Float(t_in), cell[0], cell[1], cell[2], t_next[0], t_next[1], t_next[2], hit, left,
                               live), cond, body,
                              labels=("t", "cx", "cy", "cz", "tx", "ty", "tz", "hit", "left", "live"),
                              label="occlusion")
        return dr.select(state[7], Float(0.0), Float(1.0))


def march_reference(grid: OccupancyGrid, origin: np.ndarray, direction: np.ndarray,
                    substeps: int = 16) -> np.ndarray:
    """The slow reference of GridTracer.visible (numpy, float64): samples every voxel/substeps along each
    ray from its entry into the grid to its exit; [N] float, 1 visible, 0 blocked (an occupied sample
    after a free one, as in GridTracer.visible). It can miss a voxel that a ray clips by less than a step
    (tests allow for that)."""
    o = np.asarray(origin, np.float64).reshape(-1, 3)
    d = np.asarray(direction, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    R, vox = grid.resolution, grid.voxel
    lo, hi = grid.lo, grid.lo + vox * R
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.abs(d) > 1e-12, 1.0 / d, 1e30)
    t_a, t_b = (lo - o) * inv, (hi - o) * inv
    t_in = np.maximum(np.minimum(t_a, t_b).max(1), 0.0)
    t_out = np.maximum(t_a, t_b).min(1)
    out = np.ones(len(o))
    dt = vox / substeps
    for n in range(len(o)):
        if t_in[n] >= t_out[n]:
            continue
        t = np.arange(t_in[n] + dt / 2, t_out[n], dt)
        ijk = np.floor((o[n] + t[:, None] * d[n] - lo) / vox).astype(np.int64)
        ijk = ijk[((ijk >= 0) & (ijk < R)).all(1)]
        occ = grid.occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        free = np.nonzero(~occ)[0]
        if len(free) and occ[free[0]:].any():
            out[n] = 0.0
    return out
