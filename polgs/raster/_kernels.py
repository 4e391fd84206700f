"""The tile rasterizer as one dr.CustomOp: forward and backward side by side, sharing the per-surfel
math in :func:`_surfel_alpha` and :func:`_surfel_depth`. No public names here.

Per-surfel data live in one flat Float buffer of 4 packed Array4f per surfel (depth-rank order):
  g0 = (x, y, conic_a, conic_b)   g1 = (conic_c, opacity, qmin, f0)
  g2 = (m_x, m_y, m_z, f1)        g3 = (n_x, n_y, n_z, f2)
feature channels 3.. in a second flat buffer [N * (C - 3)]. Pixels are processed tile-major (the backend's
``TileLayout``: tile * tile pixels per tile, row-major inside the tile, tile * tile / K lanes per tile).
"""

from __future__ import annotations

import drjit as dr

from .. import backend as _b
from ..llvm_target import vector_gathers
from ._binning import Bins, fused
from ._project import ALPHA_MAX, ALPHA_MIN, T_MIN, CameraParams

# Pixels per lane (forward, backward) come from the camera's TileLayout (_project.tile_layout): each lane
# walks K pixels of its tile in lockstep, so one surfel fetch (and, backward, one packed scatter)
# serves K pixels. Measurements behind the choice: docs/raster.md "Tile layout". The per-entry copy and
# the compositing loops compile with the gather instructions even where the LLVM backend otherwise uses
# scalar loads (polgs.llvm_target; docs/raster.md "Gathers on the CPU").


def _reduce_mode():
    # LLVM: per-thread copies of the target, no atomics. CUDA: hardware atomics (+ warp reduction).
    return dr.ReduceMode.Expand if _b.backend() == "llvm" else dr.ReduceMode.Auto


def _surfel_alpha(g0, g1, px, py):
    """Shared forward/backward math: offset, Gaussian exponent, G, opacity*G, clamped alpha, ok."""
    dx = g0.x - px
    dy = g0.y - py
    power = -0.5 * (g0.z * dx * dx + g1.x * dy * dy) - g0.w * dx * dy
    G = dr.exp(power)
    oG = g1.y * G
    alpha = dr.minimum(oG, ALPHA_MAX)
    ok = (power <= 0) & (alpha >= ALPHA_MIN)
    return dx, dy, power, G, oG, alpha, ok


def _surfel_depth(g1, g2, rx, ry):
    """Shared math: ray/plane depth 1 / max(m . (x', y', 1), qmin)."""
    inv = g2.x * rx + g2.y * ry + g2.z
    clamped = inv < g1.z
    d = 1.0 / dr.select(clamped, g1.z, inv)
    return d, clamped


def _pixels_of_tile(tile, local, cam):
    m = _b.ad()
    T = cam.layout.tile
    tx, ty = cam.layout.tile_xy(tile, cam.ngx)
    px = tx * T + (local & (T - 1))
    py = ty * T + (local >> (T.bit_length() - 1))
    inside = (px < cam.W) & (py < cam.H)
    fpx, fpy = m.Float(px), m.Float(py)
    rx = (fpx - cam.cx) / cam.fx
    ry = (fpy - cam.cy) / cam.fy
    return px, py, inside, fpx, fpy, rx, ry


def pack(xy, conic, opacity, plane, qmin, normal, feats, C, rank_of):
    """Build the packed per-surfel buffer in depth-rank order (row rank_of[s] holds surfel s), one
    kernel: a lane per surfel reads its inputs in place and scatters its row (on the CPU a packed
    scatter of a row is far cheaper than a gather per value: docs/raster.md "Memory traffic"). The
    first three feature channels ride in the otherwise unused 4th slots of g1..g3; channels 3.. go to
    F [N * P] (P = `_tail_width(C)`: a row padded to 2^k, written and read as one packet), also in rank
    order."""
    m = _b.ad()
    N = dr.width(opacity)
    P = _tail_width(C)
    G = dr.empty(m.Float, 16 * N)  # every row is written: no memset
    F = dr.empty(m.Float, N * P) if P else dr.zeros(m.Float, 1)

    def write(s):
        Fl, A4 = m.Float, m.Array4f
        r = dr.gather(m.UInt32, rank_of, s)
        z = Fl(0)
        f = [dr.gather(Fl, feats, s * C + c) if c < C else z for c in range(3)]
        r4 = r * 4
        dr.scatter(G, A4(xy.x, xy.y, conic.x, conic.y), r4)
        dr.scatter(G, A4(conic.z, opacity, qmin, f[0]), r4 + 1)
        dr.scatter(G, A4(plane.x, plane.y, plane.z, f[1]), r4 + 2)
        dr.scatter(G, A4(normal.x, normal.y, normal.z, f[2]), r4 + 3)
        if P:
            tail = [dr.gather(Fl, feats, s * C + c) for c in range(3, C)]
            dr.scatter(F, m.ArrayXf(tail + [z] * (P - len(tail))) if P > 1 else tail[0], r)  # one packet

    s = dr.arange(m.UInt32, N)
    fused(s >= 0, write, s)
    return G, F


def per_entry(G, ids):
    """Copy the packed rows into list (entry) order, [M * 16]: the raster loops then read memory
    sequentially instead of jumping between surfels (large N no longer misses the caches)."""
    m = _b.ad()
    M = dr.width(ids)
    GE = dr.empty(m.Float, 16 * M)  # every row is written below: no memset
    e = dr.arange(m.UInt32, M)

    def write(e):
        s4 = dr.gather(m.UInt32, ids, e) * 4
        e4 = e * 4
        for g in range(4):
            dr.scatter(GE, dr.gather(m.Array4f, G, s4 + g), e4 + g)

    fused(e >= 0, write, e)
    with vector_gathers():
        dr.eval(GE)
    return GE


def _tail_width(C: int) -> int:
    """Values per row of F, the feature channels 3..C-1: C - 3 padded to 2^k (0 when C <= 3)."""
    return 1 << (C - 4).bit_length() if C > 3 else 0


def _features(F, C, sid, g1, g2, g3):
    """Feature channels of surfel ``sid``: 0..2 from the packed slots, the rest from F's row (one packet)."""
    packed = [g1.w, g2.w, g3.w][:C]
    P = _tail_width(C)
    if not P:
        return packed
    if P == 1:
        return packed + [dr.gather(type(g1.w), F, sid)]
    m = _b.ad()
    row = dr.gather(m.ArrayXf, F, sid, shape=(P, dr.width(sid)))
    return packed + [row[k] for k in range(C - 3)]


# Balanced lanes (docs/raster.md "Balanced lanes"): the loops' lanes take the tiles in the order of their
# work (the forward: its list lengths; the backward: the entries each walks back), so that the lanes of
# one SIMD packet (which loops until its longest lane is done) have similar work, dealt out so that each
# thread's block of the launch gets an equal share. False: tile order (the reference; bench/step.py
# --balance pairs the two).
BALANCE = True
CHUNK = 16  # tiles of similar work kept side by side: a 16-lane packet on AVX-512, two 8-lane ones on AVX2
WORK_BUCKET, N_BUCKETS = 4, 1024  # the sort's key: work // 4 entries, the last bucket holding the rest
_SLOTS: dict = {}  # (n_tiles, blocks) -> UInt32 [n_tiles]: the lane slot of each work rank


def _slot_ranks(n: int, blocks: int):
    """int [n] (numpy), a permutation: slot s takes the tile of work rank ranks[s]. Ranks are cut into chunks of
    CHUNK (similar work, one packet); chunk c goes to block c % blocks, so each of the launch's equal
    blocks (one per thread of the LLVM pool) gets every blocks-th chunk of the sorted order."""
    import numpy as np

    chunks = np.arange(-(-n // CHUNK))
    chunks = chunks[np.lexsort((chunks // blocks, chunks % blocks))]
    return np.concatenate([np.arange(c * CHUNK, min((c + 1) * CHUNK, n)) for c in chunks])


def balanced_tiles(work, n_tiles: int):
    """UInt32 [n_tiles]: the tile each lane slot walks; None (tile order) with BALANCE off, on CUDA (a tile's
    lanes are its pixels, so a warp never mixes two tiles' lists, and blocks are scheduled dynamically) and
    inside a function @dr.freeze records. work: UInt32 [n_tiles], the list entries each tile's loop runs.
    On the device, without a host read: a counting sort by work // WORK_BUCKET (the order inside a bucket
    is that of the atomic increments, so with several threads it may change from call to call; a pixel's
    compositing does not depend on it, the order of the backward's gradient sums does)."""
    if not BALANCE or _b.backend() != "llvm" or dr.flag(dr.JitFlag.FreezingScope):
        return None
    import numpy as np

    U = _b.ad().UInt32
    key = (n_tiles, max(int(dr.thread_count()), 1))
    if key not in _SLOTS:
        ranks = _slot_ranks(*key)
        slot_of = np.empty(n_tiles, np.uint32)
        slot_of[ranks] = np.arange(n_tiles, dtype=np.uint32)
        _SLOTS[key] = U(slot_of)
    bucket = dr.minimum(work // WORK_BUCKET, N_BUCKETS - 1)
    counts = dr.zeros(U, N_BUCKETS)
    within = dr.scatter_inc(counts, bucket)
    dr.eval(within)  # the increments' results exist only in their own kernel (no host wait: evaluation only)
    rank = dr.gather(U, dr.prefix_sum(counts), bucket) + within  # exclusive offsets: ascending work
    tiles = dr.empty(U, n_tiles)
    dr.scatter(tiles, dr.arange(U, n_tiles), dr.gather(U, _SLOTS[key], rank))
    return tiles


def _lane_pixels(K, cam, n_tiles, tiles=None):
    """Lanes of K pixels each (L = tile² / K lanes per tile): lane l of a tile walks its pixels l, l + L, l + 2L, ...
    tiles: the tile of each slot (`balanced_tiles`; None: slot t is tile t)."""
    m = _b.ad()
    U = m.UInt32
    TT = cam.layout.tile ** 2
    L = TT // K  # lanes per tile
    lane = dr.arange(U, n_tiles * L)
    tile = lane // L if tiles is None else dr.gather(U, tiles, lane // L)
    l = lane % L
    pixs = []
    for k in range(K):
        local = l + L * k
        px, py, inside, fpx, fpy, rx, ry = _pixels_of_tile(tile, local, cam)
        pixs.append(dict(inside=inside, fpx=fpx, fpy=fpy, rx=rx, ry=ry, tm=tile * TT + local,
                         pix=py * cam.W + px))
    return tile, pixs


def _entries_left(end):
    """While-loop condition of the forward passes: list entries left (i < end) and some pixel of the lane
    not done (state S[k][1] is each pixel's done flag)."""
    m = _b.ad()

    def cond(i, S):
        live = m.Bool(False)
        for st in S:
            live = live | ~st[1]
        return (i < end) & live

    return cond


def forward_kernel(G, F, C, bins: Bins, cam: CameraParams, bg, depth2: bool = False):
    """Front-to-back compositing. Returns image buffers (with `depth2` also sum w_i d_i², the second depth
    moment behind the depth-distortion loss) and the state the backward pass needs."""
    m = _b.ad()
    U, Fl = m.UInt32, m.Float
    W, H = cam.width, cam.height
    K = cam.layout.k_fwd
    tile, pixs = _lane_pixels(K, cam, bins.n_tiles, balanced_tiles(bins.end - bins.start, bins.n_tiles))
    start = dr.gather(U, bins.start, tile)
    end = dr.gather(U, bins.end, tile)
    ids = bins.ids

    cond = _entries_left(end)

    def body(i, S):
        sid = dr.gather(U, ids, i) if C > 3 else None
        s4 = i * 4  # GE rows are in list order: the loop streams through memory
        g0 = dr.gather(m.Array4f, G, s4)
        g1 = dr.gather(m.Array4f, G, s4 + 1)
        oks, ws, any_ok = [], [], m.Bool(False)
        S = [list(st) for st in S]
        for k, pk in enumerate(pixs):
            T, done = S[k][0], S[k][1]
            _, _, _, _, _, alpha, ok = _surfel_alpha(g0, g1, pk["fpx"], pk["fpy"])
            tT = T * (1.0 - alpha)
            ok = ok & ~done
            stop = ok & (tT < T_MIN)
            S[k][1] = done | stop
            ok = ok & ~stop
            oks.append(ok)
            ws.append(dr.select(ok, alpha * T, 0.0))
            S[k][0] = dr.select(ok, tT, T)
            S[k][2] = dr.select(ok, i + 1, S[k][2])
            any_ok = any_ok | ok

        def take(acc):
            g2 = dr.gather(m.Array4f, G, s4 + 2)
            g3 = dr.gather(m.Array4f, G, s4 + 3)
            f = _features(F, C, sid, g1, g2, g3)
            out = []
            for k, pk in enumerate(pixs):
                w = ws[k]
                d, _ = _surfel_depth(g1, g2, pk["rx"], pk["ry"])
                D, N0, N1, N2, *fa = acc[k]
                row = [D + w * d, N0 + w * g3.x, N1 + w * g3.y, N2 + w * g3.z] + [a + w * fc for a, fc in zip(fa, f)]
                if depth2:  # the last accumulator (after the C features): sum w d²
                    row.append(fa[C] + w * (d * d))
                out.append(row)
            return (out,)

        acc = [st[3:] for st in S]
        (acc,) = dr.if_stmt(args=(acc,), cond=any_ok, true_fn=take, false_fn=lambda acc: (acc,))
        S = [st[:3] + list(a) for st, a in zip(S, acc)]
        return i + 1, S

    zero = Fl(0)
    S0 = [[Fl(1.0), ~pk["inside"], U(start)] + [zero] * (4 + C + depth2) for pk in pixs]
    _, S = dr.while_loop(state=(U(start), S0), cond=cond, body=body)

    out_d2 = dr.zeros(Fl, H * W) if depth2 else None
    out_f = dr.zeros(Fl, max(H * W * C, 1))
    out_a = dr.zeros(Fl, H * W)
    out_d = dr.zeros(Fl, H * W)
    out_n = dr.zeros(Fl, H * W * 3)
    T_fin = dr.zeros(Fl, bins.n_tiles * cam.layout.tile ** 2)
    last_all = dr.zeros(U, bins.n_tiles * cam.layout.tile ** 2)
    # per tile, the furthest list position any pixel used: the backward pass starts there
    tile_last = dr.zeros(U, bins.n_tiles)

    def write(pix, tm, inside, S):
        for k in range(K):
            T, _, last, D, N0, N1, N2, *acc = S[k]
            a = inside[k]
            if depth2:
                dr.scatter(out_d2, acc[C], pix[k], active=a)
            for c in range(C):
                dr.scatter(out_f, acc[c] + T * bg[c], pix[k] * C + c, active=a)
            dr.scatter(out_a, 1.0 - T, pix[k], active=a)
            dr.scatter(out_d, D, pix[k], active=a)
            for j, v in enumerate((N0, N1, N2)):
                dr.scatter(out_n, v, pix[k] * 3 + j, active=a)
            dr.scatter(T_fin, T, tm[k], active=a)
            dr.scatter(last_all, last, tm[k], active=a)
            dr.scatter_reduce(dr.ReduceOp.Max, tile_last, last, tile, active=a)

    fused(tile >= 0, write, [pk["pix"] for pk in pixs], [pk["tm"] for pk in pixs],
           [pk["inside"] for pk in pixs], S)
    outs = (out_f, out_a, out_d, out_n) + ((out_d2,) if depth2 else ())
    with vector_gathers():
        dr.eval(*outs, T_fin, last_all, tile_last)
    return outs, (T_fin, last_all, tile_last)


def surface_probe_kernel(G, bins: Bins, cam: CameraParams, level: float = 0.5):
    """Forward only, no AD: per pixel, (1) the depth of the surfel at which the transmittance first falls
    below `level` (2DGS's median depth: the first surface the ray mostly stops at, instead of the alpha-
    weighted mean that mixes a semi-transparent front with what lies behind it; 0 where it never does),
    (2) the opacity and (3) the depth of the first surfel the ray meets (the first one that contributes,
    alpha >= ALPHA_MIN; 0 where none does): the numbers behind the eval's first-hit diagnostics
    (docs/roundtrip.md, "Depth bias"). Same compositing rules as forward_kernel (order, ALPHA_MIN/MAX,
    the T_MIN stop); G as there."""
    m = _b.ad()
    U, Fl = m.UInt32, m.Float
    K = cam.layout.k_fwd
    tile, pixs = _lane_pixels(K, cam, bins.n_tiles)
    start = dr.gather(U, bins.start, tile)
    end = dr.gather(U, bins.end, tile)

    cond = _entries_left(end)

    def body(i, S):
        s4 = i * 4
        g0 = dr.gather(m.Array4f, G, s4)
        g1 = dr.gather(m.Array4f, G, s4 + 1)
        g2 = dr.gather(m.Array4f, G, s4 + 2)
        S = [list(st) for st in S]
        for k, pk in enumerate(pixs):
            T, done, md, o1, d1 = S[k]
            _, _, _, _, _, alpha, ok = _surfel_alpha(g0, g1, pk["fpx"], pk["fpy"])
            tT = T * (1.0 - alpha)
            ok = ok & ~done
            stop = ok & (tT < T_MIN)  # forward_kernel drops this surfel and stops
            ok = ok & ~stop
            first = ok & (o1 == 0)
            cross = ok & (tT < level)
            d, _ = _surfel_depth(g1, g2, pk["rx"], pk["ry"])
            S[k] = [dr.select(ok, tT, T), done | stop | cross, dr.select(cross, d, md),
                    dr.select(first, g1.y, o1), dr.select(first, d, d1)]
        return i + 1, S

    S0 = [[Fl(1.0), ~pk["inside"], Fl(0.0), Fl(0.0), Fl(0.0)] for pk in pixs]
    _, S = dr.while_loop(state=(U(start), S0), cond=cond, body=body)
    out = dr.zeros(Fl, cam.H * cam.W)
    out_o = dr.zeros(Fl, cam.H * cam.W)
    out_d1 = dr.zeros(Fl, cam.H * cam.W)

    def write(pix, inside, S):
        for k in range(K):
            dr.scatter(out, S[k][2], pix[k], active=inside[k])
            dr.scatter(out_o, S[k][3], pix[k], active=inside[k])
            dr.scatter(out_d1, S[k][4], pix[k], active=inside[k])

    fused(tile >= 0, write, [pk["pix"] for pk in pixs], [pk["inside"] for pk in pixs], S)
    with vector_gathers():
        dr.eval(out, out_o, out_d1)
    return out, out_o, out_d1


def _capacity(n: int) -> int:
    """Smallest 2^k or 1.5 * 2^k >= n (at least 1024)."""
    c = 1024
    while c < n:
        c = c * 3 // 2 if (c & (c - 1)) == 0 else (c // 3) * 4
    return c


def _grad_width(C: int) -> int:
    """Values per surfel in the packed gradient buffer: 13 geometry + C features, padded to 2^k."""
    v = 13 + C
    return 1 << (v - 1).bit_length()


def backward_kernel(G, N, F, C, bins: Bins, cam: CameraParams, bg, saved, grads):
    """Back-to-front gradient pass from the stored final T.

    Returns the packed gradient buffer [N * V] (V = _grad_width(C)), per surfel
    (x, y, conic_a, conic_b, conic_c, opacity, qmin, m_x, m_y, m_z, n_x, n_y, n_z, f_0 .. f_C-1, 0...).
    """
    m = _b.ad()
    U, Fl = m.UInt32, m.Float
    T_fin, last_all, tile_last = saved
    gF, gA, gD, gN = grads[:4]
    gD2 = grads[4] if len(grads) > 4 else None
    K = cam.layout.k_bwd
    V = _grad_width(C)
    used = dr.select(tile_last > bins.start, tile_last - bins.start, 0)  # the entries each tile walks back
    tile, pixs = _lane_pixels(K, cam, bins.n_tiles, balanced_tiles(used, bins.n_tiles))
    start = dr.gather(U, bins.start, tile)
    jstart = dr.gather(U, tile_last, tile)
    ids = bins.ids

    for pk in pixs:
        inside, pix, tm = pk["inside"], pk["pix"], pk["tm"]
        pk["T0"] = dr.gather(Fl, T_fin, tm)
        pk["last"] = dr.gather(U, last_all, tm)
        pk["gf"] = [dr.gather(Fl, gF, pix * C + c, active=inside) for c in range(C)]
        pk["ga"] = dr.gather(Fl, gA, pix, active=inside)
        pk["gd"] = dr.gather(Fl, gD, pix, active=inside)
        pk["gd2"] = dr.gather(Fl, gD2, pix, active=inside) if gD2 is not None else None
        pk["gn"] = [dr.gather(Fl, gN, pix * 3 + j, active=inside) for j in range(3)]
        gR0 = Fl(0)
        for c in range(C):
            gR0 = gR0 + pk["gf"][c] * bg[c]
        pk["gR0"] = dr.select(inside, gR0, 0.0)

    # ReduceMode.Expand bakes the target's size into the kernel (per-thread copies), so the buffer
    # has a bucketed capacity instead of exactly N rows: a new N recompiles only across a bucket.
    mode = _reduce_mode()
    dB = dr.zeros(Fl, V * (_capacity(N) if mode == dr.ReduceMode.Expand else N))

    def cond(j, Ts, gRs):
        return j > start

    def body(j, Ts, gRs):
        i = j - 1
        sid = dr.gather(U, ids, i)
        s4 = i * 4  # GE rows are in list order (streamed backwards); gradients still go to row sid
        g0 = dr.gather(m.Array4f, G, s4)
        g1 = dr.gather(m.Array4f, G, s4 + 1)
        oks, geo = [], []
        any_ok = m.Bool(False)
        for k, pk in enumerate(pixs):
            dx, dy, power, Gs, oG, alpha, ok = _surfel_alpha(g0, g1, pk["fpx"], pk["fpy"])
            ok = ok & pk["inside"] & (i < pk["last"])
            oks.append(ok)
            geo.append((dx, dy, Gs, oG, alpha))
            any_ok = any_ok | ok

        def take(Ts, gRs):
            g2 = dr.gather(m.Array4f, G, s4 + 2)
            g3 = dr.gather(m.Array4f, G, s4 + 3)
            f = _features(F, C, sid, g1, g2, g3)
            z = Fl(0)
            gx = gy = gca = gcb = gcc = go = gq = gm0 = gm1 = gm2 = gn0 = gn1 = gn2 = z
            gfs = [z] * C
            Ts, gRs = list(Ts), list(gRs)
            for k, pk in enumerate(pixs):
                ok = oks[k]
                dx, dy, Gs, oG, alpha = geo[k]
                d, clamped = _surfel_depth(g1, g2, pk["rx"], pk["ry"])
                Ti = Ts[k] / (1.0 - alpha)
                w = dr.select(ok, alpha * Ti, 0.0)
                gv = pk["ga"] + pk["gd"] * d + pk["gn"][0] * g3.x + pk["gn"][1] * g3.y + pk["gn"][2] * g3.z
                for c in range(C):
                    gv = gv + pk["gf"][c] * f[c]
                gdd = pk["gd"]  # dL/dd per unit weight: from D, and with depth2 from sum w d² (2 d)
                if pk["gd2"] is not None:
                    gv = gv + pk["gd2"] * (d * d)
                    gdd = gdd + 2.0 * d * pk["gd2"]
                da = dr.select(ok, Ti * (gv - gRs[k]), 0.0)
                gRs[k] = dr.select(ok, alpha * gv + (1.0 - alpha) * gRs[k], gRs[k])
                Ts[k] = dr.select(ok, Ti, Ts[k])
                for c in range(C):
                    gfs[c] = gfs[c] + w * pk["gf"][c]
                gn0 = gn0 + w * pk["gn"][0]
                gn1 = gn1 + w * pk["gn"][1]
                gn2 = gn2 + w * pk["gn"][2]
                dinv = -(d * d) * (w * gdd)
                dm = dr.select(clamped, 0.0, dinv)
                gq = gq + dr.select(clamped, dinv, 0.0)
                gm0 = gm0 + dm * pk["rx"]
                gm1 = gm1 + dm * pk["ry"]
                gm2 = gm2 + dm
                through = ok & (oG < ALPHA_MAX)  # d min(oG, 0.99) = 0 once clamped
                go = go + dr.select(through, Gs * da, 0.0)
                dpow = dr.select(through, g1.y * da * Gs, 0.0)
                gca = gca - 0.5 * dx * dx * dpow
                gcc = gcc - 0.5 * dy * dy * dpow
                gcb = gcb - dx * dy * dpow
                gx = gx - (g0.z * dx + g0.w * dy) * dpow
                gy = gy - (g1.x * dy + g0.w * dx) * dpow
            vals = [gx, gy, gca, gcb, gcc, go, gq, gm0, gm1, gm2, gn0, gn1, gn2] + gfs
            vals += [z] * (V - len(vals))
            dr.scatter_add(dB, m.ArrayXf(vals), sid, mode=mode)  # one packed V-wide scatter
            return Ts, gRs

        def skip(Ts, gRs):
            return Ts, gRs

        Ts, gRs = dr.if_stmt(args=(Ts, gRs), cond=any_ok, true_fn=take, false_fn=skip)
        return j - 1, Ts, gRs

    state = (U(jstart), [pk["T0"] for pk in pixs], [pk["gR0"] for pk in pixs])
    dr.while_loop(state=state, cond=cond, body=body)
    with vector_gathers():
        dr.eval(dB)
    return dB


class RasterOp(dr.CustomOp):
    """Forward: composite; backward: back-to-front gradients. Inputs are per-surfel screen data."""

    def eval(self, xy, conic, opacity, plane, qmin, normal, feats, C, bins, cam, bg, meta, depth2=False):
        m = _b.ad()
        self.C, self.bins, self.cam, self.bg, self.meta, self.depth2 = C, bins, cam, bg, meta, depth2
        self.N = dr.width(opacity)
        self.G, self.F = pack(xy, conic, opacity, plane, qmin, normal, feats, C, bins.rank_of)
        dr.eval(self.G, self.F)
        self.GE = per_entry(self.G, bins.ids)
        outs, self.saved = forward_kernel(self.GE, self.F, C, bins, cam, bg, depth2)
        return outs

    def forward(self):
        raise NotImplementedError("polgs.raster: forward-mode AD through the rasterizer is not implemented; "
                                  "use dr.backward (reverse mode)")

    def backward(self):
        m = _b.ad()
        grads = self.grad_out()
        W, H, C = self.cam.width, self.cam.height, self.C
        # unused outputs may come back as scalar literals: broadcast them to full buffers
        sizes = (H * W * C, H * W, H * W, H * W * 3) + ((H * W,) if self.depth2 else ())
        grads = tuple(g if dr.width(g) == s else dr.zeros(m.Float, max(s, 1)) + g for g, s in zip(grads, sizes))
        dB = backward_kernel(self.GE, self.N, self.F, C, self.bins, self.cam, self.bg, self.saved, grads)
        V = _grad_width(C)
        iv = self.bins.rank_of * V  # dB rows are in depth-rank order
        g = [dr.gather(m.Float, dB, iv + k) for k in range(13)]
        gxy = m.Array2f(g[0], g[1])
        self.set_grad_in("xy", gxy)
        self.set_grad_in("conic", m.Array3f(g[2], g[3], g[4]))
        self.set_grad_in("opacity", g[5])
        self.set_grad_in("qmin", g[6])
        self.set_grad_in("plane", m.Array3f(g[7], g[8], g[9]))
        self.set_grad_in("normal", m.Array3f(g[10], g[11], g[12]))
        if C > 0:
            ic = dr.arange(m.UInt32, self.N * C)
            rows = dr.gather(m.UInt32, self.bins.rank_of, ic // C) * V
            self.set_grad_in("feats", dr.gather(m.Float, dB, rows + 13 + ic % C))
        if self.meta is not None:
            self.meta._add_xy_grad(gxy)

    def name(self):
        return "polgs.raster.rasterize"
