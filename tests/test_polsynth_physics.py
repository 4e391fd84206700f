"""Physics of polsynth datasets against Fresnel theory (docs/conventions.md, "The pBRDF in the per-pixel frame").

A sphere under a constant environment, rendered through `polsynth render` into a dataset, then read
back with polgs's reader: with the dataset's own normals and cameras, phi = atan2(n.y_m, n.x_m)
(stokes_frame) and theta = acos(n.o),
  diffuse-only pplastic (eta 1.5):  AoP = phi,       DoP = rho_d(theta)
  mirror conductor (eta 1.5, k 0):  AoP = phi + 90,  DoP = rho_s(theta)
for an unrolled and a 25-degree-rolled camera.
"""

import numpy as np
import pytest

from polgs.camera import stokes_frame
from polgs.dataset import load_dataset
from polgs.stokes import angle_diff, aop, dop

from polsynth_helpers import DIFFUSE_PPLASTIC, MIRROR_CONDUCTOR, rolled_up, run_cli, sensor_xml, sphere_scene

ETA = 1.5


def rho_diffuse(theta, n=ETA):
    """DoP of light leaving a dielectric body after subsurface depolarization (Atkinson & Hancock 2006)."""
    s2 = np.sin(theta) ** 2
    return ((n - 1 / n) ** 2 * s2) / (2 + 2 * n ** 2 - (n + 1 / n) ** 2 * s2 + 4 * np.cos(theta) * np.sqrt(n ** 2 - s2))


def rho_specular(theta, n=ETA):
    """DoP of unpolarized light specularly reflected by a dielectric (Atkinson & Hancock 2006)."""
    s2 = np.sin(theta) ** 2
    return (2 * s2 * np.cos(theta) * np.sqrt(n ** 2 - s2)) / (n ** 2 - s2 - n ** 2 * s2 + 2 * s2 ** 2)


def _fresnel_rs_rp(theta, n):
    ct = np.cos(theta)
    st = np.sin(theta) / n
    cT = np.sqrt(1 - st ** 2)
    rs = (ct - n * cT) / (ct + n * cT)
    rp = (n * ct - cT) / (n * ct + cT)
    return rs ** 2, rp ** 2


def test_closed_forms_match_fresnel_coefficients():
    """The two closed forms agree with (R_s - R_p)/(R_s + R_p) and (T_p - T_s)/(T_p + T_s) built from
    the Fresnel amplitude coefficients (p-polarized light is transmitted better, so the diffuse AoP is
    parallel to the plane of incidence, phi, and the specular one perpendicular, phi + 90)."""
    th = np.radians(np.linspace(1, 89, 50))
    Rs, Rp = _fresnel_rs_rp(th, ETA)
    np.testing.assert_allclose(rho_specular(th), (Rs - Rp) / (Rs + Rp), atol=1e-12)
    Ts, Tp = 1 - Rs, 1 - Rp  # transmission at the outside angle theta equals exit transmission (reciprocity)
    np.testing.assert_allclose(rho_diffuse(th), (Tp - Ts) / (Tp + Ts), atol=1e-12)


@pytest.fixture(scope="module", params=["diffuse", "mirror"])
def sphere_dataset(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(f"phys_{request.param}")
    eye0, eye1, target = np.array([0.3, -4.0, 0.8]), np.array([-3.2, 2.0, 1.5]), np.zeros(3)
    sensors = (sensor_xml(eye0, target, rolled_up(eye0, target, 0.0), 64, 64)
               + sensor_xml(eye1, target, rolled_up(eye1, target, 25.0), 64, 64))
    bsdf = DIFFUSE_PPLASTIC if request.param == "diffuse" else MIRROR_CONDUCTOR
    xml = sphere_scene(tmp / "sphere.xml", bsdf, sensors)
    assert run_cli("render", xml, "-o", tmp / "ds", "--spp", 48, "--max-depth", 2) == 0
    return request.param, load_dataset(tmp / "ds")


def _interior(mask, k=2):
    m = mask.copy()
    for _ in range(k):
        m[1:] &= m[:-1]; m[:-1] &= m[1:]; m[:, 1:] &= m[:, :-1]; m[:, :-1] &= m[:, 1:]  # noqa: E702
    return m


def test_sphere_aop_dop_match_fresnel(sphere_dataset):
    kind, ds = sphere_dataset
    assert len(ds) == 2
    for i in range(len(ds)):
        cam = ds.views[i].camera
        s = ds.stokes(i).mean(-1)  # [4, H, W], grey
        n = ds.normal(i).astype(np.float64)
        mask = _interior(ds.mask(i))
        _, d = cam.pixel_rays()
        x_m, y_m = stokes_frame(d, cam.up_world)
        o = -d
        phi = np.arctan2(np.sum(n * y_m, -1), np.sum(n * x_m, -1))
        theta = np.arccos(np.clip(np.sum(n * o, -1), -1, 1))
        sel = mask & (theta < np.radians(70))
        assert sel.sum() > 300
        a, p = aop(s[1], s[2]), dop(s[0], s[1], s[2])
        if kind == "diffuse":
            p_ref, a_ref = rho_diffuse(theta), phi
        else:
            p_ref, a_ref = rho_specular(theta), phi + np.pi / 2
        # AoP where the polarization is strong enough to define it
        strong = sel & (p_ref > 0.02)
        err_a = np.degrees(np.abs(angle_diff(a[strong], a_ref[strong])))
        print(kind, i, "AoP err median/95%", np.median(err_a), np.percentile(err_a, 95), "DoP err median/95%",
              np.median(np.abs(p[sel] - p_ref[sel])), np.percentile(np.abs(p[sel] - p_ref[sel]), 95))
        assert np.median(err_a) < 0.25 and np.percentile(err_a, 95) < 0.5, (kind, i, np.median(err_a))
        err_p = np.abs(p[sel] - p_ref[sel])
        assert np.percentile(err_p, 95) < 0.01, (kind, i, np.median(err_p))
    # the second camera really is rolled (its up vector leaves the world-z plane of its view axis)
    up = ds.views[1].camera.up_world
    fwd = ds.views[1].camera.w2c[2, :3]
    zero_roll_up = np.array([0, 0, 1.0]) - fwd * fwd[2]
    zero_roll_up /= np.linalg.norm(zero_roll_up)
    assert abs(np.degrees(np.arccos(np.clip(up @ zero_roll_up, -1, 1))) - 25.0) < 0.1
