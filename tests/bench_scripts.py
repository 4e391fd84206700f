"""Test helpers for the scripts under bench/: import one as a module, and the small sphere dataset they run on."""

import importlib.util
from pathlib import Path

from analytic_scene import make_sphere_dataset

ROOT = Path(__file__).resolve().parents[1]


def load(name: str):
    """bench/<name>.py as a module (its main() is not run)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def sphere_dataset(tmp_path_factory, tag: str) -> Path:
    """A 3-view 32x32 analytic sphere dataset in a fresh temporary folder."""
    root = tmp_path_factory.mktemp(tag)
    make_sphere_dataset(root / "ds", n_views=3, size=32)
    return root / "ds"
