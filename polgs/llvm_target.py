"""How Dr.Jit's LLVM backend compiles gathers: AVX-512 gather instructions or scalar loads.

Why: Dr.Jit's gathers, as LLVM compiles them with the CPU's vector gather instructions, can be several
times slower than the same kernel with scalar loads: on the 2-core Ice Lake VM we develop on, a kernel
that only gathers 1M random 32-bit values runs 4x faster with scalar loads (docs/raster.md, "Gathers on
the CPU"). LLVM's x86 tuning flag ``prefer-no-gather`` makes it lower ``llvm.masked.gather`` to scalar
loads. Whether it pays depends on the machine, hence the probe. Dr.Jit writes the target's
feature string into every kernel it compiles (so the two forms are different kernels in its caches), and
drjit-core's public C API ``jit_llvm_set_target`` sets that string; Dr.Jit 1.5 has no Python binding for
it, so this module calls it through ctypes and does nothing where the symbols are missing.

Modes (environment variable ``POLGS_LLVM_GATHERS``, checked when the LLVM backend is set up, applied
when the first :func:`gathers` scope opens, so commands that never train pay no probe):

* ``auto`` (default): time one gather kernel both ways on this machine (:func:`probe`) and take scalar
  loads only when they clearly win (:func:`choose`);
* ``vector``: Dr.Jit's default, the gather instructions;
* ``scalar``: scalar loads.

The mode applies inside :func:`gathers` scopes only (the training step runs in one: polgs.fit.Trainer.step),
so nothing else in the process (Mitsuba in the same process, say) changes how it compiles. The rasterizer's
per-entry copy and compositing kernels run under :func:`vector_gathers`: their gathers sit among enough
arithmetic to hide the instruction's latency, and scalar loads made them slower there (docs/raster.md).
The two forms compute the same values (tests/test_llvm_target.py renders and differentiates in both).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import time

import drjit as dr

from . import backend
# the variable, its modes and its check live in polgs/backend.py (set_backend checks it; this module applies it)
from .backend import GATHERS_ENV as ENV  # noqa: F401 (named here too: tests and bench/ set LT.ENV)
from .backend import GATHERS_MODES as MODES
from .backend import gathers_env_mode as env_mode

SCALAR_FEATURE = "+prefer-no-gather"
# auto takes scalar loads when a pure gather kernel runs in at most this fraction of the vector time
AUTO_RATIO = 0.6


class _Core:
    """drjit-core's LLVM target functions (C++ linkage in Dr.Jit 1.5: mangled names), or unavailable."""

    NAMES = {"set": "_Z19jit_llvm_set_targetPKcS0_j", "cpu": "_Z19jit_llvm_target_cpuv",
             "features": "_Z24jit_llvm_target_featuresv", "width": "_Z21jit_llvm_vector_widthv"}

    def __init__(self):
        self.ok = False
        try:
            lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
            f = {k: getattr(lib, v) for k, v in self.NAMES.items()}
        except (OSError, AttributeError):
            return
        f["set"].argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
        f["set"].restype = None
        f["cpu"].restype = f["features"].restype = ctypes.c_char_p
        f["width"].restype = ctypes.c_uint32
        self.f = f
        self.ok = True

    def get(self) -> tuple[bytes, bytes, int]:
        f = self.f
        return f["cpu"]() or b"", f["features"]() or b"", int(f["width"]())

    def set(self, cpu: bytes, features: bytes, width: int) -> None:
        self.f["set"](cpu, features, width)


_core: _Core | None = None
_base: tuple[bytes, bytes, int] | None = None  # Dr.Jit's own target (vector gathers)
_mode: str | None = None  # "vector" or "scalar" once configured
_active_scalar = False  # whether the target now holds the scalar-load feature
_probe_times: tuple[float, float] | None = None


def _features(scalar: bool) -> bytes:
    parts = [p for p in _base[1].decode().split(",") if p and p.lstrip("+-") != SCALAR_FEATURE[1:]]
    if scalar:
        parts.append(SCALAR_FEATURE)
    return ",".join(parts).encode()


def _apply(scalar: bool) -> None:
    global _active_scalar
    cpu, _, width = _base
    _core.set(cpu, _features(scalar), width)
    _active_scalar = scalar


def _target() -> tuple[bytes, bytes, int] | None:
    """Dr.Jit's own LLVM target (cpu, features, width) on any CPU, or None where drjit-core's target
    functions are missing or there is no LLVM backend (read once, then kept)."""
    global _core, _base
    if _core is None:
        _core = _Core()
        if _core.ok and dr.has_backend(dr.JitBackend.LLVM):
            from drjit.llvm import UInt32

            dr.eval(UInt32(0) + 1)  # initializes the LLVM backend (its target strings)
            _base = _core.get()
    return _base if _core.ok else None


def available() -> bool:
    """True when this Dr.Jit exposes the target functions and the LLVM backend targets x86."""
    t = _target()
    return bool(t and t[0] and b"avx" in t[1])


def target_cpu() -> str | None:
    """The CPU name Dr.Jit's LLVM kernels are compiled for (e.g. "znver2", "icelake-server"), or None where
    drjit-core's target functions are missing."""
    t = _target()
    return t[0].decode() or None if t else None


def vector_width() -> int | None:
    """Lanes per SIMD packet of Dr.Jit's LLVM kernels on this CPU (8 with AVX2, 16 with AVX-512, 4 with
    NEON), or None where drjit-core's target functions are missing (polgs.raster's tile layout reads it:
    docs/raster.md "Tile layout")."""
    t = _target()
    return int(t[2]) or None if t else None


def choose(t_vector: float, t_scalar: float) -> str:
    """The auto mode's rule: "scalar" when the scalar-load kernel takes <= AUTO_RATIO of the vector one."""
    return "scalar" if t_scalar <= AUTO_RATIO * t_vector else "vector"


def probe(n: int = 1 << 20, reps: int = 5) -> tuple[float, float]:
    """(vector, scalar) seconds of one kernel gathering n random 32-bit values, best of reps each."""
    import numpy as np
    from drjit.llvm import UInt32

    src = UInt32(np.arange(n, dtype=np.uint32))
    idx = UInt32(np.random.default_rng(0).permutation(n).astype(np.uint32))
    dr.eval(src, idx)
    times = []
    for scalar in (False, True):
        with _scope(scalar):
            best = float("inf")
            for k in range(reps + 1):  # the first run compiles
                dr.sync_thread()
                t0 = time.perf_counter()
                dr.eval(dr.gather(UInt32, src, idx))
                dr.sync_thread()
                if k:
                    best = min(best, time.perf_counter() - t0)
        times.append(best)
    return times[0], times[1]


def configure(mode: str | None = None) -> str:
    """Set how kernels compiled inside :func:`gathers` lower gathers; returns "vector" or "scalar".

    mode None: :func:`env_mode`; auto probes once per process. ValueError for an unknown mode."""
    global _mode, _probe_times
    mode = env_mode() if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is not one of {', '.join(MODES)}")
    if mode == "vector" or not available():
        _mode = "vector"
        return _mode
    if mode == "auto":
        if _probe_times is None:
            _probe_times = probe()
        mode = choose(*_probe_times)
    _mode = mode
    return mode


def current() -> str:
    """"vector" or "scalar" (vector until configure() ran; the first gathers() scope runs it)."""
    return _mode or "vector"


def probe_times() -> tuple[float, float] | None:
    """The auto mode's (vector, scalar) probe in seconds, or None when it did not run."""
    return _probe_times


@contextlib.contextmanager
def _scope(scalar: bool):
    before = _active_scalar
    if scalar != before:
        _apply(scalar)
    try:
        yield
    finally:
        if _active_scalar != before:
            _apply(before)


def gathers():
    """Kernels compiled (evaluated) inside use the configured lowering: scalar loads where configure()
    chose them, else Dr.Jit's default. The first scope configures from the environment (off the LLVM
    backend: vector, no probe)."""
    if _mode is None:
        configure(None if backend.backend() == "llvm" else "vector")
    return _scope(_mode == "scalar")


def vector_gathers():
    """Kernels compiled (evaluated) inside use the gather instructions, whatever the mode."""
    return _scope(False)
