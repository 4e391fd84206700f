"""Environment cube map: face mapping, seamless edges and corners, gradients, lat-long round trips."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from _shading_backends import BACKENDS, use_backend
from polgs import envmap as E
from polgs.latlong import latlong_directions, mitsuba_latlong_directions, mitsuba_latlong_lookup


def V(m, a, f64=False):
    T = m.Array3f64 if f64 else m.Array3f
    a = np.asarray(a, np.float64 if f64 else np.float32).reshape(-1, 3)
    return T(a[:, 0], a[:, 1], a[:, 2])


def N(v):
    return np.stack([np.asarray(v[i].numpy(), np.float64) for i in range(3)], -1)


def unit(a):
    a = np.asarray(a, np.float64)
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def smooth_fn(d):
    """A smooth RGB function of the direction, inside (0, 1)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([0.5 + 0.3 * x, 0.5 + 0.2 * y * z + 0.1 * z, 0.4 + 0.25 * x * y + 0.2 * z * z], -1)


def test_face_mapping_round_trip():
    d = unit(np.random.default_rng(0).normal(size=(5000, 3)))
    f, s, t = E.dir_to_face_st(d[:, 0], d[:, 1], d[:, 2])
    assert np.all(np.abs(s) <= 1) and np.all(np.abs(t) <= 1)
    back = unit(np.stack(E.face_st_to_dir(f, s, t), -1))
    assert np.allclose(back, d, atol=1e-12)
    # major axis picks the face
    for k, axis in enumerate(np.eye(3)):
        assert E.dir_to_face_st(*axis)[0] == 2 * k and E.dir_to_face_st(*-axis)[0] == 2 * k + 1
    # a face's (s, t) = (+1, 0) / (0, +1) point at image right / down of the face, as in OpenGL
    assert np.allclose(E.face_st_to_dir(4, 1.0, 0.0), (1, 0, 1)) and np.allclose(E.face_st_to_dir(4, 0.0, 1.0), (0, -1, 1))
    # texel directions map back to their own texel
    R = 5
    td = E.texel_directions(R).reshape(-1, 3)
    f, s, t = E.dir_to_face_st(td[:, 0], td[:, 1], td[:, 2])
    row, col = np.floor((t + 1) / 2 * R).astype(int), np.floor((s + 1) / 2 * R).astype(int)
    assert np.array_equal(f * R * R + row * R + col, np.arange(6 * R * R))


def _documented_face(d):
    """docs/conventions.md, "Cube maps", written out: major axis the first largest |component| (x, y, z),
    + face where that component is >= 0 (a zero counts as positive)."""
    out = []
    for v in d:
        k = int(np.argmax(np.abs(v)))  # argmax keeps the first of equal values: x over y over z
        out.append(2 * k + (0 if v[k] >= 0 else 1))
    return np.array(out)


def test_face_ties_follow_the_docs_in_polgs_and_in_polsynths_gt():
    """Ties between axes, signed zeros and the zero direction: polgs's face choice (numpy and Dr.Jit) is the
    documented rule, and polsynth's cube lookup (the GT environment from KTX faces) picks the same face."""
    from polgs import backend
    from polsynth.envmap import cube_lookup

    signs = np.array([[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], float)
    ties = np.concatenate([signs * w for w in ([1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1], [1, 1, 0.5],
                                              [0.5, 1, 1], [1, 0.5, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0])])
    ties = np.concatenate([ties, [[0.0, 0.0, 0.0], [-0.0, 0.0, 0.0], [-0.0, -0.0, -0.0], [-0.0, 0.0, -1.0]],
                           np.random.default_rng(2).normal(size=(50, 3))])
    want = _documented_face(ties)
    assert set(want) == set(range(6))
    f, s, t = E.dir_to_face_st(ties[:, 0], ties[:, 1], ties[:, 2])
    np.testing.assert_array_equal(f, want)
    assert np.isfinite(s).all() and np.isfinite(t).all()
    assert f[-54] == 0 and s[-54] == 0 and t[-54] == 0  # the zero direction: the centre of +X
    m = backend.ad()
    fd, _, _ = E.dir_to_face_st(*(m.Float(ties[:, k].astype(np.float32)) for k in range(3)))
    np.testing.assert_array_equal(np.asarray(fd), want)
    # faces of constant, distinct values: the bilinear lookup returns the value of the face it picked
    faces = np.broadcast_to(np.arange(6, dtype=np.float64)[:, None, None, None], (6, 4, 4, 1))
    np.testing.assert_array_equal(cube_lookup(faces, ties)[:, 0], want)


def test_padding_tables_are_neighbours():
    """Every pad texel's source is the texel nearest to it on the sphere among the other faces."""
    R = 6
    tab = E.padding_tables(R)
    td = E.texel_directions(R).reshape(-1, 3)
    cp = (np.arange(R + 2) - 0.5) / R * 2 - 1
    for f in range(6):
        for i, j in itertools.product(range(R + 2), repeat=2):
            if 0 < i < R + 1 and 0 < j < R + 1:
                assert tab[0, f, i, j] == f * R * R + (i - 1) * R + (j - 1)
                continue
            p = unit(np.array(E.face_st_to_dir(f, cp[j], cp[i]), dtype=float))
            others = [k for k in range(6 * R * R) if k // (R * R) != f]
            dist = np.linalg.norm(td[others] - p, axis=1)
            corner = (i in (0, R + 1)) and (j in (0, R + 1))
            if not corner:
                assert tab[0, f, i, j] == others[int(np.argmin(dist))]
            else:  # own corner texel and the nearest texel on each of the two neighbouring faces
                srcs = set(tab[:, f, i, j].tolist())
                assert len(srcs) == 3 and len({s // (R * R) for s in srcs}) == 3


@pytest.mark.parametrize("name", BACKENDS)
def test_seamless_edges_and_corners_random_texels(name):
    """C0 continuity for arbitrary (random) texels: a seam would show O(1) jumps."""
    m = use_backend(name)
    R = 8
    em = E.EnvironmentCubemap(R, activation="none", texels=np.random.default_rng(1).uniform(size=(6, R, R, 3)))
    eps = 1e-5
    lam = np.linspace(-0.999, 0.999, 101)
    pts_a, pts_b = [], []
    # the 12 cube edges: two coordinates at +-1, one free; step off the edge into each face
    for ax in range(3):
        o1, o2 = [k for k in range(3) if k != ax]
        for sa, sb in itertools.product((1, -1), repeat=2):
            e = np.zeros((lam.size, 3))
            e[:, ax] = lam
            e[:, o1], e[:, o2] = sa, sb
            a, b = e.copy(), e.copy()
            a[:, o1] *= 1 - eps  # into the face of axis o2
            b[:, o2] *= 1 - eps  # into the face of axis o1
            pts_a.append(a)
            pts_b.append(b)
    va = N(em.lookup(V(m, np.concatenate(pts_a))))
    vb = N(em.lookup(V(m, np.concatenate(pts_b))))
    assert np.abs(va - vb).max() < 1e-3, np.abs(va - vb).max()
    # the 8 corners: one step into each of the three faces agrees, and equals the mean of 3 texels
    for sx, sy, sz in itertools.product((1, -1), repeat=3):
        c = np.array([sx, sy, sz], float)
        probes = np.stack([c * np.where(np.arange(3) == k, 1.0, 1 - eps) for k in range(3)])
        vals = N(em.lookup(V(m, probes)))
        assert np.abs(vals - vals[0]).max() < 1e-3
    # sanity: a jump across a texel boundary inside a face is O(1) with these texels
    inner = N(em.lookup(V(m, [[0.251, 0.0, 1.0], [0.249 + 0.25, 0.0, 1.0]])))
    assert np.abs(inner[0] - inner[1]).max() > 1e-3


@pytest.mark.parametrize("name", BACKENDS)
def test_smooth_map_reproduced(name):
    m = use_backend(name)
    R = 32
    td = E.texel_directions(R)
    em = E.EnvironmentCubemap(R, activation="none", texels=smooth_fn(td))
    d = unit(np.random.default_rng(2).normal(size=(4000, 3)))
    err = np.abs(N(em.lookup(V(m, d))) - smooth_fn(d)).max()
    assert err < 3e-3, err
    # and neighbouring directions straddling any edge give nearly equal values
    em_s = E.EnvironmentCubemap.from_latlong(np.full((8, 16, 3), 0.3), R)
    assert np.allclose(N(em_s.lookup(V(m, d))), 0.3, atol=1e-4)


@pytest.mark.parametrize("name", BACKENDS)
def test_gradients_vs_finite_differences(name):
    m = use_backend(name)
    import drjit as dr

    R = 4
    rng = np.random.default_rng(3)
    raw = rng.normal(size=(6, R, R, 3))
    d = unit(rng.normal(size=(300, 3)))
    w = rng.normal(size=(300, 3))

    def f(raw_np, dirs_np):
        em = E.EnvironmentCubemap(R, texels=raw_np, dtype="float64")
        with dr.suspend_grad():
            return float(dr.sum(dr.sum(V(m, w, True) * em.lookup(V(m, dirs_np, True))), axis=None)[0])

    em = E.EnvironmentCubemap(R, texels=raw, dtype="float64")
    dirs = V(m, d, True)
    dr.enable_grad(em.texels, dirs)
    y = dr.sum(dr.sum(V(m, w, True) * em.lookup(dirs)), axis=None)
    dr.backward_from(y)
    g = dr.grad(em.texels).numpy().reshape(raw.shape)
    h = 1e-6
    for k in rng.choice(raw.size, 40, replace=False):
        e = np.zeros(raw.size)
        e[k] = h
        fd = (f(raw + e.reshape(raw.shape), d) - f(raw - e.reshape(raw.shape), d)) / (2 * h)
        assert abs(g.reshape(-1)[k] - fd) < 1e-6 + 1e-6 * abs(fd), (k, g.reshape(-1)[k], fd)
    assert np.abs(g).sum() > 0
    # w.r.t. the direction (through the bilinear weights), a few directions off texel lines
    gd = N(dr.grad(dirs))
    for i in range(5):
        for j in range(3):
            e = np.zeros_like(d)
            e[i, j] = h
            fd = (f(raw, d + e) - f(raw, d - e)) / (2 * h)
            assert abs(gd[i, j] - fd) < 1e-5 + 1e-5 * abs(fd), (i, j, gd[i, j], fd)


@pytest.mark.parametrize("name", BACKENDS)
def test_latlong_round_trip(name):
    use_backend(name)
    H, W = 64, 128
    img = smooth_fn(mitsuba_latlong_directions(height=H, width=W))
    em = E.EnvironmentCubemap.from_latlong(img, resolution=32, convention="mitsuba")
    back = em.to_latlong(H, W, convention="mitsuba")
    assert back.shape == (H, W, 3) and back.dtype == np.float32
    assert np.abs(back - img).max() < 5e-3, np.abs(back - img).max()
    # polgs convention (world z up, polgs.latlong): the same world function, the same texels
    img_p = smooth_fn(latlong_directions(height=H, width=W))
    em_p = E.EnvironmentCubemap.from_latlong(img_p, resolution=32)
    assert np.abs(em_p.texel_values() - em.texel_values()).max() < 5e-3
    assert np.abs(em_p.to_latlong(H, W) - img_p).max() < 5e-3
    # with a rotation: the same world function survives any to_world
    a = np.radians(40)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    img_r = smooth_fn(mitsuba_latlong_directions(height=H, width=W, to_world=Rx))
    em_r = E.EnvironmentCubemap.from_latlong(img_r, resolution=32, to_world=Rx, convention="mitsuba")
    assert np.abs(em_r.texel_values() - em.texel_values()).max() < 5e-3
    assert np.abs(em_r.to_latlong(H, W, to_world=Rx, convention="mitsuba") - img_r).max() < 5e-3


def test_latlong_matches_mitsuba_envmap():
    """Lat-long convention equals Mitsuba 3's envmap emitter (skipped without Mitsuba)."""
    mi = pytest.importorskip("mitsuba")
    import drjit as dr

    mi.set_variant("scalar_rgb")
    H, W = 16, 32
    img = np.random.default_rng(4).uniform(0.1, 1, size=(H, W, 3)).astype(np.float32)
    a = np.radians(30)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    M = np.eye(4)
    M[:3, :3] = Rz
    em = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(img), "to_world": mi.ScalarTransform4f(M.tolist())})
    d = unit(np.random.default_rng(5).normal(size=(50, 3)))
    # and at the seam: local u = atan2(x, -z) / 2π near 0 and 1, i.e. world directions either side of it
    eps = np.array([-1e-3, -0.02, 1e-3, 0.02])
    seam_local = unit(np.stack([eps, np.array([0.3, -0.5, 0.1, 0.7]), -np.ones(4)], -1))
    d = np.concatenate([d, seam_local @ Rz.T])
    ours = mitsuba_latlong_lookup(img, d, to_world=Rz)
    for k in range(len(d)):
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.wi = mi.Vector3f(*(-d[k]))
        assert np.allclose(np.array(em.eval(si)), ours[k], atol=1e-3), k


def test_reflect():
    d = unit(np.array([[1.0, -1.0, 0.0]]))
    n = np.array([[0.0, 1.0, 0.0]])
    assert np.allclose(E.reflect(d, n), unit(np.array([[1.0, 1.0, 0.0]])))


@pytest.mark.parametrize("name", BACKENDS)
def test_hdr_exp_activation_keeps_radiance_above_one(name):
    """The exp activation (physically based lobe) stores HDR radiance: a sky of radiance up to 50 survives
    the lat-long -> cube -> lat-long round trip (the sigmoid would cap it below 1), and gradients reach
    the raw texels through exp."""
    import drjit as dr

    m = use_backend(name)
    H, W = 32, 64
    from polgs.latlong import latlong_directions as polgs_dirs

    d = polgs_dirs(height=H, width=W)
    img = 0.2 + 50.0 * np.clip(d[..., 2:3], 0, 1) ** 4 * np.ones(3)
    em = E.EnvironmentCubemap.from_latlong(img, resolution=32, activation="exp")
    assert em.texel_values().max() > 40
    back = em.to_latlong(H, W)
    rel = np.abs(back - img) / img
    assert np.median(rel) < 0.02 and back.max() > 40
    sig = E.EnvironmentCubemap.from_latlong(img, resolution=32, activation="sigmoid")
    assert sig.texel_values().max() < 1.0
    dr.enable_grad(em.texels)
    v = em.lookup(m.Array3f(0.0, 0.0, 1.0))
    dr.backward(v[0])
    g = dr.grad(em.texels).numpy()
    assert g.max() > 1.0  # d exp(x)/dx = exp(x) ~ 50 at the zenith texels (bilinear weights sum to 1)
    with pytest.raises(ValueError, match="activation"):
        E.EnvironmentCubemap(4, activation="relu")
