"""Tile binning: the backend's tiles (`TileLayout`), depth sort, per-tile surfel lists (no derivatives)."""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr

from .. import backend as _b
from ._project import CameraParams, Projected, TileLayout

# The ellipse test runs in float32 like the kernels: widen its threshold by this relative and absolute
# margin so that rounding can never drop a tile in which some pixel has alpha >= 1/255.
CULL_REL_MARGIN = 1e-3
CULL_ABS_MARGIN = 1e-3


@dataclass
class Bins:
    """Per-tile lists of surfels, front to back.

    Tiles are numbered by ``layout.tile_id`` (row-major inside groups of tiles; ``layout.tile_xy`` maps
    an id back), ``n_tiles`` ids in all (whole groups, so some may lie off the image, with empty
    lists). The list of tile t is
    ``ids[start[t]:end[t]]``. List entries are depth ranks: the surfel is ``order[rank]``, where
    ``order`` sorts all surfels by centre depth (stable by index; culled surfels last), so a list is
    increasing in rank and the rasterizer keeps its per-surfel data in rank order (memory locality).
    """

    ids: object  # UInt32 [M] depth ranks
    order: object  # UInt32 [N] surfel index at each depth rank
    rank_of: object  # UInt32 [N] inverse of order
    start: object  # UInt32 [n_tiles]
    end: object  # UInt32 [n_tiles]
    n_tiles_x: int  # tiles per row and column of the image
    n_tiles_y: int
    n_entries: int  # M, total (surfel, tile) pairs
    layout: TileLayout

    @property
    def n_tiles(self) -> int:
        """Tile ids in use (whole groups of tiles)."""
        return self.layout.n_slots_of(self.n_tiles_x, self.n_tiles_y)

    def tile_rect(self, t: int) -> tuple[int, int, int, int]:
        """Host side: pixel columns x0..x1 and rows y0..y1 of tile t (not clipped to the image)."""
        T = self.layout.tile
        tx, ty = self.layout.tile_xy(t, self.layout.groups(self.n_tiles_x, self.n_tiles_y)[0])
        return T * tx, T * tx + T - 1, T * ty, T * ty + T - 1


def _next_pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def fused(cond, fn, *args):
    """Run ``fn(*args)`` (scatters only) under a symbolic ``if``: several scatters into one target
    outside a symbolic region each cost their own kernel launch; inside one they share a kernel."""
    dr.if_stmt(args=args, cond=cond, true_fn=lambda *a: (fn(*a), ())[1], false_fn=lambda *a: ())


def _tile_span(lo, hi, T, n):
    """Tiles [t0, t1) whose pixel centres [T t, T t + T - 1] meet the interval [lo, hi] (pixel index
    coordinates): t from ceil((lo - T + 1) / T) to floor(hi / T), clipped to the n tiles (n: a Float)."""
    U = _b.ad().UInt32
    inv = 1.0 / T
    return U(dr.clip(dr.ceil((lo - (T - 1)) * inv), 0.0, n)), U(dr.clip(dr.floor(hi * inv) + 1.0, 0.0, n))


def _ellipse_row_span(x, y, a, b, c, t2, det, rx, ry, ty, cam):
    """Tile columns [c0, c1) of tile row ty whose pixel-centre rectangle (clipped to the image) the
    ellipse d^T [[a, b], [b, c]] d <= t2 around (x, y) meets; c1 = c0 when none does. Exact for a
    convex set: the ellipse meets the rectangle [X0, X1] x [Y0, Y1] iff its cut with the band
    Y0 <= dy <= Y1 spans an x-interval that meets [X0, X1]. The boundary x(dy) = (-b dy +- sqrt(a t2 -
    det dy^2)) / a is concave (right) / convex (left), so the interval's ends sit at the extreme points
    dy = -+ b rx / c clamped into the band (docs/raster.md "Tile culling")."""
    Fl = type(x)
    T = cam.layout.tile
    Y0 = Fl(ty * T) - y
    Y1 = Fl(dr.minimum(ty * T + (T - 1), cam.H - 1)) - y
    lo, hi = dr.maximum(Y0, -ry), dr.minimum(Y1, ry)
    ia = 1.0 / a

    def edge(dy, sign):
        return (-b * dy + sign * dr.sqrt(dr.maximum(a * t2 - det * dy * dy, 0.0))) * ia

    dyr = -b * rx / c  # the rightmost point's offset; the leftmost one's is -dyr
    x0 = x + edge(dr.clip(-dyr, lo, hi), -1.0)
    x1 = x + edge(dr.clip(dyr, lo, hi), 1.0)
    c0, c1 = _tile_span(x0, x1, T, Fl(cam.ntx))
    meets = (lo <= hi) & (x0 <= Fl(cam.W - 1)) & (c1 > c0)
    return c0, dr.select(meets, c1, c0)


def bin_tiles(proj: Projected, cam: CameraParams) -> Bins:
    """Sort visible surfels by depth and emit one (tile, surfel) entry per overlapped tile.

    A tile gets the surfel only if the surfel's cut-off ellipse (where opacity * G = 1/255, the projected
    conic) meets the rectangle of the tile's pixel centres; the candidate tiles are those of the ellipse's
    bounding box (docs/raster.md, "Tile culling"). Every (tile, surfel) pair with a pixel of
    alpha >= 1/255 is listed."""
    m = _b.ad()
    U, Fl = m.UInt32, m.Float
    lay = cam.layout
    TILE = lay.tile
    ntx, nty, _, _ = lay.counts(cam.width, cam.height)
    ntiles = lay.n_slots_of(ntx, nty)
    N = dr.width(proj.depth) if proj.depth is not None else 0
    empty = Bins(ids=dr.zeros(U, 0), order=dr.zeros(U, 0), rank_of=dr.zeros(U, 0), start=dr.zeros(U, ntiles), end=dr.zeros(U, ntiles),
                 n_tiles_x=ntx, n_tiles_y=nty, n_entries=0, layout=lay)
    if N == 0:
        return empty
    x, y = dr.detach(proj.xy.x), dr.detach(proj.xy.y)
    vis = proj.visible
    a, b, c = dr.detach(proj.conic.x), dr.detach(proj.conic.y), dr.detach(proj.conic.z)
    op = dr.detach(proj.opacity)
    t2 = 2.0 * dr.log(dr.maximum(op * 255.0, 1.0)) * (1.0 + CULL_REL_MARGIN) + CULL_ABS_MARGIN
    idet = 1.0 / dr.maximum(a * c - b * b, 1e-30)
    rx, ry = dr.sqrt(t2 * c * idet), dr.sqrt(t2 * a * idet)  # bounding box of the ellipse
    # the candidate tiles: those of the bounding box
    tx0, tx1 = _tile_span(x - rx, x + rx, TILE, Fl(cam.ntx))
    ty0, ty1 = _tile_span(y - ry, y + ry, TILE, Fl(U(cam.H + (TILE - 1)) // TILE))
    vis = vis & (tx1 > tx0) & (ty1 > ty0)
    key = dr.select(vis, dr.detach(proj.depth), dr.inf)
    order = dr.argsort(key)
    rank = dr.arange(U, N)
    rank_of = dr.zeros(U, N)
    dr.scatter(rank_of, rank, order)

    # Row by row through the candidate rows, the tile columns [c0, c1) each row gets.
    det = a * c - b * b

    def span(cy):
        return _ellipse_row_span(x, y, a, b, c, t2, det, rx, ry, cy, cam)

    nrows = dr.select(vis, ty1 - ty0, 0)

    def count_body(cy, k):
        c0, c1 = span(cy)
        return cy + 1, k + (c1 - c0)

    _, cnt = dr.while_loop(state=(U(ty0), dr.zeros(U, N)), cond=lambda cy, k: cy < ty0 + nrows, body=count_body)
    cnt_s = dr.gather(U, cnt, order)
    offs_s = dr.prefix_sum(cnt_s)
    total = dr.sum(cnt_s)
    offs = dr.zeros(U, N)
    dr.scatter(offs, offs_s, order)  # exclusive offsets in depth-rank order, indexed by surfel
    dr.eval(offs, total, rank_of)
    M = int(total[0])
    if M == 0:
        return empty
    tile_of = dr.zeros(U, M)
    sid_of = dr.zeros(U, M)

    # Emission: one lane per surfel writes (tile, rank) at offs, offs + 1, ... row by row.
    def row_body(cy, pos):
        c0, c1 = span(cy)

        def col_body(cx, pos):
            dr.scatter(tile_of, lay.tile_id(cx, cy, cam.ngx), pos)
            dr.scatter(sid_of, rank_of, pos)
            return cx + 1, pos + 1

        _, pos = dr.while_loop(state=(c0, pos), cond=lambda cx, pos: cx < c1, body=col_body)
        return cy + 1, pos

    dr.while_loop(state=(U(ty0), U(offs)), cond=lambda cy, pos: cy < ty0 + nrows, body=row_body)
    dr.eval(tile_of, sid_of)
    # Stable counting sort by tile keeps the depth order inside each tile (positions grow with rank).
    perm = dr.detail.block_mkperm(tile_of, M, _next_pow2(ntiles))
    ids = dr.gather(U, sid_of, perm)
    tcount = dr.zeros(U, ntiles)
    dr.scatter_add(tcount, U(1), tile_of)
    start = dr.prefix_sum(tcount)
    end = start + tcount
    dr.eval(ids, start, end)
    return Bins(ids=ids, order=order, rank_of=rank_of, start=start, end=end, n_tiles_x=ntx, n_tiles_y=nty, n_entries=M,
                layout=lay)
