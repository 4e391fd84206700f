"""The trainer's pBRDF against Mitsuba's own `pplastic` render, through the trainer's input path.

A sphere of rough `pplastic` (both lobes on, alpha 0.1) is rendered by `polsynth render --split` for an
unrolled and a rolled camera. The views go through `load_views` / `to_device` as in training; with the GT
normals and the GT split as the lobes (C = diffuse s0 / T+, E = specular s0 / R+, the physically based
lobe), `pbrdf.shade` must reproduce Mitsuba's s1, s2: the same AoP, and the DoP within the error that the
microfacet lobe's spread of half vectors explains.
"""

import drjit as dr
import numpy as np
import pytest

from polgs import backend
from polgs import fresnel as F
from polgs.dataset import load_dataset
from polgs.pbrdf import shade
from polgs.stokes import angle_diff, aop, dop
from polgs.views import load_views, to_device

from polsynth_helpers import rolled_up, run_cli, sensor_xml, sphere_scene

ROUGH_PPLASTIC = ('<bsdf type="pplastic"><rgb name="diffuse_reflectance" value="0.5, 0.4, 0.3"/>'
                  '<float name="int_ior" value="1.5"/><float name="ext_ior" value="1"/>'
                  '<float name="alpha" value="0.1"/></bsdf>')


@pytest.fixture(scope="module")
def rough_sphere(tmp_path_factory):
    pytest.importorskip("mitsuba")
    tmp = tmp_path_factory.mktemp("pplastic")
    eye0, eye1, target = np.array([0.3, -4.0, 0.8]), np.array([-3.2, 2.0, 1.5]), np.zeros(3)
    sensors = (sensor_xml(eye0, target, rolled_up(eye0, target, 0.0), 48, 48)
               + sensor_xml(eye1, target, rolled_up(eye1, target, 30.0), 48, 48))
    xml = sphere_scene(tmp / "sphere.xml", ROUGH_PPLASTIC, sensors)
    assert run_cli("render", xml, "-o", tmp / "ds", "--spp", 128, "--max-depth", 2, "--split") == 0
    return load_dataset(tmp / "ds")


def test_shade_reproduces_mitsuba_pplastic(rough_sphere):
    backend.set_backend("llvm")
    m = backend.ad()
    ds = rough_sphere
    views = load_views(ds)
    for i, tv in enumerate(views):
        dv = to_device(tv)
        n = ds.normal(i).reshape(-1, 3)
        d = np.stack([dv.ray_d[k].numpy() for k in range(3)], -1).astype(np.float64)
        cos_t = np.clip(np.sum(n * -d, -1), 0, 1)
        r_plus, t_plus = F.fresnel_plus_cos(cos_t, 1.5)
        sd = ds.split_stokes(i, "diffuse")[0].reshape(-1, 3)
        ss = ds.split_stokes(i, "specular")[0].reshape(-1, 3)
        C = sd / np.maximum(t_plus, 1e-6)[:, None]
        E = ss / np.maximum(r_plus, 1e-6)[:, None]
        vec = lambda x: m.Array3f(*(np.ascontiguousarray(x[:, k].astype(np.float32)) for k in range(3)))  # noqa: E731
        sh = shade(vec(n), dv.ray_d, dv.up, vec(C), vec(E), eta=1.5, fresnel_weights=True)
        pred = [np.stack([x[k].numpy() for k in range(3)], -1).mean(-1) for x in (sh.s0, sh.s1, sh.s2)]
        gt = [tv.s[k].reshape(-1, 3).mean(-1) for k in range(3)]
        # the polarization of the split renders themselves (the same Monte Carlo samples as the lobes fed
        # in), so what remains is the model's error, not the noise between two renders
        both = ds.split_stokes(i, "diffuse")[:3] + ds.split_stokes(i, "specular")[:3]
        gt = [gt[0]] + [both[k].reshape(-1, 3).mean(-1) for k in (1, 2)]
        mask = ds.mask(i).reshape(-1)
        theta = np.degrees(np.arccos(cos_t))
        # the sphere's interior (away from the silhouette, where pixels mix object and background)
        sel = mask & (theta < 70) & (dop(*gt) > 0.03)
        assert sel.sum() > 200, sel.sum()
        # the split renders sum to the total (up to Monte Carlo noise: they are separate renders)
        ratio = np.median((pred[0] / gt[0])[sel])
        print(f"view {i}: s0 of the split / total, median {ratio:.4f}")
        assert abs(ratio - 1) < 0.02
        err_a = np.abs(np.degrees(angle_diff(aop(pred[1], pred[2]), aop(gt[1], gt[2]))))[sel]
        rel_dop = (np.abs(dop(*pred) - dop(*gt)) / dop(*gt))[sel]
        print(f"view {i}: AoP err median {np.median(err_a):.3f} p95 {np.percentile(err_a, 95):.3f} deg; "
              f"DoP rel err median {np.median(rel_dop):.4f} p95 {np.percentile(rel_dop, 95):.4f}")
        assert np.median(err_a) < 1.0 and np.percentile(err_a, 95) < 3.0
        assert np.median(rel_dop) < 0.1 and np.percentile(rel_dop, 95) < 0.3
        # a wrong sign convention (the specular AoP on the diffuse branch) would fail the same check
        err_flip = np.abs(np.degrees(angle_diff(aop(-pred[1], -pred[2]), aop(gt[1], gt[2]))))[sel]
        assert np.median(err_flip) > 45
