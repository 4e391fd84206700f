"""Configuration of `polgs fit`: the model config, one dataclass per component, and the run settings apart.

`FitConfig` is what a fit learns with (the schedule, the objective, the surfel model, the environment, the
optimizer, the density control, the outputs); it is saved as run/config.json and in every checkpoint, and
`--resume` continues with the checkpoint's. `RunSettings` is how this process runs it (backend, threads,
resume, logging and checkpoint intervals): given on every command line, never stored. tyro turns both into
flags, one per field, named as the field with '-' for '_' (the components add no prefix, except
DensifyConfig's --densify.*), the help from the comment after the field; each field's check is part of its
type (polgs/checks.py). Hidden fields (`Hidden[...]`) have no flag: knobs nobody moves from their default
and experiments measured worse, listed in docs/method.md ("Configuration and hidden settings").

Where the official PolGS code and the paper differ, the default follows the code (it produced the
published numbers) and the paper's value is named in docs/method.md. The polarimetric model departs from
both where it measured better (lobe, roughness, pol_loss, lambda_pol, lambda_aop, detach_pol_colors: docs/method.md and
docs/roundtrip.md); `PRESETS["official"]` restores the official code's choices.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Annotated, Literal

from tyro.conf import FlagCreatePairsOff, arg

from . import checks
from .checks import (MAX_COUNT, MAX_ITERATIONS, MAX_LAMBDA, MAX_LEVELS, MAX_LR, MAX_SEED, MAX_TSDF, Hidden, Increasing,
                     Range)

Iterations = Annotated[int, Range(0, MAX_ITERATIONS)]
Weight = Annotated[float, Range(0, MAX_LAMBDA)]
Rate = Annotated[float, Range(0, MAX_LR)]
ETA = Range(1, 10, lo_open=True)  # refractive indices (--eta, and a dataset's material.ior: polgs/dataset.py)
Flat = arg(name="")  # a component whose flags carry no prefix (--lambda-pol, not --objective.lambda-pol)


@dataclass
class ObjectiveConfig:
    """The loss terms and their schedule (docs/method.md, "Losses and schedule")."""

    use_pol: Annotated[bool, arg(name="pol")] = True  # supervise s1, s2 (--no-pol: the ablation)
    lambda_pol: Weight = 0.3  # L_pol weight (official 0.1, paper 1)
    pol_loss: Annotated[Literal["l1", "normalized"], arg(metavar="NAME")] = "normalized"  # l1 (official) or /GT s0
    lambda_aop: Weight = 0.5  # AoP azimuth loss weight (0: off)
    lambda_dssim: Annotated[float, Range(0, 1)] = 0.2  # L_rgb = (1-λ) L1 + λ DSSIM
    lambda_mask: Weight = 0.1  # alpha outside the dilated mask
    lambda_mask_bce: Weight = 0.0  # BCE of alpha vs the mask
    lambda_dn: Weight = 5.0  # depth-normal term, × (0.01 + 0.1 t/T)
    lambda_band: Weight = 4.0  # hull normals on the silhouette band
    warmup: Iterations = 1000  # iterations before L_pol and the lobe
    coarse_to_fine: Annotated[tuple[int, ...], Increasing(1, MAX_ITERATIONS, MAX_LEVELS), arg(metavar="ITER")] = ()  # images ×2 at each (k of them: from 1/2^k)
    render_crop: bool = True  # render each view's loss crop only
    lambda_curv: Hidden[Weight] = 0.005  # normal smoothness (curvature) weight (official 0.005)
    lambda_opacity: Hidden[Weight] = 0.0  # the official regularizer pushing opacities to 0 or 1 (official 0.01): measured worse
    aop_branch: Hidden[Literal["min", "pbrdf", "specular"]] = "min"  # the AoP branch the azimuth loss enforces
    aop_dop_min: Hidden[Annotated[float, Range(0, 1)]] = 0.02  # GT DoP below this: no AoP supervision
    lambda_distortion: Hidden[Weight] = 0.0  # 2DGS depth distortion (px²): measured worse
    distortion_start: Hidden[Annotated[float, Range(0, 1)]] = 0.0  # fraction of the iterations before it switches on
    lambda_opacity_entropy: Hidden[Weight] = 0.0  # entropy of the surfel opacities: measured worse
    band_px: Hidden[Annotated[float, Range(0, 16, lo_open=True)]] = 1.5  # lambda_band's band: px from the edge
    band_lowpass: Hidden[Annotated[float | None, Range(0, 10, lo_open=True)]] = 0.3  # px² the hull prior renders with (None: the fit's)
    band_sharp_lowpass: Hidden[Annotated[float | None, Range(0, 10, lo_open=True)]] = 0.01  # px² of the prior's gate: a band pixel the hull covers whole at it, agreeing, takes its normal (None: off)


@dataclass
class ModelConfig:
    """The surfels: their seeding on the visual hull, rasterization and pBRDF shading (docs/method.md)."""

    n_init: Annotated[int, Range(16, MAX_COUNT)] = 20000  # surfels seeded on the visual hull
    init_opacity: Annotated[float, Range(0, 1, lo_open=True)] = 0.1  # their opacity (~1: an opaque hull)
    hull_grid: Annotated[int, Range(8, 1024)] = 96  # visual-hull voxels per side
    lobe: Annotated[Literal["official", "fresnel", "diffuse"], arg(metavar="NAME")] = "fresnel"  # fresnel|official|diffuse
    eta: Annotated[float | None, ETA, arg(metavar="FLOAT")] = None  # pBRDF index (None: the dataset's or 1.5)
    detach_pol_colors: bool = False  # L_pol moves geometry only (official)
    roughness: bool = True  # learned GGX roughness per surfel
    raster_lowpass: Annotated[float, Range(0, 10, lo_open=True)] = 0.01  # px² added to each projected covariance
    raster_lowpass_final: Hidden[Annotated[float | None, Range(0, 10, lo_open=True)]] = None  # px² it decays to by raster_lowpass_to (None: constant): measured worse
    raster_lowpass_from: Hidden[Annotated[float, Range(0, 1)]] = 0.5  # fraction of the iterations where the decay starts
    raster_lowpass_to: Hidden[Annotated[float, Range(0, 1)]] = 0.5  # fraction where it reaches raster_lowpass_final (geometric between)
    raster_dilation: Hidden[Literal["add", "area"]] = "add"  # area: only what lifts det Σ to raster_lowpass² (polgs.raster._project.area_dilation)
    coarse_antialiased: Hidden[bool] = False  # with --coarse-to-fine, the coarse levels render as raster_antialiased
    raster_antialiased: Hidden[bool] = False  # opacity × sqrt(det Σ / det(Σ + lowpass I)) (Mip-Splatting): measured worse
    occlusion: bool = True  # mirror rays see the surfels
    occlusion_grid: Hidden[Annotated[int, Range(8, 1024)]] = 64  # occupancy voxels per side (--occlusion)
    occlusion_every: Hidden[Annotated[int, Range(1, MAX_ITERATIONS)]] = 100  # iterations between grid rebuilds
    occlusion_indirect: Hidden[Literal["learned", "hit"]] = "learned"  # blocked rays: per-surfel radiance, or the hit's colour


@dataclass
class EnvironmentConfig:
    """The cube-map environment (polgs/envmap.py)."""

    env_resolution: Annotated[int, Range(2, 4096)] = 64  # cube-map face size (official 128)
    env_activation: Hidden[Literal["auto", "sigmoid", "exp"]] = "auto"  # auto: exp for fresnel, else sigmoid


@dataclass
class OptimConfig:
    """Adam's learning rates per parameter group (polgs/optim.py)."""

    lr_means: Annotated[float, Range(0, MAX_LR, lo_open=True)] = 1.6e-4  # × scene extent, decays to 1/100
    lr_quats: Hidden[Rate] = 0.001
    lr_scales: Hidden[Rate] = 0.005
    lr_opacity: Hidden[Rate] = 0.05
    lr_color: Hidden[Rate] = 0.0025
    lr_env: Hidden[Rate] = 0.05  # official cube-map learning rate
    lr_roughness: Hidden[Rate] = 0.01  # roughness logits (with --roughness)
    lr_indirect: Hidden[Rate] = 0.02  # per-surfel indirect radiance (with --occlusion)


@dataclass
class OutputsConfig:
    """What is written after training besides the surfels and the environment (polgs/outputs.py)."""

    mesh: Annotated[Literal["tsdf", "poisson", "none"], arg(metavar="NAME")] = "tsdf"  # mesh.ply: tsdf|poisson|none
    mesh_resolution: Annotated[int, Range(8, MAX_TSDF)] = 256  # TSDF voxels along the longest side
    mesh_depth: Hidden[Literal["mean", "median", "front"]] = "front"  # depth fused: the front (T < 0.9; polgs.outputs.FRONT_LEVEL), median, or alpha-weighted mean
    mesh_alpha: Hidden[Annotated[float, Range(0, 1, hi_open=True)]] = 0.5  # pixels fused: rendered alpha above this


@dataclass
class DensifyConfig:
    """density control (docs/method.md; defaults: the official PolGS code's)"""

    start: Annotated[int, Range(0, MAX_ITERATIONS), arg(metavar="ITERATION")] = 200  # first iteration that may densify
    stop: Annotated[int | None, Range(0, MAX_ITERATIONS), arg(metavar="ITERATION")] = None  # none from here on (None: T/2)
    interval: Annotated[int, Range(1, MAX_ITERATIONS), arg(metavar="ITERATIONS")] = 100  # iterations between densifications
    grad_threshold: Annotated[float, Range(0)] = 1e-4  # screen-space gradient that densifies
    percent_dense: Hidden[Annotated[float, Range(0, lo_open=True)]] = 0.01  # surfels larger than this fraction of the scene extent are split
    min_opacity: Hidden[Annotated[float, Range(0, 1)]] = 0.05  # prune below this opacity
    max_screen_radius: Hidden[Annotated[float, Range(0, lo_open=True)]] = 20.0  # prune surfels larger than this many pixels (after the first reset)
    max_world_scale: Hidden[Annotated[float, Range(0, lo_open=True)]] = 0.1  # prune surfels larger than this fraction of the scene extent
    opacity_reset_every: Annotated[int, Range(1, MAX_ITERATIONS), arg(metavar="ITERATIONS")] = 1000  # iterations between opacity resets
    opacity_reset_factor: Hidden[Annotated[float, Range(0, 1, lo_open=True)]] = 0.12  # the reset multiplies the opacities by this
    max_surfels: Annotated[int, Range(1, MAX_COUNT), arg(metavar="SURFELS")] = 300000  # never more surfels than this
    budget_per_pixel: Hidden[Annotated[float, Range(0)]] = 0.5  # never more surfels than this per mask pixel, summed over the views (0: off)
    grad_threshold_res: Hidden[Annotated[float, Range(0)]] = 256.0  # image size sqrt(W*H) at which grad_threshold holds; scaled by this/size (0: off)
    mask_prune: Annotated[bool, FlagCreatePairsOff] = False  # prune/split surfels off the masks
    mask_prune_px: Hidden[Annotated[float, Range(0)]] = 1.5  # pixels off a mask still on it
    prune_weight: Hidden[Annotated[float, Range(0)]] = 0.0  # at the end: prune surfels below this blending weight in every view (0: off)
    coarse_budget: Hidden[Literal["level", "full"]] = "level"  # with --coarse-to-fine: a coarse level's budget is its own masks', or the full-size views'


@dataclass
class FitConfig:
    """What a fit learns with; saved as run/config.json next to the outputs and in every checkpoint."""

    iterations: Iterations = 8000  # training iterations (official 15000)
    seed: Annotated[int, Range(0, MAX_SEED)] = 0  # seeds init, view order, densification
    objective: Annotated[ObjectiveConfig, Flat] = field(default_factory=ObjectiveConfig)
    model: Annotated[ModelConfig, Flat] = field(default_factory=ModelConfig)
    environment: Annotated[EnvironmentConfig, Flat] = field(default_factory=EnvironmentConfig)
    optim: Annotated[OptimConfig, Flat] = field(default_factory=OptimConfig)
    densify: Annotated[DensifyConfig, arg(help="")] = field(default_factory=DensifyConfig)
    outputs: Annotated[OutputsConfig, Flat] = field(default_factory=OutputsConfig)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_json(d: dict) -> "FitConfig":
        """The config of a config.json / checkpoint record; ValueError naming the key that is wrong."""
        return validate(_from_dict(FitConfig, d, ""))

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_json(), indent=1))


@dataclass
class RunSettings:
    """How this process runs a fit: given on each command line, never saved with the config."""

    backend: Annotated[Literal["auto", "llvm", "cuda"], arg(metavar="NAME")] = "auto"  # Dr.Jit: auto|llvm|cuda
    threads: Annotated[int, Range(0, 1024)] = 0  # CPU threads (0: all; 1: reproducible)
    resume: Annotated[bool, FlagCreatePairsOff] = False  # continue the checkpoint
    log_every: Annotated[int, Range(1, MAX_ITERATIONS)] = 50  # iterations between log lines
    checkpoint_every: Annotated[int, Range(1, MAX_ITERATIONS), arg(metavar="ITERATIONS")] = 500  # iterations between checkpoints


def _component_types(cls) -> dict[str, type]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls) if dataclasses.is_dataclass(hints[f.name])}


# Keys added after configs were first saved, whose default then changed: a config written before the key
# existed ran with this value, so reading it back (a --resume, a run's config.json) keeps it.
BEFORE_KEY = {"objective.render_crop": False}  # whole images before --render-crop existed


def _from_dict(cls, d, where: str):
    if not isinstance(d, dict):
        raise ValueError(f"{where.rstrip('.') or 'the config'} must be an object, got {d!r:.40}")
    d = {**{k[len(where):]: v for k, v in BEFORE_KEY.items() if k.startswith(where) and "." not in k[len(where):]},
         **d}
    comps = _component_types(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown and cls is FitConfig and any(k in FLAT_NAMES for k in unknown):
        raise ValueError(f"the config has the flat layout of an older polgs (key {unknown[0]!r} at the top); "
                         "this polgs reads the nested layout it writes: fit the dataset again")
    if unknown:
        raise ValueError(f"unknown config keys: {[where + k for k in unknown]}")
    tuples = {f.name for f in fields(cls) if typing.get_origin(typing.get_type_hints(cls)[f.name]) is tuple}
    kw = {k: (_from_dict(comps[k], v, f"{where}{k}.") if k in comps else
              tuple(v) if k in tuples and isinstance(v, list) else v)  # JSON has no tuples
          for k, v in d.items()}
    return cls(**kw)


def validate(cfg):
    """`cfg` (a FitConfig or RunSettings) when every field passes its check (polgs/checks.py); else a
    ValueError naming the flag and the key."""
    checks.validate(cfg)
    c2f = cfg.objective.coarse_to_fine if isinstance(cfg, FitConfig) else ()
    if c2f and c2f[-1] > cfg.iterations:  # polgs/coarse.py: the last level is the dataset's own size
        raise ValueError(f"{flag('coarse_to_fine')} (objective.coarse_to_fine) must reach full resolution by "
                         f"--iterations ({cfg.iterations}), got {' '.join(map(str, c2f))}")
    if isinstance(cfg, FitConfig) and cfg.model.raster_lowpass_from > cfg.model.raster_lowpass_to:
        raise ValueError(f"model.raster_lowpass_from ({cfg.model.raster_lowpass_from}) must not exceed "
                         f"model.raster_lowpass_to ({cfg.model.raster_lowpass_to})")
    return cfg


# The flat names: every field of FitConfig's components addressed by its own name (the flags' names, unique
# across the components; DensifyConfig's fields only through `densify=`), for the presets and `replace`.
FLAT_NAMES: dict[str, str] = {f.name: comp for comp, t in _component_types(FitConfig).items()
                              if comp != "densify" for f in fields(t)}


def replace(cfg: FitConfig, **changes) -> FitConfig:
    """`cfg` with fields changed by their flat names (`replace(cfg, lambda_aop=0.3, n_init=500)`: the names of
    the flags) or whole components (`densify=DensifyConfig(...)`); TypeError for an unknown name."""
    top = {k: v for k, v in changes.items() if k not in FLAT_NAMES}
    for comp in set(FLAT_NAMES.values()):
        sub = {k: v for k, v in changes.items() if FLAT_NAMES.get(k) == comp}
        if sub:
            top[comp] = dataclasses.replace(top.get(comp, getattr(cfg, comp)), **sub)
    return dataclasses.replace(cfg, **top)


def changes(cfg: FitConfig, base: FitConfig | None = None) -> dict[str, object]:
    """The fields where `cfg` differs from `base` (default: the defaults), by flat name ('densify.' before
    DensifyConfig's): {"use_pol": False, "densify.start": 10}."""
    base = base or FitConfig()
    out = {}
    for leaf in checks.leaves(FitConfig):
        if (v := checks.get(cfg, leaf.key)) != checks.get(base, leaf.key):
            out[leaf.key.split(".", 1)[-1] if leaf.key.split(".")[0] in FLAT_NAMES.values() else leaf.key] = v
    return out


PRESETS: dict[str, dict] = {
    # the default: sized for 256² images on 2 CPU cores
    "default": {},
    # the ablation loop: 128² images, 24 views, a few minutes a fit on 2 cores
    "fast": {"iterations": 3000},
    # the official PolGS code's model and schedule (512², 15k iterations on a GPU)
    "official": {"iterations": 15000, "env_resolution": 128, "lobe": "official", "pol_loss": "l1", "lambda_pol": 0.1,
                 "lambda_opacity": 0.01,
                 "lambda_aop": 0.0, "lambda_band": 0.0, "detach_pol_colors": True, "roughness": False,
                 "mesh_depth": "mean", "raster_lowpass": 0.3, "occlusion": False, "render_crop": False},
}


def preset_config(name: str) -> FitConfig:
    """FitConfig of a named preset (PRESETS, in flat names); user flags are applied on top of it."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return replace(FitConfig(), **PRESETS[name])


_FLAGS = {leaf.key: leaf.flag for cls in (FitConfig, RunSettings) for leaf in checks.leaves(cls)}


def flag(name: str, group: str = "") -> str:
    """The command-line flag of field `name` (a flat name, a RunSettings field, or a DensifyConfig field
    with group="densify"): '--n-init', '--densify.start'; a hidden field's config key ('optim.lr_quats')."""
    key = f"{group}.{name}" if group else (f"{FLAT_NAMES[name]}.{name}" if name in FLAT_NAMES else name)
    return _FLAGS[key] or key


_LEAVES = {leaf.key: leaf for leaf in checks.leaves(FitConfig)}


def set_hidden(cfg: FitConfig, assignment: str) -> FitConfig:
    """`cfg` with `KEY=VALUE` applied (`polgs fit --set`): KEY the config key of a hidden field
    ('optim.lr_env'; docs/method.md, "Configuration and hidden settings"), VALUE read as its type and checked
    (polgs/checks.py `parse`). ValueError naming --set and the key: no '=', an unknown key, a key with a flag of
    its own (the flag named), a bad value."""
    key, eq, text = assignment.partition("=")
    key = key.strip()
    if not eq:
        raise ValueError(f"--set {assignment}: expected KEY=VALUE, e.g. --set optim.lr_env=0.1")
    same = [k for k in _FLAGS if k == key or k.rsplit(".", 1)[-1] == key]  # the key, or its field's name
    if key not in _LEAVES or _FLAGS[key]:
        if len(same) == 1 and _FLAGS[same[0]]:
            raise ValueError(f"--set {key}: {'it' if same[0] == key else same[0]} has its own flag, "
                             f"{_FLAGS[same[0]]}; --set takes the hidden keys only")
        hint = (f"perhaps {same[0]}" if len(same) == 1 else
                "the hidden keys: docs/method.md, 'Configuration and hidden settings'")
        raise ValueError(f"--set {key}: unknown config key ({hint})")
    try:
        value = checks.parse(text, _LEAVES[key])
    except ValueError as e:
        raise ValueError(f"--set {e}") from None
    return _with(cfg, key, value)


def _with(obj, key: str, value):
    """`obj` with the field at the dotted `key` replaced (a new dataclass at each level)."""
    head, _, rest = key.partition(".")
    return dataclasses.replace(obj, **{head: _with(getattr(obj, head), rest, value) if rest else value})
