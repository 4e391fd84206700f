"""The memory a command needs, estimated from its settings before any work (docs/guarantees.md,
"The limits it enforces").

A setting whose estimate exceeds this machine's memory is a UsageError (exit status 2) naming the option,
the estimate and the memory, before anything is read or written: a typo such as `--hull-grid 1024` ends
in one line, not in a MemoryError or a segfault after the training. The estimates are the peak resident
memory per unit measured at small sizes on LLVM (x86-64, 2 threads), rounded up; they are meant to tell a
plan from a typo, not to budget a machine to the last gigabyte.
"""

from __future__ import annotations

import os
from pathlib import Path

from .commandline import UsageError

# bytes per unit (measured peak RSS growth, rounded up)
HULL_BYTES_PER_VOXEL = 150  # visual-hull carving: float64 voxel centres, projections, gradients (136 measured at 256³)
SURFEL_BYTES = 2560  # per seeded surfel: parameters, Adam moments, density state, raster buffers (~2000 measured)
ENV_BYTES_PER_TEXEL = 300  # cube map 6 R²: texels, mip chain, Adam moments, gradients (276 measured at R = 512)
TSDF_BYTES_PER_VOXEL = 48  # open3d's UniformTSDFVolume and marching cubes (47 measured at 384³)
RENDER_BYTES_PER_PIXEL = 512  # one Mitsuba view (spectral polarized, LLVM) and its outputs (~360 measured at 1024²)
MAX_SAMPLES_PER_VIEW = 2**32 - 1  # Mitsuba renders a view's W×H×spp samples as one 32-bit-indexed wavefront


MEMORY_ENV = "POLGS_MEMORY_GIB"  # the memory to plan against instead (a share of a shared machine; the tests)


def machine_memory() -> int:
    """This machine's memory in bytes: the physical memory, or the cgroup's limit where that is lower, or
    POLGS_MEMORY_GIB where that is set."""
    env = os.environ.get(MEMORY_ENV)
    if env is not None:
        try:
            gb = float(env)
        except ValueError:
            gb = -1.0
        if not 0 < gb < 2**40:
            raise UsageError(f"{MEMORY_ENV}={env!r} must be a positive number of GiB")
        return int(gb * 2**30)
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for p in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(p).read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return total


def gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check(needs: list[tuple[str, float]], memory: int | None = None) -> None:
    """UsageError for the first (option text, bytes) whose bytes exceed the machine's memory."""
    memory = machine_memory() if memory is None else memory
    for option, need in needs:
        if need > memory:
            raise UsageError(f"{option} needs about {gib(need)} of memory (estimate), more than this machine's "
                             f"{gib(memory)}; choose a smaller value")


def fit_needs(cfg) -> list[tuple[str, float]]:
    """What each memory-deciding setting of a FitConfig needs, as (option text, bytes)."""
    from .config import flag

    m, env, res = cfg.model, cfg.environment.env_resolution, cfg.outputs.mesh_resolution
    needs = [(f"{flag('hull_grid')} {m.hull_grid}", HULL_BYTES_PER_VOXEL * m.hull_grid**3),
             (f"{flag('n_init')} {m.n_init}", SURFEL_BYTES * m.n_init),
             (f"{flag('env_resolution')} {env}", ENV_BYTES_PER_TEXEL * 6 * env**2)]
    if cfg.outputs.mesh == "tsdf":
        needs.append((f"{flag('mesh_resolution')} {res}", TSDF_BYTES_PER_VOXEL * res**3))
    return needs


def render_needs(width: int, height: int, spp: int) -> list[tuple[str, float]]:
    """What one polsynth view of width x height needs; UsageError past Mitsuba's samples per view."""
    if width * height * spp > MAX_SAMPLES_PER_VIEW:
        raise UsageError(f"--spp {spp} at {width}x{height} is {width * height * spp} samples per view; Mitsuba "
                         f"renders at most {MAX_SAMPLES_PER_VIEW} (2^32 - 1) per view: lower --spp or the size")
    return [(f"--width {width} --height {height}", RENDER_BYTES_PER_PIXEL * width * height)]
