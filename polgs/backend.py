"""Dr.Jit backend selection: one source, LLVM on the CPU, CUDA on a GPU.

Every module that builds Dr.Jit arrays asks this module for its types instead of importing
`drjit.llvm.ad` or `drjit.cuda.ad` directly, so no backend is hard-coded anywhere.
"""

from __future__ import annotations

import ctypes.util
import glob
import importlib
import os
from types import ModuleType
from typing import Literal

import drjit as dr

from .errors import BackendError

Backend = Literal["llvm", "cuda"]

_current: Backend | None = None


# how the LLVM backend lowers gathers (polgs/llvm_target.py applies it; set_backend checks the variable, so
# a bad value fails when the backend is chosen, not mid-training: docs/raster.md "Gathers on the CPU")
GATHERS_ENV = "POLGS_LLVM_GATHERS"
GATHERS_MODES = ("auto", "vector", "scalar")


def gathers_env_mode() -> str:
    """The environment's POLGS_LLVM_GATHERS (default auto); ValueError naming the variable when unknown."""
    mode = os.environ.get(GATHERS_ENV, "auto").strip().lower() or "auto"
    if mode not in GATHERS_MODES:
        raise ValueError(f"{GATHERS_ENV}={mode!r} is not one of {', '.join(GATHERS_MODES)}")
    return mode


def _llvm_candidates() -> list[str]:
    found = []
    for pattern in ("/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
                    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*"):
        found.extend(glob.glob(pattern))
    return found


def _llvm_major(path: str) -> int:
    name = os.path.basename(path)
    digits = "".join(ch if ch.isdigit() else " " for ch in name.split(".so")[0].replace("libLLVM", ""))
    parts = digits.split()
    if not parts:  # libLLVM.so.19.1 style
        tail = name.split(".so.")[-1] if ".so." in name else ""
        parts = tail.split(".")[:1]
    try:
        return int(parts[0])
    except (ValueError, IndexError):
        return 0


def find_libllvm(min_major: int = 16) -> str | None:
    """Path of a libLLVM new enough for Dr.Jit (>= 16), or None.

    Dr.Jit 1.5 crashes with LLVM 14/15 ("Cannot select ... fmaximum"); DRJIT_LIBLLVM_PATH wins.
    """
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env and os.path.exists(env):
        return env
    best = sorted(((_llvm_major(p), p) for p in _llvm_candidates()), reverse=True)
    for major, path in best:
        if major >= min_major:
            return path
    return None


def _init_llvm() -> None:
    path = find_libllvm()
    if path is None:
        raise BackendError(
            "Dr.Jit's LLVM backend needs libLLVM >= 16 and none was found "
            "(Debian: `apt-get install -y libllvm19`, or run scripts/setup.sh)."
        )
    os.environ.setdefault("DRJIT_LIBLLVM_PATH", path)


def set_backend(name: Backend | Literal["auto"] = "auto") -> Backend:
    """Choose the backend for everything polgs builds from now on; returns the one chosen."""
    global _current
    if name == "auto":
        name = "cuda" if _cuda_available() else "llvm"
    if name == "llvm":
        _init_llvm()
        if not dr.has_backend(dr.JitBackend.LLVM):
            raise BackendError("Dr.Jit reports no LLVM backend; check libLLVM >= 16 (DRJIT_LIBLLVM_PATH).")
        try:  # a bad POLGS_LLVM_GATHERS fails here, not mid-training (docs/raster.md "Gathers on the CPU")
            gathers_env_mode()
        except ValueError as e:
            raise BackendError(str(e)) from None
    elif name == "cuda":
        if not dr.has_backend(dr.JitBackend.CUDA):
            raise BackendError("Dr.Jit reports no CUDA backend (no GPU or driver on this machine).")
    else:
        raise ValueError(f"unknown backend {name!r}; expected 'llvm', 'cuda' or 'auto'")
    _current = name
    return name


def _cuda_available() -> bool:
    if ctypes.util.find_library("cuda") is None and not os.path.exists("/usr/lib/x86_64-linux-gnu/libcuda.so.1"):
        return False
    try:
        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:
        return False


def backend() -> Backend:
    """The current backend, choosing 'auto' on first use."""
    if _current is None:
        set_backend(os.environ.get("POLGS_BACKEND", "auto"))  # type: ignore[arg-type]
    assert _current is not None
    return _current


def ad() -> ModuleType:
    """The differentiable Dr.Jit array module of the current backend (drjit.llvm.ad or drjit.cuda.ad)."""
    return importlib.import_module(f"drjit.{backend()}.ad")


def jit_backend():
    """The dr.JitBackend enum member of the current backend."""
    return dr.JitBackend.CUDA if backend() == "cuda" else dr.JitBackend.LLVM


def host(x):
    """A float32 numpy copy of a Dr.Jit array (np.asarray may return a view of Dr.Jit's memory)."""
    import numpy as np

    return np.array(x, dtype=np.float32, copy=True)


def device(a, cls=None):
    """A Dr.Jit array (default: Float of the current backend) holding a copy of host data.

    Constructing from numpy wraps the numpy buffer: later writes to it would show through, and its
    alignment can differ from Dr.Jit's own (an extra kernel variant). The copy avoids both.
    """
    import numpy as np

    cls = cls or ad().Float
    return cls(np.array(a, dtype=np.float32, copy=True).reshape(-1))
