"""Configuration of `polgs fit` as a dataclass: one documented field per knob, turned into CLI flags by tyro.

Where the official PolGS code and the paper differ, the default follows the code (it produced the
published numbers) and the paper's value is named in the field's comment. The polarimetric model departs
from both where it measured better (lobe, roughness, pol_loss, lambda_aop, detach_pol_colors: docs/method.md and
docs/roundtrip.md); `PRESETS["official"]` restores the official code's choices.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal

from .densify import DensifyConfig


@dataclass
class FitConfig:
    """Everything `polgs fit` can be told; saved as run/config.json next to the outputs."""

    iterations: int = 8000  # training iterations (official: 15000 at 512²; ours is sized for 256² on 2 cores)
    seed: int = 0  # seeds the initialization, view order and densification: same seed, same run
    backend: Literal["auto", "llvm", "cuda"] = "auto"  # Dr.Jit backend
    use_pol: bool = True  # supervise with s1, s2: L_pol and the AoP azimuth loss (False: the "w/o pol" ablation)
    lambda_pol: float = 0.1  # weight of L_pol (official run script 0.1 for the plain L1; paper 1.0)
    lambda_dssim: float = 0.2  # L_rgb = (1 - λ) L1 + λ DSSIM on s0
    lambda_mask: float = 0.1  # mask loss weight (official 0.1)
    lambda_dn: float = 5.0  # depth-normal consistency weight factor; schedule (0.01 + 0.1 t/T) × this
    lambda_curv: float = 0.005  # normal smoothness (curvature) weight (official 0.005)
    lambda_opacity: float = 0.01  # per-surfel opacity regularizer pushing opacities to 0 or 1 (official 0.01)
    raster_lowpass: float = 0.3  # px² added to each surfel's projected covariance (3DGS's dilation; it widens silhouettes by ~1 px, docs/roundtrip.md "Depth bias")
    lambda_distortion: float = 0.0  # 2DGS depth distortion (squared, in px²): pulls each ray's weights onto one depth (docs/roundtrip.md "Depth bias")
    lambda_opacity_entropy: float = 0.0  # mean binary entropy of the surfel opacities: translucent layers become opaque or vanish (docs/roundtrip.md "Depth bias")
    warmup: int = 1000  # iterations before L_pol and the specular lobe switch on (official 1000)
    eta: float | None = None  # refractive index of the pBRDF (None: the dataset's, else 1.5)
    detach_pol_colors: bool = False  # s1/s2 use detached C and L_r, so L_pol moves geometry only (official: True)
    lobe: Literal["official", "fresnel", "diffuse"] = "fresnel"  # s0 = C T+ + R+ E (Fresnel-weighted, HDR E), C + L_r (official), or C alone (diffuse only: a baseline)
    env_activation: Literal["auto", "sigmoid", "exp"] = "auto"  # cube-map activation (auto: exp for fresnel, else sigmoid)
    pol_loss: Literal["l1", "normalized"] = "normalized"  # L1(s1)+L1(s2) divided by GT s0 (DoP scale), or "l1" (official)
    lambda_aop: float = 0.5  # weight of the AoP azimuth loss (normal vs GT AoP, 90°-ambiguity aware; 0: off)
    aop_branch: Literal["min", "pbrdf", "specular"] = "min"  # which AoP branch the azimuth loss enforces
    aop_dop_min: float = 0.02  # pixels with GT DoP below this carry no AoP (azimuth loss weight 0)
    roughness: bool = True  # learned per-surfel GGX roughness picks a pre-filtered cube-map level (mip chain; official: off)
    lr_roughness: float = 0.01  # learning rate of the roughness logits (with --roughness)
    lambda_mask_bce: float = 0.0  # BCE of alpha against the undilated mask (keeps holes between thin parts)
    threads: int = 0  # Dr.Jit CPU threads (0: all cores); 1 makes LLVM runs bit-reproducible (no atomics races)
    n_init: int = 20000  # surfels seeded on the visual hull
    init_opacity: float = 0.1  # opacity of the seeded surfels (official 0.1; ~1: an opaque visual hull)
    hull_grid: int = 96  # voxels per side when carving the visual hull
    env_resolution: int = 64  # cube-map face size (official 128)
    lr_means: float = 1.6e-4  # × scene extent, decays exponentially to 1/100 of it (3DGS)
    lr_quats: float = 0.001
    lr_scales: float = 0.005
    lr_opacity: float = 0.05
    lr_color: float = 0.0025
    lr_env: float = 0.05  # official cube-map learning rate
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    coarse_to_fine: tuple[int, ...] = ()  # iterations at which the training images double in size: k of them start at 1/2^k (e.g. 300 900 with --preset fast: 1/4 to 300, 1/2 to 900; docs/method.md "Coarse to fine"); none: full size throughout
    mesh: Literal["tsdf", "poisson", "none"] = "tsdf"  # meshing of the rendered depth into run/mesh.ply
    mesh_resolution: int = 256  # TSDF voxels along the object's longest side
    mesh_depth: Literal["mean", "median"] = "mean"  # depth fused into the mesh: alpha-weighted mean, or where T first drops below 0.5 (2DGS; measured worse at 128², docs/roundtrip.md)
    checkpoint_every: int = 500  # iterations between checkpoints (also written on Ctrl-C / SIGTERM)
    log_every: int = 50  # iterations between progress/log lines
    resume: bool = False  # continue from run/checkpoint.npz

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_json(d: dict) -> "FitConfig":
        d = dict(d)
        dens = DensifyConfig(**d.pop("densify", {}))
        if isinstance(d.get("coarse_to_fine"), list):  # JSON has no tuples
            d["coarse_to_fine"] = tuple(d["coarse_to_fine"])
        known = {f.name for f in fields(FitConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        return validate(FitConfig(**d, densify=dens))

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_json(), indent=1))


PRESETS: dict[str, dict] = {
    # the default: sized for 256² images on 2 CPU cores
    "default": {},
    # the ablation loop: 128² images, 24 views, a few minutes a fit on 2 cores
    "fast": {"iterations": 3000},
    # the official PolGS code's model and schedule (512², 15k iterations on a GPU)
    "official": {"iterations": 15000, "env_resolution": 128, "lobe": "official", "pol_loss": "l1",
                 "lambda_aop": 0.0, "detach_pol_colors": True, "roughness": False},
}


def preset_config(name: str) -> "FitConfig":
    """FitConfig of a named preset (PRESETS); user flags are applied on top of it."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return FitConfig(**PRESETS[name])


# ------------------------------------------------------------------------------------ command line
# polgs.cli has tyro turn the dataclasses into flags: one per field, named as the field with '-' for '_',
# DensifyConfig's under --densify.*, the help from the field's comment, the default shown. FLAG_NAMES renames
# a field's flag (polgs.cli.FitFlags applies it); `flag` spells a field's flag for the messages.
FLAG_NAMES = {"use_pol": "pol"}  # --pol / --no-pol


def flag(name: str, group: str = "") -> str:
    """The command-line flag of field `name` (of DensifyConfig with group="densify")."""
    name = name if group else FLAG_NAMES.get(name, name)
    return "--" + (group + "." if group else "") + name.replace("_", "-")


# ------------------------------------------------------------------------------------ validation
# One rule per field of FitConfig and DensifyConfig, checked when a config is built (polgs.cli's
# parse, FitConfig.from_json); tests/test_config.py checks that every field has one.
def _int(lo=None, hi=None, none=False):
    return ("int", lo, hi, none)


def _num(lo=None, hi=None, lo_open=False, none=False):
    return ("float", lo, hi, none, lo_open)


# Upper bounds: past them a value is a typo, not a plan (docs/guarantees.md, "The limits it enforces");
# the sizes that decide memory (n_init, hull_grid, env_resolution, mesh_resolution, the images) are also
# checked against the machine's memory before the work starts (polgs/limits.py).
MAX_ITERATIONS = 10_000_000  # iterations and every schedule in iterations (> a week of a fit at ~15 it/s)
MAX_SEED = 2**32 - 1  # seeds are 32-bit (numpy and Dr.Jit generators)
MAX_COUNT = 2**31 - 1  # surfel counts: Dr.Jit's 32-bit indices
MAX_LAMBDA = 1e3  # loss weights (the defaults are <= 5)
MAX_TSDF = 1290  # mesh_resolution: open3d's UniformTSDFVolume counts its resolution³ voxels in a 32-bit int
MAX_LR = 1.0  # Adam learning rates (lr_means × the scene's extent): a step of 1 moves a value by ~1
MAX_LEVELS = 4  # coarse_to_fine: at most 4 doublings (views binned 16 x 16 at the start; polgs/coarse.py)
_IT = _int(0, MAX_ITERATIONS)
_W = _num(0, MAX_LAMBDA)
_LR = _num(0, MAX_LR)

RULES: dict[str, tuple] = {
    # iterations 0: no training, the outputs of the initialization (tests/test_roundtrip.py uses it)
    "iterations": _IT, "seed": _int(0, MAX_SEED), "backend": ("choice",), "use_pol": ("bool",),
    "lambda_pol": _W, "lambda_dssim": _num(0, 1), "lambda_mask": _W, "lambda_dn": _W,
    "lambda_curv": _W, "lambda_opacity": _W, "lambda_opacity_entropy": _W, "lambda_distortion": _W,
    "raster_lowpass": _num(0, 10, lo_open=True), "warmup": _IT, "eta": _num(1, 10, lo_open=True, none=True),
    "detach_pol_colors": ("bool",), "n_init": _int(16, MAX_COUNT), "hull_grid": _int(8, 1024),
    "env_resolution": _int(2, 4096), "lr_means": _num(0, MAX_LR, lo_open=True), "lr_quats": _LR, "lr_scales": _LR,
    "lr_opacity": _LR, "lr_color": _LR, "lr_env": _LR, "densify": ("densify",), "mesh": ("choice",),
    "mesh_resolution": _int(8, MAX_TSDF), "checkpoint_every": _int(1, MAX_ITERATIONS),
    "log_every": _int(1, MAX_ITERATIONS), "resume": ("bool",), "lobe": ("choice",), "env_activation": ("choice",),
    "pol_loss": ("choice",), "lambda_aop": _W, "aop_branch": ("choice",), "aop_dop_min": _num(0, 1),
    "lambda_mask_bce": _W, "threads": _int(0, 1024), "roughness": ("bool",), "init_opacity": _num(0, 1, lo_open=True),
    "mesh_depth": ("choice",), "lr_roughness": _LR, "coarse_to_fine": ("schedule",),
}
DENSIFY_RULES: dict[str, tuple] = {
    "start": _IT, "stop": _int(0, MAX_ITERATIONS, none=True), "interval": _int(1, MAX_ITERATIONS),
    "grad_threshold": _num(0), "percent_dense": _num(0, lo_open=True), "min_opacity": _num(0, 1),
    "max_screen_radius": _num(0, lo_open=True), "max_world_scale": _num(0, lo_open=True),
    "opacity_reset_every": _int(1, MAX_ITERATIONS), "opacity_reset_factor": _num(0, 1, lo_open=True),
    "max_surfels": _int(1, MAX_COUNT), "budget_per_pixel": _num(0), "grad_threshold_res": _num(0),
    "mask_prune": ("bool",), "mask_prune_px": _num(0),
}


def _check(obj, name: str, rule: tuple, flag: str) -> None:
    import math
    import typing

    v = getattr(obj, name)
    where = f"{flag} ({name})"
    kind = rule[0]
    if kind == "choice":
        choices = typing.get_args(typing.get_type_hints(type(obj))[name])
        if v not in choices:
            raise ValueError(f"{where} must be one of {', '.join(map(str, choices))}, got {v!r}")
        return
    if kind == "bool":
        if not isinstance(v, bool):
            raise ValueError(f"{where} must be true or false, got {v!r}")
        return
    if kind == "schedule":  # coarse_to_fine (polgs/coarse.py); that it ends in time: `validate`
        if not isinstance(v, tuple) or any(isinstance(x, bool) or not isinstance(x, int) for x in v):
            raise ValueError(f"{where} must be a list of iterations, got {v!r}")
        if len(v) > MAX_LEVELS:
            raise ValueError(f"{where} takes at most {MAX_LEVELS} iterations (binning {2 ** MAX_LEVELS}x), got {len(v)}")
        if any(x < 1 or x > MAX_ITERATIONS for x in v) or any(b <= a for a, b in zip(v, v[1:])):
            raise ValueError(f"{where} must be increasing iterations from 1 to {MAX_ITERATIONS}, got "
                             f"{' '.join(map(str, v))}")
        return
    if kind == "densify":
        if not isinstance(v, DensifyConfig):
            raise ValueError(f"{where} must be a DensifyConfig")
        return
    lo, hi, none = rule[1], rule[2], rule[3]
    if v is None:
        if none:
            return
        raise ValueError(f"{where} must be set")
    if kind == "int" and (isinstance(v, bool) or not isinstance(v, int)):
        raise ValueError(f"{where} must be an integer, got {v!r}")
    if kind == "float" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
        raise ValueError(f"{where} must be a finite number, got {v!r}")
    lo_open = kind == "float" and rule[4]
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ValueError(f"{where} must be {'greater than' if lo_open else 'at least'} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{where} must be at most {hi}, got {v}")


def validate(cfg: FitConfig) -> FitConfig:
    """Check every field of `cfg` (and cfg.densify); ValueError naming the flag and the key otherwise."""
    for f in fields(FitConfig):
        _check(cfg, f.name, RULES[f.name], flag(f.name))
    for f in fields(DensifyConfig):
        _check(cfg.densify, f.name, DENSIFY_RULES[f.name], flag(f.name, "densify"))
    if cfg.coarse_to_fine and cfg.coarse_to_fine[-1] > cfg.iterations:
        raise ValueError(f"{flag('coarse_to_fine')} (coarse_to_fine) must reach full resolution by --iterations "
                         f"({cfg.iterations}), got {' '.join(map(str, cfg.coarse_to_fine))}")
    return cfg
