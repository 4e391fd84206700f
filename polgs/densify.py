"""Adaptive density control of Gaussian Surfels / 3DGS, as a strategy object with explicit state.

Per step the trainer hands in each surfel's screen-space positional gradient norm and screen radius;
every `interval` steps inside [start, stop) the strategy clones small surfels with a large gradient,
splits large ones into two smaller ones sampled on their plane, and prunes transparent and oversized ones.
Every `opacity_reset_every` steps it scales the opacities down (the official PolGS code multiplies them
by 0.12 every 1000 iterations; 3DGS clamps them to 0.01 every 3000) so that surfels which are not needed
fade and get pruned.

Growth follows the data: given the training views, the strategy
caps the count at `budget_per_pixel` surfels per observed mask pixel summed over the views, and
scales the gradient threshold with the image size, `grad_threshold * grad_threshold_res / res`
(res = sqrt(W H)): the NDC-scaled gradient of a surfel of a given size in pixels grows as the image
shrinks, so a fixed threshold keeps splitting pixel-sized surfels on small images.

With `mask_prune` the masks also police the surfels from the first densification on (the opacity-reset
gated size pruning waits for the first reset): a background pixel means its whole ray is empty, so a
surfel whose centre projects onto a training view's background (more than `mask_prune_px` pixels from the
mask) is pruned, and one whose disc (centre ± 1σ along its two axes) reaches the background is split into
two smaller ones, so that nothing keeps spanning the holes between thin parts (docs/method.md, "Density
control").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .activation import expit, inverse_sigmoid
from .config import DensifyConfig
from .init_hull import grow_mask, mask_lookup
from .model import SurfelModel
from .rotation import quat_to_matrix
from .optim import Adam, update_params


@dataclass
class DensifyState:
    grad_accum: np.ndarray = field(default_factory=lambda: np.zeros(0))
    count: np.ndarray = field(default_factory=lambda: np.zeros(0))
    max_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))


def surfel_budget(cfg: DensifyConfig, masks) -> int:
    """Most surfels densification may grow to: budget_per_pixel x the mask pixels of all views
    (masks: [H, W] bool arrays), never above max_surfels."""
    if cfg.budget_per_pixel <= 0:
        return int(cfg.max_surfels)
    observed = sum(int(np.count_nonzero(mk)) for mk in masks)
    return int(min(cfg.max_surfels, max(1, round(cfg.budget_per_pixel * observed))))


def scaled_grad_threshold(cfg: DensifyConfig, width: float, height: float) -> float:
    """grad_threshold for images of width x height (unchanged at sqrt(W H) = grad_threshold_res)."""
    if cfg.grad_threshold_res <= 0:
        return float(cfg.grad_threshold)
    return float(cfg.grad_threshold * cfg.grad_threshold_res / np.sqrt(float(width) * float(height)))


class Densifier:
    """Strategy: `observe` after every backward pass, `step` once per iteration.

    views (polgs.views.TrainView list, optional): the training views. With them the count is capped by
    :func:`surfel_budget` and the threshold scaled by :func:`scaled_grad_threshold` (mean image size);
    without them only max_surfels and the unscaled grad_threshold apply."""

    def __init__(self, cfg: DensifyConfig, extent: float, n: int, seed: int = 0, views=None, weigh=None):
        self.cfg = cfg
        self.weigh = weigh  # model -> [N] blending weights (polgs.contribution); needed for prune_weight > 0
        self.extent = float(extent)
        self.rng = np.random.default_rng(seed)
        self.state = DensifyState(np.zeros(n), np.zeros(n), np.zeros(n))
        self.resets = 0
        self.budget = int(cfg.max_surfels)
        self.grad_threshold = float(cfg.grad_threshold)
        self.silhouettes: list = []  # (camera, mask grown by mask_prune_px) per view, with mask_prune
        self.level = 1  # the binning of the views being trained on (coarse to fine: `set_level`)
        if views is not None and len(views) > 0:
            self.budget = surfel_budget(cfg, [v.mask for v in views])
            w = np.mean([v.camera.width for v in views])
            h = np.mean([v.camera.height for v in views])
            self.grad_threshold = scaled_grad_threshold(cfg, w, h)
            if cfg.mask_prune:
                self.silhouettes = [(v.camera, grow_mask(v.mask, cfg.mask_prune_px)) for v in views]
        self.full_budget = self.budget  # the full-size views' (a coarse level's with densify.coarse_budget "full")

    def set_level(self, factor: int, masks) -> None:
        """Coarse to fine (polgs/coarse.py): the views are now binned factor x factor, with these masks.
        The budget becomes the level's (:func:`surfel_budget` of its masks: it grows with the resolution), or
        with densify.coarse_budget "full" stays the full-size views'; `observe` reads the statistics in
        full-resolution pixels from now on, so that one densification interval may span a level change and
        the thresholds keep their meaning (gradient: the level's own size-scaled threshold; radius:
        full-resolution pixels). The mask test stays at full resolution."""
        self.level = int(factor)
        self.budget = self.full_budget if self.cfg.coarse_budget == "full" else surfel_budget(self.cfg, masks)

    def off_mask(self, pts: np.ndarray) -> np.ndarray:
        """[N] int: the views in which points [N, 3] project into the image but off the grown mask."""
        count = np.zeros(len(pts), np.int32)
        for cam, mask in self.silhouettes:
            _, in_image, on_mask = mask_lookup(cam, mask, pts)
            count += in_image & ~on_mask
        return count

    def mask_violations(self, means: np.ndarray, quats: np.ndarray, scales: np.ndarray):
        """(off-centre, spanning): [N] bool each; a surfel is off-centre when its centre falls on some view's
        background, spanning when (not off-centre) a point at ±1σ along one of its two axes does."""
        n = len(means)
        axes = quat_to_matrix(quats.astype(np.float64))[:, :, :2] * scales[:, None, :]  # [N, 3, 2]
        pts = np.concatenate([means, means + axes[:, :, 0], means - axes[:, :, 0],
                              means + axes[:, :, 1], means - axes[:, :, 1]])
        off = (self.off_mask(pts) > 0).reshape(5, n)
        return off[0], off[1:].any(0) & ~off[0]

    def observe(self, grad2d_norm: np.ndarray, radii: np.ndarray) -> None:
        """Accumulate the gradient statistics of one rendered view (visible = radius > 0)."""
        if self.level != 1:  # a coarse level: in full-resolution units (`set_level`)
            grad2d_norm, radii = grad2d_norm / self.level, radii * self.level
        vis = radii > 0
        s = self.state
        # in place, no boolean-index copies (3x faster at 100k surfels, the same numbers)
        np.add(s.grad_accum, grad2d_norm, out=s.grad_accum, where=vis)
        s.count += vis
        np.maximum(s.max_radius, radii, out=s.max_radius)

    def state_dict(self) -> dict:
        """The per-surfel accumulators, the reset count and the split rng (what a resume needs)."""
        s = self.state
        return {"grad_accum": s.grad_accum.copy(), "count": s.count.copy(), "max_radius": s.max_radius.copy(),
                "resets": int(self.resets), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        """ValueError when a field is missing or the accumulators differ in length."""
        missing = [k for k in ("grad_accum", "count", "max_radius", "resets", "rng") if k not in state]
        if missing:
            raise ValueError(f"the density-control state lacks {', '.join(missing)}")
        acc = [np.array(state[k], np.float64).reshape(-1) for k in ("grad_accum", "count", "max_radius")]
        if len({len(a) for a in acc}) != 1:
            raise ValueError("the density-control accumulators differ in length")
        self.state = DensifyState(*acc)
        self.resets = int(state["resets"])
        self.rng.bit_generator.state = state["rng"]

    def stop_at(self, iterations: int) -> int:
        """The iteration densification stops at in a fit of `iterations` (densify.stop, or T/2)."""
        return self.cfg.stop if self.cfg.stop is not None else iterations // 2

    def observing(self, it: int, iterations: int) -> bool:
        """Whether iteration it's statistics can still be used: `step(it + 1)` follows `observe` of it, and
        nothing reads the accumulators from the stop on. After it the trainer reads no statistics (a host
        transfer and a wait on the backward pass each step) and calls no `observe`."""
        return it + 1 < self.stop_at(iterations)

    def step(self, it: int, model: SurfelModel, opt: Adam, n_views: int, iterations: int) -> dict | None:
        """Densify/prune/reset when due; returns counts of what was done, or None."""
        c = self.cfg
        info = None
        interval = max(c.interval, n_views)
        stop = self.stop_at(iterations)
        if c.start <= it < stop and it > 0 and it % interval == 0:
            info = self.densify_and_prune(model, opt, prune_big=self.resets > 0)
        if c.opacity_reset_every > 0 and it > 0 and it % c.opacity_reset_every == 0 and it < stop:
            self.reset_opacity(model, opt)
            info = dict(info or {}, opacity_reset=True)
        if c.prune_weight > 0 and it == stop and it > 0:
            info = dict(info or {}, **self.prune_hidden(model, opt))
        return info

    def prune_hidden(self, model: SurfelModel, opt: Adam) -> dict:
        """Prune the surfels whose blending weight (`weigh`: the largest over the training views of the
        weight summed over a view's pixels, polgs.contribution) is below prune_weight pixels: those hidden
        behind others in every view, or covering almost nothing (docs/method.md "Pruning by weight").
        Never all of them."""
        if self.weigh is None:
            raise ValueError("densify.prune_weight needs the Densifier's weigh function")
        weight = np.asarray(self.weigh(model), np.float64)
        keep = weight >= self.cfg.prune_weight
        if not keep.any():
            keep[np.argmax(weight)] = True
        idx = np.nonzero(keep)[0]
        h = model.to_host()
        update_params([model], {k: v[idx] for k, v in h.items()}, opt, idx)
        s = self.state
        self.state = DensifyState(s.grad_accum[idx], s.count[idx], s.max_radius[idx])
        return {"pruned": int(len(keep) - len(idx)), "n": int(len(idx))}

    def densify_and_prune(self, model: SurfelModel, opt: Adam, prune_big: bool = True) -> dict:
        c, s = self.cfg, self.state
        h = model.to_host()
        n = len(h["means"])
        grads = np.where(s.count > 0, s.grad_accum / np.maximum(s.count, 1), 0.0)
        scales = np.exp(h["log_scales"])
        big = scales.max(1) > c.percent_dense * self.extent
        hot = grads >= self.grad_threshold
        off_centre = spanning = np.zeros(n, bool)
        n_off = 0  # centres the mask test found off the masks: existing surfels and new split children
        if self.silhouettes:
            off_centre, spanning = self.mask_violations(h["means"], h["quats"], scales)
        room = max(self.budget - n, 0)
        clone = np.nonzero(hot & ~big & ~spanning)[0]
        split = np.nonzero((hot & big) | spanning)[0]
        if len(clone) + len(split) > room:  # keep the hottest within the budget, the spanning ones first
            prio = np.where(spanning, np.inf, grads)
            order = np.argsort(-prio[np.concatenate([clone, split])], kind="stable")[:room]
            keep = np.concatenate([clone, split])[order]
            clone, split = np.intersect1d(clone, keep), np.intersect1d(split, keep)

        parts = {k: [v] for k, v in h.items()}
        index = [np.arange(n)]
        # clones: identical copies (they separate under the next gradients)
        for k in h:
            parts[k].append(h[k][clone])
        index.append(clone)
        # splits: two children sampled on the parent's plane, scales / 1.6
        if len(split):
            Rm = quat_to_matrix(h["quats"][split].astype(np.float64))
            for _ in range(2):
                off = self.rng.normal(size=(len(split), 2)) * scales[split]
                pos = h["means"][split] + np.einsum("nij,nj->ni", Rm[:, :, :2], off)
                parts["means"].append(pos.astype(np.float32))
                parts["log_scales"].append(np.log(scales[split] / 1.6).astype(np.float32))
                for k in [k for k in h if k not in ("means", "log_scales")]:  # the children inherit the rest
                    parts[k].append(h[k][split])
                index.append(split)
        new = {k: np.concatenate(v) for k, v in parts.items()}
        idx = np.concatenate(index)

        opac = expit(new["opacity_logit"][:, 0])
        prune = opac < c.min_opacity
        if self.silhouettes:  # the clones share their parent's centre; the split children get their own test
            born = n + len(clone)
            prune[:born] |= off_centre[idx[:born]]
            children_off = self.off_mask(new["means"][born:]) > 0
            prune[born:] |= children_off
            n_off = int(off_centre.sum() + children_off.sum())
        is_parent_split = np.zeros(len(idx), bool)
        is_parent_split[split] = True  # the parents are replaced by their children
        prune |= is_parent_split
        if prune_big:
            radius = np.concatenate([s.max_radius, s.max_radius[idx[n:]]])
            big_world = np.exp(new["log_scales"]).max(1) > c.max_world_scale * self.extent
            prune |= (radius > c.max_screen_radius) | big_world
        keep = ~prune
        if keep.sum() == 0:
            keep[np.argmax(opac)] = True  # never prune everything
        new = {k: v[keep] for k, v in new.items()}
        idx = idx[keep]
        update_params([model], new, opt, idx)
        m = len(idx)
        self.state = DensifyState(np.zeros(m), np.zeros(m), np.zeros(m))
        return {"cloned": int(len(clone)), "split": int(len(split)), "pruned": int(prune.sum()), "n": m,
                "off_mask": n_off, "spanning": int(spanning.sum())}

    def reset_opacity(self, model: SurfelModel, opt: Adam) -> None:
        h = model.to_host()
        opac = expit(h["opacity_logit"])
        h["opacity_logit"] = inverse_sigmoid(opac * self.cfg.opacity_reset_factor).astype(np.float32)
        update_params([model], {"opacity_logit": h["opacity_logit"]})
        opt.reset_moments("opacity_logit")
        self.resets += 1
