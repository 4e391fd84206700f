"""Fresnel coefficients of a smooth dielectric and the degrees of polarization PolGS needs.

Why: the PolGS pBRDF (docs/conventions.md, "The pBRDF in the per-pixel frame") weights the polarized part of the diffuse and the specular
Stokes vectors by rho_d and rho_s, functions of the angle between the normal and the view
direction. These formulas are written once as generic array code (numpy float64 *or* Dr.Jit AD
arrays, see `polgs._xp`) and expressed in cosines, so the pBRDF can pass n.o directly and never
differentiate through acos (whose derivative is infinite at theta = 0).

Conventions
- `eta` is the relative index n_inside / n_outside (1.5 for glass/plastic in air).
- Reflectances/transmittances are *power* coefficients; T = 1 - R (energy conservation).
- rho_s(theta) = (R_perp - R_par) / (R_perp + R_par) >= 0 for light reflected at the outside
  angle theta; the specular Stokes vector is polarized perpendicular to the plane of incidence
  (AoP = phi + 90 deg).
- rho_d(theta) is the degree of polarization of light transmitted out of the body at the outside
  (exitance) angle theta; the inside angle follows from Snell, sin(theta_in) = sin(theta) / eta.
  Transmitted light is polarized *parallel* to the plane of incidence (T_par > T_perp), so the
  signed ratio (T_perp - T_par) / (T_perp + T_par) is <= 0. `rho_d_cos` returns its magnitude
  (T_par - T_perp) / (T_par + T_perp) >= 0, which is what the diffuse Stokes vector
  [1, rho_d cos 2phi, rho_d sin 2phi] with AoP = phi needs (docs/conventions.md, the pBRDF section's
  "Sign note": with the signed ratio the AoP would be phi + 90 deg, contradicting Mitsuba's renders).
  The official PolGS code keeps the signed T_-/T_+ and compensates with its own frame signs.
- rho_d is computed from the amplitude ratio (D_s^2 - D_p^2) / (D_s^2 + D_p^2), with
  D_s = cos(theta) + eta cos(theta_in), D_p = eta cos(theta) + cos(theta_in), which equals the
  Fresnel-transmittance ratio but has no 0/0 at grazing exitance (where T_perp = T_par = 0).
  It matches Atkinson & Hancock (2006), eq. for the diffuse DoP.

Gradients are finite (no NaN) on the whole closed range theta in [0, pi/2] for eta > 1.
"""

from __future__ import annotations

from polgs._xp import TINY, xp


def _clamp01(c, ops):
    return ops.minimum(ops.maximum(c, 0.0), 1.0)


def snell_cos(cos_outside, eta: float = 1.5):
    """Cosine of the refracted angle inside a medium of relative index eta (> 1: no total reflection).

    cos_outside: cosine of the angle in the outside medium, any shape; returns the same shape.
    """
    ops = xp(cos_outside)
    c = _clamp01(ops.asarray(cos_outside), ops)
    sin2_t = (1.0 - c * c) / (eta * eta)
    return ops.sqrt(ops.maximum(1.0 - sin2_t, TINY))


def fresnel(cos_i, eta: float = 1.5):
    """Power Fresnel coefficients (R_perp, R_par, T_perp, T_par) at a smooth interface.

    Light travels in a medium of index 1 and meets a medium of relative index `eta` at incidence
    cosine `cos_i` (clamped to [0, 1]). eta < 1 (light leaving a denser body) gives total internal
    reflection past the critical angle (R = 1, T = 0). perp = s (TE), par = p (TM).
    """
    ops = xp(cos_i)
    c = _clamp01(ops.asarray(cos_i), ops)
    sin2_t = (1.0 - c * c) / (eta * eta)
    tir = sin2_t >= 1.0
    # the max() keeps sqrt's derivative finite in the TIR branch that `where` discards
    ct = ops.sqrt(ops.maximum(1.0 - sin2_t, TINY))
    r_s = (c - eta * ct) / ops.maximum(c + eta * ct, TINY)
    r_p = (eta * c - ct) / ops.maximum(eta * c + ct, TINY)
    R_perp = ops.where(tir, 1.0, r_s * r_s)
    R_par = ops.where(tir, 1.0, r_p * r_p)
    return R_perp, R_par, 1.0 - R_perp, 1.0 - R_par


def rho_s_cos(cos_theta, eta: float = 1.5):
    """Specular degree of polarization (R_perp - R_par)/(R_perp + R_par) at view cosine cos_theta."""
    ops = xp(cos_theta)
    R_perp, R_par, _, _ = fresnel(cos_theta, eta)
    return (R_perp - R_par) / ops.maximum(R_perp + R_par, TINY)


def rho_d_cos(cos_theta, eta: float = 1.5):
    """Diffuse degree of polarization (>= 0) of light leaving the body at outside cosine cos_theta.

    Equals (T_par - T_perp)/(T_par + T_perp) for transmission from inside (angle from Snell) to
    outside; see the module docstring for the sign and the grazing-safe form.
    """
    ops = xp(cos_theta)
    c = _clamp01(ops.asarray(cos_theta), ops)
    ci = snell_cos(c, eta)
    d_s = c + eta * ci
    d_p = eta * c + ci
    d_s2, d_p2 = d_s * d_s, d_p * d_p
    return (d_s2 - d_p2) / ops.maximum(d_s2 + d_p2, TINY)


def fresnel_plus_cos(cos_theta, eta: float = 1.5):
    """(R_plus, T_plus): unpolarized reflectance (R_perp + R_par)/2 and exit transmittance 1 - R_plus.

    These are the s0 weights of the paper's pBRDF (specular R_plus, diffuse T_plus) that the
    official code absorbs into the learned colours; T_plus uses reciprocity (the transmittance
    out of the body at outside angle theta equals the one into it).
    """
    R_perp, R_par, _, _ = fresnel(cos_theta, eta)
    R_plus = 0.5 * (R_perp + R_par)
    return R_plus, 1.0 - R_plus


def rho_s(theta, eta: float = 1.5):
    """rho_s as a function of the angle theta (radians) between normal and view direction."""
    return rho_s_cos(xp(theta).cos(xp(theta).asarray(theta)), eta)


def rho_d(theta, eta: float = 1.5):
    """rho_d as a function of the exitance angle theta (radians, outside the body)."""
    return rho_d_cos(xp(theta).cos(xp(theta).asarray(theta)), eta)


def brewster_angle(eta: float = 1.5) -> float:
    """Brewster angle atan(eta) in radians, where R_par = 0 and rho_s = 1."""
    import math

    return math.atan(eta)
