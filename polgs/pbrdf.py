"""Per-pixel polarimetric shading of PolGS: Stokes s0, s1, s2 from normal, view ray and colours.

Why: PolGS supervises geometry with the polarization state. Given the rasterized (blended) world
normal, the pixel's ray, the diffuse colour C and the specular radiance L_r (looked up in the
environment cubemap along the reflected ray), the pBRDF (docs/conventions.md, "The pBRDF in the per-pixel frame") gives, per RGB channel,

    s = C * [1, rho_d cos 2phi, rho_d sin 2phi] + L_r * [1, -rho_s cos 2phi, -rho_s sin 2phi]

in the dataset's per-pixel Stokes frame x_m = normalize(d x u_c), y_m = (-d) x x_m, with
phi = atan2(n.y_m, n.x_m) and theta = acos(n.o), o = -d (rho_d >= 0, see polgs.fresnel).
cos 2phi and sin 2phi come from the projected components a = n.x_m, b = n.y_m as
(a^2 - b^2)/(a^2 + b^2) and 2ab/(a^2 + b^2), and theta enters only through cos theta = n.o, so
there is no atan2/acos to differentiate and the gradient stays finite at a = b = 0 (normal facing
the camera, where rho = 0 anyway) and for a zero-length blended normal.

Official PolGS code (gaussian_renderer/__init__.py, utils/polarization_utils.py), read and checked:
- s0 = C + L_r: the Fresnel weights T_o+ (diffuse) and R+ (specular) of the paper's pBRDF are not
  applied; they are absorbed into the learned colour and cubemap. Here `fresnel_weights=False`
  (default) does the same; True multiplies the diffuse by T+ = 1 - R+ and the specular by R+.
- s1, s2 are built from *detached* C and L_r (the whole L_r, including its dependence on the
  normal through the reflected direction), so the Stokes loss only moves geometry through the
  Fresnel/angle factors: `detach_pol_colors=True` reproduces that. s0 keeps full gradients.
- The specular term (s0 included) is zeroed where n.o <= 1e-7 (`clip_spec=True`):
  here it is always zeroed where n.o <= 0.
- Their frame is built from world z (x_o = normalize(-o_y, o_x, 0), y_o = x_o x o) and their
  phi_o = atan2(-n.x_o, n.y_o); with their signed T-/T+ < 0 this is the same physics as here, but
  breaks for cameras looking along world z. Here the frame is the dataset's (camera up vector).
- They use the *unnormalized* blended normal in n.o and in the reflection; here n is normalized
  (safely) before use, so partially transparent pixels do not fake grazing angles.
- eta is fixed to 1.5 there; here it is an argument (a Python float).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import drjit as dr
import numpy as np

from polgs import fresnel as F
from polgs._xp import TINY, array_module, safe_normalize, unravel
from polgs.camera import stokes_frame


# ---------------------------------------------------------------------------------- Dr.Jit kernels
def _vec_type(x):
    if not dr.is_array_v(x) or dr.size_v(x) != 3:
        raise TypeError(f"expected a Dr.Jit 3-vector array (e.g. Array3f), got {type(x).__name__}")
    return type(x)


def _as_vec(v, T):
    if dr.is_array_v(v):
        return v
    v = np.asarray(v, dtype=np.float64).reshape(3)
    return T(float(v[0]), float(v[1]), float(v[2]))


def polarization_factors(normal, ray_d, up, eta: float = 1.5):
    """Angle factors of the pBRDF for Dr.Jit 3-vectors [N].

    Returns (cos_theta, cos2phi, sin2phi, rho_d, rho_s), each a Float [N]; cos_theta = n.o is not
    clamped (negative for back-facing normals), the rho's use max(cos_theta, 0).
    """
    n = safe_normalize(normal)
    d = safe_normalize(ray_d)
    x_m, y_m = stokes_frame(d, _as_vec(up, _vec_type(d)))
    a = dr.dot(n, x_m)
    b = dr.dot(n, y_m)
    r2 = dr.maximum(a * a + b * b, TINY)
    cos2phi = (a * a - b * b) / r2
    sin2phi = 2.0 * a * b / r2
    cos_theta = -dr.dot(n, d)
    c = dr.maximum(cos_theta, 0.0)
    return cos_theta, cos2phi, sin2phi, F.rho_d_cos(c, eta), F.rho_s_cos(c, eta)


@dataclass
class Shading:
    """The pBRDF's output per pixel (each Array3f [N], RGB): Stokes s0, s1, s2 and the s0 of each lobe."""

    s0: Any
    s1: Any
    s2: Any
    diffuse: Any  # s0 of the diffuse lobe (C, or C T+ with Fresnel weights)
    specular: Any  # s0 of the specular lobe (L_r, or R+ E with Fresnel weights)
    polarized: Any  # signed polarized radiance rho_d C - rho_s L (> 0: the diffuse AoP phi wins)


def shade(
    normal,  # Array3f [N], world normal, any length (normalized here; 0 allowed)
    ray_d,  # Array3f [N], world ray direction camera -> scene
    up,  # Array3f [1 or N] or a 3-sequence: the camera's up vector in world coordinates
    diffuse,  # Array3f [N], RGB diffuse colour C
    specular,  # Array3f [N], RGB specular radiance (L_r; the incident radiance E with fresnel_weights)
    *,
    eta: float = 1.5,
    detach_pol_colors: bool = False,
    fresnel_weights: bool = False,
) -> Shading:
    """The PolGS pBRDF in the dataset frame; see `render_stokes` for the options."""
    T = _vec_type(normal)
    up = _as_vec(up, T)
    cos_theta, c2, s2, rho_d, rho_s = polarization_factors(normal, ray_d, up, eta)
    if fresnel_weights:
        r_plus, t_plus = F.fresnel_plus_cos(dr.maximum(cos_theta, 0.0), eta)
        w_d, w_s = t_plus, r_plus
    else:
        w_d, w_s = 1.0, 1.0
    w_s = dr.select(cos_theta > 0.0, w_s, 0.0)  # no specular lobe where n.o <= 0 (official)
    C = diffuse * w_d
    L = specular * w_s
    Cp = dr.detach(C) if detach_pol_colors else C
    Lp = dr.detach(L) if detach_pol_colors else L
    p_d = rho_d * Cp  # polarized diffuse radiance
    p_s = rho_s * Lp  # polarized specular radiance
    p = p_d - p_s
    return Shading(C + L, p * c2, p * s2, C, L, p)


def render_stokes(
    normal,  # Array3f [N], world normal, any length (normalized here; 0 allowed)
    ray_d,  # Array3f [N], world ray direction camera -> scene
    up,  # Array3f [1 or N] or a 3-sequence: the camera's up vector in world coordinates
    diffuse,  # Array3f [N], RGB diffuse colour C
    specular,  # Array3f [N], RGB specular radiance L_r
    *,
    eta: float = 1.5,
    detach_pol_colors: bool = False,
    fresnel_weights: bool = False,
):
    """Stokes (s0, s1, s2), each Array3f [N] (RGB), of the PolGS pBRDF in the dataset frame.

    detach_pol_colors: s1/s2 use dr.detach(C), dr.detach(L_r) (official code: the Stokes loss
    then moves only geometry). fresnel_weights: s0 weights T+ (diffuse) and R+ (specular) instead of
    1 (official: absorbed, False); then `specular` is the incident radiance E along the mirror
    direction and the same Fresnel terms weight s1/s2 (the physically based lobe, docs/method.md).
    The specular term is zero where n.o <= 0 (official).
    """
    sh = shade(normal, ray_d, up, diffuse, specular, eta=eta, detach_pol_colors=detach_pol_colors,
               fresnel_weights=fresnel_weights)
    return sh.s0, sh.s1, sh.s2


# ------------------------------------------------------------------------------ image conveniences
def image_to_vec3(img):
    """TensorXf [H, W, 3] -> Array3f [H*W] (row-major pixels), differentiable."""
    if len(img.shape) != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an image tensor [H, W, 3], got shape {img.shape}")
    m = array_module(img)
    V = m.Array3f64 if "64" in type(img).__name__ else m.Array3f
    return unravel(V, img.array)


def vec3_to_image(v, height: int, width: int):
    """Array3f [H*W] -> TensorXf [H, W, 3], differentiable."""
    m = array_module(v)
    Tn = m.TensorXf64 if "64" in type(v).__name__ else m.TensorXf
    return Tn(dr.ravel(v), shape=(height, width, 3))


def render_stokes_image(normal, ray_d, up, diffuse, specular, **kwargs):
    """`render_stokes` on images: TensorXf [H, W, 3] inputs -> (s0, s1, s2) TensorXf [H, W, 3]."""
    H, W = normal.shape[0], normal.shape[1]
    vs = [image_to_vec3(t) for t in (normal, ray_d, diffuse, specular)]
    out = render_stokes(vs[0], vs[1], up, vs[2], vs[3], **kwargs)
    return tuple(vec3_to_image(s, H, W) for s in out)


# ----------------------------------------------------------------------------- float64 reference
def render_stokes_reference(
    normal: np.ndarray,  # [..., 3]
    ray_d: np.ndarray,  # [..., 3]
    up: Any,  # [3] or [..., 3]
    diffuse: np.ndarray,  # [..., 3] RGB
    specular: np.ndarray,  # [..., 3] RGB
    *,
    eta: float = 1.5,
    fresnel_weights: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obviously-correct float64 numpy twin of `render_stokes` (explicit atan2/acos), for tests.

    Returns s0, s1, s2 each [..., 3]. Normals of zero length, or parallel to the ray, have no azimuth and give s1 = s2 = 0.
    """
    n = np.asarray(normal, np.float64)
    d = np.asarray(ray_d, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    nl = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(nl > 0, n / np.where(nl > 0, nl, 1.0), 0.0)
    x_m, y_m = stokes_frame(d, np.broadcast_to(np.asarray(up, np.float64), d.shape))
    a, b = np.sum(n * x_m, -1)[..., None], np.sum(n * y_m, -1)[..., None]
    phi = np.arctan2(b, a)
    has_phi = (a * a + b * b) > TINY  # no azimuth: no polarization (as render_stokes)
    cos_t = np.sum(n * -d, -1)[..., None]
    theta = np.arccos(np.clip(cos_t, 0.0, 1.0))
    rd, rs = F.rho_d(theta, eta), F.rho_s(theta, eta)
    C = np.asarray(diffuse, np.float64)
    L = np.asarray(specular, np.float64)
    if fresnel_weights:
        R_perp, R_par, _, _ = F.fresnel(np.cos(theta), eta)
        Rp = 0.5 * (R_perp + R_par)
        C, L = C * (1 - Rp), L * Rp
    L = L * (cos_t > 0)
    s0 = C + L
    s1 = (C * rd * np.cos(2 * phi) - L * rs * np.cos(2 * phi)) * has_phi
    s2 = (C * rd * np.sin(2 * phi) - L * rs * np.sin(2 * phi)) * has_phi
    return s0, s1, s2
