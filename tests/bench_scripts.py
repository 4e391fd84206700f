"""Test helpers for the scripts under bench/: import one as a module, and the small sphere dataset they run on."""

import importlib.util
import os
import sys
from pathlib import Path

from analytic_scene import make_sphere_dataset

ROOT = Path(__file__).resolve().parents[1]


def load(name: str):
    """bench/<name>.py as a module (its main() is not run)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # registered first, as an import would: dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def sphere_dataset(tmp_path_factory, tag: str) -> Path:
    """A 3-view 32x32 analytic sphere dataset in a fresh temporary folder."""
    root = tmp_path_factory.mktemp(tag)
    make_sphere_dataset(root / "ds", n_views=3, size=32)
    return root / "ds"


def assert_names_the_machine(stdout: str, threads: int) -> None:
    """A bench's header names where its figures were measured (polgs.summary.machine_text of
    polgs.api.machine(): backend, threads, cores, the CPU Dr.Jit compiles for, the tile layout)."""
    from polgs import llvm_target as LT
    from polgs.raster import tile_layout

    head = next(ln for ln in stdout.splitlines() if ln.startswith("machine: "))
    assert head.startswith(f"machine: llvm, {threads} threads of {os.cpu_count()} cores"), head
    assert f"tile layout {tile_layout()}" in head and "drjit=" in head and "load_avg=" in head, head
    if LT.target_cpu():
        assert f"{LT.target_cpu()} ({LT.vector_width()} lanes, " in head, head
