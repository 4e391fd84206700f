"""The surfel model: raw parameters as flat Dr.Jit arrays, their activations, host I/O.

Raw parameters (what the optimizer moves) and their activations:
  means [N, 3]          -> positions
  quats [N, 4] (w,x,y,z) -> rotations (normalized in the rasterizer); normal = third column
  log_scales [N, 2]     -> scales = exp(.) of the two tangent axes (the third is flat)
  opacity_logit [N]     -> opacity = sigmoid(x) (polgs.activation)
  color_dc [N, 3]       -> diffuse colour = max(SH_C0 * x + 0.5, 0) (polgs.activation.dc_to_color)
  roughness_logit [N]   -> GGX roughness = sigmoid(x) (used with `--roughness`: picks the cube map's
                           pre-filtered level, docs/method.md "Roughness"; unused, without gradient, otherwise)
  indirect_raw [N, 3]   -> the radiance a surfel's mirror ray sees where the object itself blocks the
                           environment, in the environment's activation (used with `--occlusion`,
                           docs/method.md "Occlusion-aware specular"; unused, without gradient, otherwise)
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from . import backend
from ._xp import unravel
from .activation import color_to_dc, dc_to_color, expit, inverse_sigmoid, sigmoid

GROUPS: dict[str, int] = {"means": 3, "quats": 4, "log_scales": 2, "opacity_logit": 1, "color_dc": 3,
                          "roughness_logit": 1, "indirect_raw": 3}
# The parameter leaves' unravels are plain-scatter permutations (polgs._xp.unravel's sole_reader); False: the
# additive form, the reference tests/test_unravel.py compares a training step's gradients with.
SOLE_READER = True
ROUGHNESS_INIT = 0.1  # initial GGX roughness of every surfel (mid-range for glossy dielectrics)


def _leaf(a: np.ndarray):
    """A host array as a flat float32 Dr.Jit AD leaf."""
    p = backend.device(a)
    dr.enable_grad(p)
    return p


@dataclass
class Activated:
    """What the rasterizer takes, all differentiable w.r.t. the raw parameters."""

    means: object  # Array3f [N]
    quats: object  # Array4f [N]
    scales: object  # Array2f [N]
    opacities: object  # Float [N]
    colors: object  # Array3f [N]
    roughness: object  # Float [N]
    indirect_raw: object  # Array3f [N], raw (the trainer applies the environment's activation)


class SurfelModel:
    """N surfels; `params` (name -> flat Float AD leaf, the groups of GROUPS) is theirs: the optimizer keeps
    only its state, and new values come back through `assign` (polgs.optim.update_params)."""

    def __init__(self, host: dict[str, np.ndarray]):
        self.params: dict = {}
        self.load_host(host)

    @staticmethod
    def from_points(points: np.ndarray, normals: np.ndarray, spacing: float, colors: np.ndarray | None = None,
                    opacity: float = 0.1, seed: int = 0, roughness: float = ROUGHNESS_INIT,
                    indirect_raw: float = 0.0) -> "SurfelModel":
        """Round surfels of radius ~spacing at points, oriented by normals."""
        from .rotation import quat_from_normals

        n = len(points)
        rng = np.random.default_rng(seed)
        colors = np.full((n, 3), 0.5) if colors is None else colors
        host = {
            "means": points,
            "quats": quat_from_normals(normals, rng),
            "log_scales": np.full((n, 2), np.log(max(spacing, 1e-6))),
            "opacity_logit": np.full((n, 1), inverse_sigmoid(np.array(opacity))),
            "color_dc": color_to_dc(colors),
            "roughness_logit": np.full((n, 1), inverse_sigmoid(np.array(roughness))),
            "indirect_raw": np.full((n, 3), float(indirect_raw)),
        }
        return SurfelModel(host)

    @property
    def n(self) -> int:
        return dr.width(self.params["opacity_logit"])

    def load_host(self, host: dict[str, np.ndarray]) -> None:
        """Every group from host arrays (ValueError when one is missing, of another length, or not finite)."""
        missing = [k for k in GROUPS if k not in host]
        if missing:
            raise ValueError(f"the surfel state lacks {', '.join(missing)}")
        n = None
        for k, rows in GROUPS.items():
            a = np.asarray(host[k], np.float32).reshape(-1, rows)
            if n is None:
                n = len(a)
            elif len(a) != n:
                raise ValueError(f"surfel group {k} has {len(a)} rows, expected {n}")
            if not np.isfinite(a).all():
                raise ValueError(f"surfel group {k} contains NaN or inf")
            self.params[k] = _leaf(a)

    def assign(self, values: dict) -> None:
        """Replace some groups: Dr.Jit arrays (the optimizer's new AD leaves) as they are, host arrays
        [n, rows] (density control's) as new leaves. Called by polgs.optim.update_params."""
        for k, v in values.items():
            if k not in GROUPS:
                raise KeyError(f"the surfel model has no group {k}")
            self.params[k] = _leaf(v) if isinstance(v, np.ndarray) else v

    def to_host(self) -> dict[str, np.ndarray]:
        return {k: backend.host(self.params[k]).reshape(-1, r) for k, r in GROUPS.items()}

    def state_dict(self) -> dict[str, np.ndarray]:
        """The raw parameters on the host, [n, rows] float32 per group (what a checkpoint stores)."""
        return self.to_host()

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Replace every group (load_host's ValueErrors)."""
        self.load_host(state)

    def activated(self) -> Activated:
        m = backend.ad()
        p = self.params
        # each leaf is read here only, once per step: its unravel's backward is a plain scatter (polgs._xp)
        leaf = lambda cls, k: unravel(cls, p[k], sole_reader=SOLE_READER)  # noqa: E731
        means = leaf(m.Array3f, "means")
        quats = leaf(m.Array4f, "quats")
        scales = dr.exp(leaf(m.Array2f, "log_scales"))
        opac = sigmoid(p["opacity_logit"])
        colors = dr.maximum(dc_to_color(leaf(m.Array3f, "color_dc")), 0.0)
        return Activated(means, quats, scales, opac, colors, sigmoid(p["roughness_logit"]),
                         leaf(m.Array3f, "indirect_raw"))

    def host_activated(self) -> dict[str, np.ndarray]:
        """Activated values on the host (for export and meshing)."""
        h = self.to_host()
        return {
            "means": h["means"],
            "quats": h["quats"] / np.linalg.norm(h["quats"], axis=1, keepdims=True),
            "scales": np.exp(h["log_scales"]),
            "opacities": expit(h["opacity_logit"][:, 0]),
            "colors": np.maximum(dc_to_color(h["color_dc"]), 0),
            "roughness": expit(h["roughness_logit"][:, 0]),
            "indirect_raw": h["indirect_raw"],
        }
