"""Coarse-to-fine training images (DashGaussian's resolution schedule; docs/method.md, "Coarse to fine").

`FitConfig.objective.coarse_to_fine` (--coarse-to-fine) lists the iterations at which the training images
double in size: with k entries the fit starts on views binned 2^k x 2^k, and from the last entry on it
trains on the dataset's own images. Each level's views are binned once, when the level is first reached
(`bin_view`: the area average of the masked s0, s1, s2, the mask's covered fraction, the camera binned by
polgs.camera's convention), and the density control is told the level (`Densifier.set_level`): its surfel
budget is the level's, so it grows with the resolution, and its screen-space statistics are read in
full-resolution pixels.
"""

from __future__ import annotations

import numpy as np

from .camera import bin_image

MIN_LEVEL_SIZE = 8  # the coarsest level's views keep at least this many pixels on each side


def level_factor(schedule: tuple[int, ...], it: int) -> int:
    """The binning factor of iteration `it`: 2 ** (number of schedule entries still ahead of it)."""
    return 2 ** sum(1 for s in schedule if it < s)


def levels(schedule: tuple[int, ...], iterations: int) -> list[tuple[int, int, int]]:
    """[(first iteration, end iteration, factor)] of the levels a fit of `iterations` trains on, coarsest
    first (empty spans left out); the last is factor 1 when the schedule ends before `iterations`."""
    bounds = [0, *[min(s, iterations) for s in schedule], iterations]
    out = []
    for k in range(len(bounds) - 1):
        if bounds[k + 1] > bounds[k]:
            out.append((bounds[k], bounds[k + 1], 2 ** (len(schedule) - k)))
    return out


def work_fraction(schedule: tuple[int, ...], iterations: int, width: int, height: int) -> float:
    """Rasterized pixels summed over the iterations, relative to a fit at full resolution throughout
    (the work proxy of docs/bench.md; views of width x height)."""
    if iterations <= 0:
        return 1.0
    px = sum((b - a) * (width // f) * (height // f) for a, b, f in levels(schedule, iterations))
    return px / float(iterations * width * height)


def check_sizes(schedule: tuple[int, ...], views) -> None:
    """ValueError naming the option when the coarsest level would bin some view below MIN_LEVEL_SIZE."""
    f = level_factor(schedule, 0)
    for v in views:
        w, h = v.camera.width // f, v.camera.height // f
        if min(w, h) < MIN_LEVEL_SIZE:
            raise ValueError(f"--coarse-to-fine: {len(schedule)} levels bin view {v.name}'s "
                             f"{v.camera.width}x{v.camera.height} images {f}x{f} to {w}x{h} "
                             f"(at least {MIN_LEVEL_SIZE} pixels a side); give fewer iterations")


def bin_view(v, f: int):
    """A polgs.views.TrainView binned f x f: s0, s1, s2 the area average of the masked images (what a
    render on a black background would show at that size), the mask where any of the block is covered
    (its covered fraction is in the binned s0), the camera `Camera.binned(f)`."""
    from .views import TrainView

    if f == 1:
        return v
    mk = v.mask[..., None]
    s = np.stack([bin_image(c * mk, f) for c in v.s]).astype(np.float32)
    return TrainView(name=v.name, camera=v.camera.binned(f), s=s, mask=bin_image(v.mask, f) > 0)


class Levels:
    """The trainer's views per level (polgs.fit.Trainer.train_views): built once per level, when the
    schedule first reaches it; the full-resolution level is the trainer's own views."""

    def __init__(self, schedule: tuple[int, ...], views, dev, aop_targets, make_aop=None, cropped: bool = False):
        check_sizes(schedule, views)
        self.schedule = tuple(schedule)
        self.views, self.full = views, (dev, aop_targets)
        self.make_aop = make_aop  # TrainView -> AoP target (None: no AoP term)
        self.cropped = cropped  # --render-crop: a level's views are their loss crops too
        self.factor: int | None = None
        self.current = self.full
        self.current_views = views

    def at(self, it: int, densifier) -> tuple[list, list | None]:
        """(device views, AoP targets) of iteration it's level; on a level change the coarser level is
        dropped (never reached again) and `densifier.set_level` is told the new one."""
        from .views import loss_crop_view, outside_weight, to_device

        f = level_factor(self.schedule, it)
        if f != self.factor:
            if f == 1:
                self.current, self.current_views = self.full, self.views
            else:
                tv = [bin_view(v, f) for v in self.views]
                dev = [to_device(b, outside=bin_image(outside_weight(v.mask), f), cropped=self.cropped)
                       for v, b in zip(self.views, tv)]
                aop = None
                if self.make_aop is not None:
                    aop = [self.make_aop(loss_crop_view(b) if self.cropped else b) for b in tv]
                self.current, self.current_views = (dev, aop), tv
            self.factor = f
            densifier.set_level(f, [v.mask for v in self.current_views])
        return self.current
