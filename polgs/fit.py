"""The PolGS trainer: surfels + cube-map environment + pBRDF, supervised by s0, s1, s2.

One training step renders one view: the rasterizer blends the surfels' diffuse colour C, alpha, depth
and normal; per pixel the specular radiance L_r is looked up in the cube map along the view ray
reflected about the rendered normal (deferred, after the warm-up); the pBRDF turns (normal, C, L_r)
into Stokes s0, s1, s2 in the dataset's per-pixel frame; the losses compare them with the measurement.

Robustness: every `checkpoint_every` iterations and on Ctrl-C / SIGTERM a checkpoint is written
atomically (run/checkpoint.npz); `resume=True` continues from it with the same result as an
uninterrupted run. A NaN loss or surfels leaving the scene stop training with the iteration and the likely
cause named (polgs/divergence.py); outputs are written only from a finite model.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import drjit as dr
import numpy as np

from . import backend, divergence, llvm_target
from ._xp import safe_normalize, unravel
from .atomic import save_npz_atomic
from .checkpoint import CheckpointError, checkpoint_states, open_checkpoint, pack_checkpoint
from .config import FitConfig, RunSettings
from .densify import Densifier
from .fingerprint import fingerprint_views
from .envmap import activate, initial_raw_range, reflect
from .errors import TrainingError, TrainingInterrupted
from .init_hull import HullInit, hull_points
from .model import GROUPS, SurfelModel
from .occlusion import GridTracer, OccupancyGrid
from .optim import Adam, update_params
from .pbrdf import shade
from .sampler import ViewSampler
from .views import DeviceView, load_views, loss_crop_view, scene_extent, to_device


@dataclass
class StepStats:
    """One step: the total loss, the surfel count, the objective's weighted terms (Dr.Jit scalars, read
    only when logged: polgs.objective) and what density control did (None: nothing this step)."""

    loss: float
    n: int
    terms: dict
    densify: dict | None = None

    def log_terms(self) -> dict[str, float]:
        """{"l_<term>": weighted value} (they sum to `loss`)."""
        return {f"l_{k}": float(v.array[0]) if hasattr(v, "array") else float(v[0]) for k, v in self.terms.items()}


@dataclass
class ViewRender:
    """One view's forward pass: Stokes images (TensorXf [H, W, 3]), the raster output, the s0 of each
    lobe, and the surfel activations it used (the opacity term reuses them)."""

    s0: object
    s1: object
    s2: object
    raster: object
    specular: object  # s0 of the specular lobe, TensorXf [H, W, 3]
    diffuse: object  # s0 of the diffuse lobe, TensorXf [H, W, 3]
    act: object
    normal: object  # Array3f [H*W], rendered (blended) world normal
    polarized: object  # Array3f [H*W], signed polarized radiance of the pBRDF (pbrdf.Shading.polarized)
    roughness: object = None  # Float [H*W], blended GGX roughness (with cfg.model.roughness), else None

    @property
    def specular_dominant(self):
        """Bool [H*W]: the model's polarized specular exceeds its polarized diffuse (the AoP branch it predicts)."""
        pd = dr.detach(self.polarized)
        return (pd[0] + pd[1] + pd[2]) < 0


def surfel_features(act, roughness: bool, indirect: str | None = None):
    """The rasterizer's feature channels per surfel, TensorXf [N, C]: the diffuse colour; with `roughness`
    the GGX roughness as the next channel; with `indirect` (the environment's activation, --occlusion)
    the activated indirect radiance as the last three (all blended like a colour)."""
    m = backend.ad()
    chans = [*act.colors, *([act.roughness] if roughness else []),
             *(activate(act.indirect_raw, indirect) if indirect is not None else [])]
    return m.TensorXf(dr.ravel(m.ArrayXf(*chans)), shape=(dr.width(act.opacities), len(chans)))


def pixel_features(features, alpha, roughness: bool, indirect: bool = False):
    """(C Array3f, roughness Float or None, indirect Array3f or None) per pixel from the blended features
    (flat Float, `surfel_features`' channels) and alpha: the colour and the indirect radiance stay
    premultiplied (as the pBRDF takes them), the roughness is divided by alpha."""
    m = backend.ad()
    nc = 3 + int(roughness) + 3 * int(indirect)
    f = m.TensorXf(features, shape=(dr.width(alpha), nc))
    col = lambda k: f[:, k].array  # noqa: E731
    rough = dr.clip(col(3) / dr.maximum(alpha, 1e-4), 0.0, 1.0) if roughness else None
    ind = m.Array3f(col(nc - 3), col(nc - 2), col(nc - 1)) if indirect else None
    return m.Array3f(col(0), col(1), col(2)), rough, ind


def shade_pixels(cfg: FitConfig, env, eta: float, dv: DeviceView, features, alpha, normal, spec_on: bool,
                 depth=None, tracer=None):
    """(pbrdf.Shading per pixel, roughness Float [H*W] or None) of view dv from the rasterized features
    (flat Float), alpha (Float [H*W]) and blended normal (Array3f [H*W]): the diffuse colour and roughness
    (`pixel_features`), the cube map's L_r along the reflection (after the warm-up: spec_on) and the pBRDF.
    With a tracer (polgs.occlusion.GridTracer, --occlusion) and the rendered depth (Float [H*W],
    alpha-weighted camera z), the mirror rays that the grid blocks see the blended indirect radiance
    instead of the cube map (docs/method.md "Occlusion-aware specular").

    (Shading only the covered pixels, alpha > 0 compacted, was tried: on a trained blob at 256² it saved
    0.5 ms of ~11 ms, within the noise, for a host sync per step; docs/bench.md.)"""
    m = backend.ad()
    C, roughness, indirect = pixel_features(features, alpha, cfg.model.roughness, learned_indirect(cfg))
    if spec_on:
        n_hat = safe_normalize(normal)
        L = env.specular(dv.ray_d, n_hat, roughness) * alpha
        if tracer is not None:
            L = occluded_specular(tracer, dv, L, indirect, alpha, depth, n_hat)
    else:
        L = dr.zeros(m.Array3f, dr.width(alpha))
    sh = shade(normal, dv.ray_d, dv.up, C, L, eta=eta, detach_pol_colors=cfg.model.detach_pol_colors,
               fresnel_weights=cfg.model.lobe == "fresnel")
    return sh, roughness


def occlusion_on(cfg: FitConfig) -> bool:
    """Whether the specular lobe traces its mirror rays through the surfels (--occlusion, the default): not
    with `--lobe diffuse`, which has no specular lobe (the hull baseline), so no grid and no channels there."""
    return cfg.model.occlusion and cfg.model.lobe != "diffuse"


def learned_indirect(cfg: FitConfig) -> bool:
    """Whether blocked mirror rays see a learned per-surfel radiance (--occlusion with
    model.occlusion_indirect "learned": three more feature channels), not the grid's colours."""
    return occlusion_on(cfg) and cfg.model.occlusion_indirect == "learned"


def occluded_specular(tracer, dv: DeviceView, L_env, indirect, alpha, depth, n_hat):
    """V L_env + (1 - V) L_ind per pixel (premultiplied by alpha, as L_env comes in): V, the transmittance
    of the mirror ray from the rendered surface point (camera z = depth / alpha along the pixel's ray)
    through the occupancy grid (GridTracer.trace; no gradient): 1 where it leaves unblocked, 0 where the
    object is in the way. L_ind: `indirect`, the blended learned radiance (premultiplied), or with
    indirect None the surfels' diffuse colour where the ray meets them, composited along it (the grid's
    `color`: a one-bounce diffuse inter-reflection, no parameter). Pixels the surfels barely cover
    (alpha <= 0.5) keep the environment."""
    m = backend.ad()
    cam = dv.camera
    opq = lambda v: m.Array3f(*(dr.opaque(m.Float, float(c)) for c in v))  # noqa: E731  (no per-view kernel)
    centre, forward = opq(cam.center), opq(cam.w2c[2, :3])
    a, d = dr.detach(alpha), dv.ray_d
    z = dr.detach(depth) / dr.maximum(a, 1e-6)
    n = dr.detach(n_hat)
    x = centre + d * (z / dr.maximum(dr.dot(d, forward), 1e-6))
    if indirect is not None:
        V = tracer.visible(x, reflect(d, n), a > 0.5, n)
        return L_env * V + indirect * (1.0 - V)
    V, seen = tracer.trace(x, reflect(d, n), a > 0.5, n)
    return L_env * V + seen * alpha


def _lr_means(cfg: FitConfig, extent: float, it: int) -> float:
    """3DGS's exponential decay of the position learning rate, from lr×extent to lr×extent/100."""
    t = min(max(it / max(cfg.iterations, 1), 0.0), 1.0)
    lr0, lr1 = cfg.optim.lr_means * extent, cfg.optim.lr_means * extent * 0.01
    return float(math.exp(math.log(lr0) * (1 - t) + math.log(lr1) * t))


def lowpass_at(cfg: FitConfig, it: int | None) -> float:
    """The rasterizer's dilation (px²) at iteration it (None: after training, what the outputs render with):
    model.raster_lowpass, or with model.raster_lowpass_final a geometric decay from it to the final value
    between the fractions raster_lowpass_from and raster_lowpass_to of the iterations (a step at T/2 by
    default; docs/method.md's hidden settings, measured in docs/roundtrip.md "Which depth the mesh fuses, and the
    dilation on a second seed")."""
    c = cfg.model
    if c.raster_lowpass_final is None:
        return c.raster_lowpass
    T = max(cfg.iterations, 1)
    t0, t1 = c.raster_lowpass_from * T, c.raster_lowpass_to * T
    if it is None or it >= t1:
        return c.raster_lowpass_final
    if it < t0:
        return c.raster_lowpass
    u = (it - t0) / (t1 - t0)
    return float(math.exp(math.log(c.raster_lowpass) * (1 - u) + math.log(c.raster_lowpass_final) * u))


STAGES = ("render", "shade", "objective", "backward", "read", "optimizer", "density")
"""The stages of one training step (`Trainer.step`), in the order they run: rasterize the surfels into one
view, shade them to Stokes with the pBRDF and the environment, the objective's terms, backpropagation, the
host reads (loss value, density-control statistics), the Adam step, density control."""


class Trainer:
    """Fits one dataset; `run()` trains (or resumes) and returns the final model and environment.

    timing: None, or a callable that gets (stage name, wall seconds) for every stage of every step (STAGES;
    bench/step.py): with it set each stage's results are evaluated and the device synchronized at its end,
    so the stages no longer fuse; without it (training) nothing is forced."""

    def __init__(self, dataset, out_dir: str | os.PathLike, cfg: FitConfig, run: RunSettings | None = None,
                 progress: bool = True, timing=None):
        self.timing = timing
        from .envmap import EnvironmentCubemap

        self.cfg = cfg
        self.run_settings = run = run or RunSettings()
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.backend = backend.set_backend(run.backend)
        if run.threads > 0:
            dr.set_thread_count(run.threads)
        self.views = load_views(dataset)  # validates everything before training starts
        self.dataset_fp = fingerprint_views(self.views, dataset)  # stored in checkpoints
        self.eta = cfg.model.eta if cfg.model.eta is not None else float(getattr(dataset, "ior", 1.5))
        self.dev: list[DeviceView] = [to_device(v) for v in self.views]  # full images: the outputs render these
        cams = [v.camera for v in self.views]
        self.centre, self.extent = scene_extent(cams)
        self.progress = progress
        self.sampler = ViewSampler(len(self.dev), seed=cfg.seed)
        self.start_it, states = 0, None
        self._hull, self._hull_prior = None, None  # the seeded hull (pts, normals, spacing); its band prior
        if run.resume:  # the checkpoint replaces the hull carving and every initial state
            self.start_it, states = self._read_checkpoint(self.out / "checkpoint.npz")
            self.model = self._from_checkpoint(lambda: SurfelModel(states["model"]))
        else:
            pts, nrm, spacing = self._hull = self._carve_hull()
            colors = self._initial_colors(pts)
            self.model = SurfelModel.from_points(pts, nrm, spacing, colors=colors, seed=cfg.seed,
                                                 opacity=cfg.model.init_opacity,
                                                 indirect_raw=float(np.mean(initial_raw_range(self.env_activation))))
        self.env = EnvironmentCubemap(cfg.environment.env_resolution, activation=self.env_activation,
                                      seed=cfg.seed)
        self.aop_targets = None
        if cfg.objective.lambda_aop > 0:
            from .azimuth import make_target

            self.aop_targets = [make_target(v, cfg.objective.aop_dop_min) for v in self.views]
        self.train_dev, self.train_aops = self._training_views()
        o = cfg.optim
        lrs = {"means": _lr_means(cfg, self.extent, 0), "quats": o.lr_quats, "log_scales": o.lr_scales,
               "opacity_logit": o.lr_opacity, "color_dc": o.lr_color, "envmap": o.lr_env,
               "roughness_logit": o.lr_roughness, "indirect_raw": o.lr_indirect}
        self.opt = Adam(self.params, lrs, {**GROUPS, "envmap": 3})
        self.densifier = Densifier(cfg.densify, self.extent, self.model.n, seed=cfg.seed, views=self.views,
                                   weigh=self.blending_weights)
        self.levels = self._coarse_to_fine()
        self.tracer = None  # polgs.occlusion.GridTracer of the surfels (--occlusion), rebuilt in `step`
        self.tracer_it = self._final_tracer = None
        if states is not None:
            self._from_checkpoint(lambda: self.load_state_dict(states))
        self.log_path = self.out / "log.jsonl"
        self._stop = False

    # ----------------------------------------------------------------------------------- set-up
    @property
    def env_activation(self) -> str:
        a = self.cfg.environment.env_activation
        return ("exp" if self.cfg.model.lobe == "fresnel" else "sigmoid") if a == "auto" else a

    def _carve_hull(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(points, normals, spacing) of the visual hull the surfels are seeded on (polgs.init_hull)."""
        c = self.cfg
        return hull_points([v.camera for v in self.views], [v.mask for v in self.views],
                           HullInit(grid=c.model.hull_grid, n_points=c.model.n_init, seed=c.seed))

    def band_prior(self, dv: DeviceView):
        """(weight, normals) of the silhouette-band prior of view dv (polgs.hullprior), or None without
        objective.lambda_band: the hull rendered as this step renders (the level's antialiasing, the dilation
        mode), with objective.band_lowpass px² (None: the outputs') and gated by a render at
        objective.band_sharp_lowpass px²; the hull is carved again when a resumed fit first needs it."""
        if self.cfg.objective.lambda_band <= 0:
            return None
        if self._hull_prior is None:
            from .hullprior import HullPrior

            pts, nrm, spacing = self._hull if self._hull is not None else self._carve_hull()
            self._hull_prior = HullPrior(pts, nrm, spacing, self.cfg.objective.band_px, seed=self.cfg.seed)
            self._hull = None
        lp = self.cfg.objective.band_lowpass
        return self._hull_prior.at(dv, lowpass=lowpass_at(self.cfg, None) if lp is None else lp,
                                   antialiased=self.antialiased_now(),
                                   dilation=self.cfg.model.raster_dilation,
                                   sharp_lowpass=self.cfg.objective.band_sharp_lowpass)

    def _initial_colors(self, pts: np.ndarray) -> np.ndarray:
        """Mean s0 of the views that see each seed point (inside their masks), else grey."""
        acc = np.zeros((len(pts), 3))
        cnt = np.zeros(len(pts))
        for v in self.views:
            uv, z = v.camera.project(pts)
            ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            ok = (z > 0) & (ui >= 0) & (ui < v.camera.width) & (vi >= 0) & (vi < v.camera.height)
            idx = np.nonzero(ok)[0]
            ok2 = v.mask[vi[idx], ui[idx]]
            idx = idx[ok2]
            s0 = v.s[0][vi[idx], ui[idx]]
            c = s0 if s0.shape[-1] == 3 else np.repeat(s0[..., :1], 3, -1)
            acc[idx] += c
            cnt[idx] += 1
        col = np.where(cnt[:, None] > 0, acc / np.maximum(cnt, 1)[:, None], 0.5)
        return np.clip(col, 0.02, 0.98)

    def _training_views(self) -> tuple[list[DeviceView], list | None]:
        """(device views, AoP targets or None) that full-resolution steps train on: the trainer's own, or with
        cfg.objective.render_crop each view's loss-crop window (polgs.views.to_device's `cropped`; docs/method.md
        "Rendering the loss crop only")."""
        if not self.cfg.objective.render_crop:
            return self.dev, self.aop_targets
        dev = [to_device(v, cropped=True) for v in self.views]
        aops = None
        if self.aop_targets is not None:
            from .azimuth import make_target

            aops = [make_target(loss_crop_view(v), self.cfg.objective.aop_dop_min) for v in self.views]
        return dev, aops

    def _coarse_to_fine(self):
        """polgs.coarse.Levels of cfg.objective.coarse_to_fine (None: every step trains at full resolution)."""
        if not self.cfg.objective.coarse_to_fine:
            return None
        from .coarse import Levels

        make_aop = None
        if self.aop_targets is not None:
            from .azimuth import make_target

            make_aop = lambda v: make_target(v, self.cfg.objective.aop_dop_min)  # noqa: E731
        return Levels(self.cfg.objective.coarse_to_fine, self.views, self.train_dev, self.train_aops, make_aop,
                      cropped=self.cfg.objective.render_crop)

    def train_views(self, it: int) -> tuple[list[DeviceView], list | None]:
        """(device views, AoP targets or None) that iteration it trains on: the full-resolution ones, or
        with cfg.objective.coarse_to_fine its level's (polgs/coarse.py; a level change also resets the density
        control's budget and units)."""
        if self.levels is None:
            return self.train_dev, self.train_aops
        return self.levels.at(it, self.densifier)

    # ---------------------------------------------------------------------------------- stepping
    def rasterize_view(self, dv: DeviceView, it: int | None = None):
        """Stage "render": (surfel activations, polgs.raster.RenderOutput) of view dv at iteration it (None:
        after training; the dilation of `lowpass_at`)."""
        from .raster import render

        act = self.model.activated()
        feats = surfel_features(act, self.cfg.model.roughness,
                                self.env_activation if learned_indirect(self.cfg) else None)
        lowpass = lowpass_at(self.cfg, it)
        if self.cfg.model.raster_lowpass_final is not None:  # one kernel for every value of the schedule
            lowpass = dr.opaque(backend.ad().Float, lowpass)
        return act, render(dv.camera, act.means, act.quats, act.scales, act.opacities, feats,
                           lowpass=lowpass,
                           depth2=self.cfg.objective.lambda_distortion > 0,
                           antialiased=self.antialiased_now(),
                           dilation=self.cfg.model.raster_dilation,
                           check_finite=it is None or self.render_checks)

    # Training renders leave out the rasterizer's NaN/inf test of the surfels (a host sync per step): read_loss
    # stops a non-finite loss before any update and the log line's divergence.check finds a NaN surfel that
    # projects nowhere. True: test them anyway (bench/step.py --check-finite measures the difference).
    render_checks = False

    def antialiased_now(self) -> bool:
        """Whether the current render keeps each splat's integral under the dilation (polgs.raster.render's
        `antialiased`): model.raster_antialiased, or with model.coarse_antialiased a coarse level of
        --coarse-to-fine (its binned pixels are area averages, so a splat's mass, not its peak, is what
        they see; docs/method.md "Coarse to fine")."""
        c = self.cfg.model
        coarse = self.levels is not None and self.levels.factor not in (None, 1)
        return c.raster_antialiased or (c.coarse_antialiased and coarse)

    def shade_view(self, dv: DeviceView, act, out, it: int | None = None) -> ViewRender:
        """Stage "shade": the pBRDF's Stokes images of view dv from its raster output (it: the iteration,
        None after training: everything on)."""
        m = backend.ad()
        H, W = dv.camera.height, dv.camera.width
        nrm = unravel(m.Array3f, out.normal.array)  # out.normal also feeds the windowed terms: gradients add
        spec_on = (it is None or it >= self.cfg.objective.warmup) and self.cfg.model.lobe != "diffuse"
        sh, roughness = shade_pixels(self.cfg, self.env, self.eta, dv, out.features.array, out.alpha.array, nrm,
                                     spec_on, out.depth.array, self.occlusion_tracer(it))
        T = m.TensorXf
        img = lambda v: T(dr.ravel(v), shape=(H, W, 3))  # noqa: E731
        return ViewRender(img(sh.s0), img(sh.s1), img(sh.s2), out, img(sh.specular), img(sh.diffuse), act, nrm,
                          sh.polarized, roughness)

    def render_view(self, dv: DeviceView, it: int | None = None) -> ViewRender:
        """Forward pass of one view: the "render" and "shade" stages (it as in `shade_view`)."""
        return self.shade_view(dv, *self.rasterize_view(dv, it), it)

    def occlusion_tracer(self, it: int | None):
        """The GridTracer that shading at iteration it uses (None: no occlusion, or before the warm-up; it
        None, after training: the current surfels'). With --occlusion the grid is rebuilt from the surfels
        at the end of the warm-up and every model.occlusion_every iterations after it; checkpoints keep
        it, so a resumed fit traces the same grid."""
        c = self.cfg.model
        if not occlusion_on(self.cfg):
            return None
        if it is None:  # after training: the final surfels' grid, built once
            if self._final_tracer is None:
                self._final_tracer = self._build_tracer()
            return self._final_tracer
        if it < self.cfg.objective.warmup:
            return None
        due = (it - self.cfg.objective.warmup) % c.occlusion_every == 0 and self.tracer_it != it
        if self.tracer is None or due:
            self.tracer, self.tracer_it = self._build_tracer(), it
        return self.tracer

    def blending_weights(self, model: SurfelModel) -> np.ndarray:
        """[N]: each surfel's largest blending weight over the full-size training views, in pixels
        (polgs.contribution; density control's prune_weight)."""
        from .contribution import contribution

        with llvm_target.gathers():
            return contribution([v.camera for v in self.views], model.host_activated(), lowpass_at(self.cfg, None),
                                self.cfg.model.raster_antialiased, self.cfg.model.raster_dilation)

    def _build_tracer(self) -> GridTracer:
        return GridTracer(OccupancyGrid.from_surfels(self.model.host_activated(), self.cfg.model.occlusion_grid))

    def objective(self, it: int, r: ViewRender, dv: DeviceView, aop_target=None):
        """Stage "objective": (total loss, {name: weighted term}) of render r of view dv, with that view's
        AoP target (None: no AoP term; polgs.objective)."""
        from .objective import objective

        loss, terms = objective(self.cfg, it, r, dv, aop_target, self.band_prior(dv))
        dr.schedule(*terms.values())  # the terms are computed in the loss's kernel, read only when logged
        return loss, terms

    def read_loss(self, it: int, loss, out, dv: DeviceView | None = None, stats: bool = True):
        """Stage "read" (host syncs): the loss value (TrainingError when it is not finite) and the raster's
        per-surfel statistics density control needs (screen-space gradient norm in the NDC units of dv's
        whole image, also when dv is a --render-crop window; radius in pixels), or (loss, None, None) when
        not `stats` (density control no longer observes: `Densifier.observing`)."""
        lv = float(loss.array[0]) if hasattr(loss, "array") else float(loss[0])
        if not math.isfinite(lv):
            raise TrainingError(divergence.diverged(self.cfg, self.views, f"the loss became {lv}", it))
        if not stats:
            return lv, None, None
        g = out.meta.mean2d_grad_norm(dv.image_size if dv is not None else None)
        return lv, np.asarray(g, np.float64), np.asarray(out.meta.radii, np.float64)

    def optimize(self, it: int) -> None:
        """Stage "optimizer": the position learning rate of iteration it, one Adam step of every group."""
        self.opt.lrs["means"] = _lr_means(self.cfg, self.extent, it)
        update_params((self.model, self.env), self.opt.step(self.params))

    def control_density(self, it: int, grad2d: np.ndarray | None, radii: np.ndarray | None) -> dict | None:
        """Stage "density": accumulate the step's statistics (none read: nothing to accumulate), then
        clone/split/prune/reset when due (what was done, or None)."""
        if grad2d is not None:
            self.densifier.observe(grad2d, radii)
        return self.densifier.step(it + 1, self.model, self.opt, len(self.dev), self.cfg.iterations)

    def _stage(self, name: str, fn, *args, evaluate=lambda out: out):
        """fn(*args); with a timing hook set, the stage's results (`evaluate(out)`) are evaluated and the
        device waited for, and the hook gets (name, wall seconds). Without one nothing is forced: the
        stages fuse as Dr.Jit traces them."""
        if self.timing is None:
            return fn(*args)
        dr.sync_thread()
        t0 = time.perf_counter()
        out = fn(*args)
        todo = evaluate(out)
        if todo is not None:
            dr.eval(todo)
        dr.sync_thread()
        self.timing(name, time.perf_counter() - t0)
        return out

    def step(self, it: int) -> StepStats:
        """One training iteration, the stages of STAGES in order; its kernels compile with the LLVM gather
        lowering that polgs.llvm_target chose for this machine (docs/raster.md "Gathers on the CPU")."""
        with llvm_target.gathers():
            return self._step(it)

    def _step(self, it: int) -> StepStats:
        stage = self._stage
        idx = self.sampler.next()
        dev, aops = self.train_views(it)
        dv, aop = dev[idx], (aops[idx] if aops is not None else None)
        act, out = stage("render", self.rasterize_view, dv, it,
                         evaluate=lambda r: [r[1].features, r[1].alpha, r[1].depth, r[1].normal])
        r = stage("shade", self.shade_view, dv, act, out, it, evaluate=lambda v: [v.s0, v.s1, v.s2])
        loss, terms = stage("objective", self.objective, it, r, dv, aop, evaluate=lambda t: [t[0], *t[1].values()])
        stage("backward", dr.backward, loss, evaluate=lambda _: [dr.grad(p) for p in self.params.values()])
        stats = self.densifier.observing(it, self.cfg.iterations)
        lv, grad2d, radii = stage("read", self.read_loss, it, loss, out, dv, stats, evaluate=lambda _: None)
        stage("optimizer", self.optimize, it, evaluate=lambda _: None)
        info = stage("density", self.control_density, it, grad2d, radii, evaluate=lambda _: None)
        if self.model.n == 0:
            raise TrainingError(f"every surfel was pruned at iteration {it}")
        return StepStats(lv, self.model.n, terms, info)

    # ------------------------------------------------------------------------------ checkpoints
    @property
    def params(self) -> dict:
        """Every trained array by name, as its owner holds it: the model's groups and the environment's
        "envmap" (the optimizer keeps only its state; polgs.optim.update_params hands new values back)."""
        return {**self.model.params, **self.env.params}

    def state_dict(self) -> dict[str, dict]:
        """Every component's state: surfels, environment, optimizer, density control, view sampler, and
        with --occlusion past the warm-up the occupancy grid and the iteration it was built at."""
        states = {"model": self.model.state_dict(), "env": self.env.state_dict(), "opt": self.opt.state_dict(),
                  "dens": self.densifier.state_dict(), "views": self.sampler.state_dict()}
        if self.tracer is not None:
            states["occlusion"] = {**self.tracer.grid.state_dict(), "built_at": self.tracer_it}
        return states

    def load_state_dict(self, states: dict[str, dict]) -> None:
        """ValueError when a component is missing or its state does not fit this configuration."""
        missing = [c for c in ("model", "env", "opt", "dens", "views") if c not in states]
        if missing:
            raise ValueError(f"it has no {', '.join(missing)} state")
        self.model.load_state_dict(states["model"])
        self.env.load_state_dict(states["env"])
        self.opt.load_state_dict(states["opt"], self.params)
        self.densifier.load_state_dict(states["dens"])
        if len(self.densifier.state.count) != self.model.n:
            raise ValueError(f"its density-control state covers {len(self.densifier.state.count)} surfels, "
                             f"the model {self.model.n}")
        self.sampler.load_state_dict(states["views"])
        self.tracer = None
        if occlusion_on(self.cfg) and "occlusion" in states:
            st = states["occlusion"]
            self.tracer, self.tracer_it = GridTracer(OccupancyGrid.from_state(st)), int(st["built_at"])

    def save_checkpoint(self, it: int) -> Path:
        """Everything needed to continue exactly (state_dict), written atomically to run/checkpoint.npz."""
        meta = {"iteration": it, "config": self.cfg.to_json(), "dataset": self.dataset_fp}
        arrays = pack_checkpoint(self.state_dict(), meta)
        for k, v in arrays.items():
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                raise TrainingError(f"refusing to write a checkpoint with NaN/inf in {k} (iteration {it})")
        path = self.out / "checkpoint.npz"
        save_npz_atomic(path, arrays)
        return path

    def _read_checkpoint(self, path: Path) -> tuple[int, dict[str, dict]]:
        """(iteration, component states) of a checkpoint of this dataset (CheckpointError naming the file)."""
        data, meta = open_checkpoint(path, self.dataset_fp)  # refuses another dataset's checkpoint
        return int(meta["iteration"]), checkpoint_states(path, data, meta)

    def _from_checkpoint(self, fn, path: Path | None = None):
        """fn() with its KeyError/ValueError turned into one CheckpointError naming the checkpoint."""
        path = path or self.out / "checkpoint.npz"
        try:
            return fn()
        except (KeyError, ValueError, TypeError) as e:
            if isinstance(e, CheckpointError):
                raise
            what = f"it has no {e.args[0]}" if isinstance(e, KeyError) else str(e)
            raise CheckpointError(f"{path} does not fit this fit ({what}); resume it with the config it was made "
                               "with, or fit into a new folder") from None

    def load_checkpoint(self, path: Path | None = None) -> int:
        """Load every component's state from a checkpoint; returns its iteration (where run() goes on)."""
        path = path or self.out / "checkpoint.npz"
        it, states = self._read_checkpoint(path)
        self._from_checkpoint(lambda: self.load_state_dict(states), path)
        self.start_it = it
        return it

    # ------------------------------------------------------------------------------------- loop
    def _on_signal(self, signum, frame):  # noqa: ARG002
        self._stop = True

    def run(self, until: int | None = None) -> "Trainer":
        """Train up to iteration `until` (default: cfg.iterations) from start_it (0, or the iteration of
        the checkpoint run.resume loaded), checkpointing on the way; Ctrl-C / SIGTERM stop after the step
        in progress with one checkpoint written (TrainingInterrupted)."""
        cfg, run = self.cfg, self.run_settings
        until = cfg.iterations if until is None else min(until, cfg.iterations)
        it = self.start_it
        saved = None  # the iteration of the last checkpoint written
        self._stop = False
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, self._on_signal)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.iterations, initial=it, unit="it", dynamic_ncols=True)
        t0, it0 = time.perf_counter(), it
        try:
            with open(self.log_path, "a") as log:
                # density control since the last log line (off_mask, spanning: --densify.mask-prune's tests)
                counts = ("cloned", "split", "pruned", "off_mask", "spanning")
                dens = dict.fromkeys((*counts, "opacity_resets"), 0)
                while it < until and not self._stop:
                    stats = self.step(it)
                    it += 1
                    if stats.densify:
                        for k in counts:
                            dens[k] += int(stats.densify.get(k, 0))
                        dens["opacity_resets"] += int(bool(stats.densify.get("opacity_reset")))
                    if bar is not None:
                        bar.update(1)
                    if it % run.log_every == 0 or it == cfg.iterations:
                        if (why := divergence.check(self, it)) is not None:  # where the loss is read anyway
                            raise TrainingError(why)
                        rate = (it - it0) / max(time.perf_counter() - t0, 1e-9)
                        rec = {"iteration": it, "loss": stats.loss, **stats.log_terms(), "surfels": stats.n,
                               **dens, "it_per_s": rate}
                        if self.levels is not None:  # the binning of the step just logged
                            rec["binning"] = self.levels.factor
                        dens = dict.fromkeys(dens, 0)
                        log.write(json.dumps(rec) + "\n")
                        log.flush()
                        if bar is not None:
                            bar.set_postfix(loss=f"{stats.loss:.4f}", surfels=stats.n)
                    if it % run.checkpoint_every == 0:
                        self.save_checkpoint(it)
                        saved = it
            if saved != it:
                self.save_checkpoint(it)
        finally:
            if bar is not None:
                bar.close()
            for s, h in old.items():
                signal.signal(s, h)
        self.start_it = self.iterations_done = it
        if self._stop:
            raise TrainingInterrupted(f"interrupted at iteration {it}; checkpoint written to "
                                      f"{self.out / 'checkpoint.npz'}; rerun with --resume to continue")
        return self
