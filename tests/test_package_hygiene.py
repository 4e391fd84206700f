"""The packages do not import test tools: importing every module of polgs and polsynth loads no torch
(a test extra) and no open3d (an optional extra, not needed to render the built-in scenes)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_no_test_tools_imported():
    code = (
        "import importlib, pkgutil, sys\n"
        "import polgs, polsynth\n"
        "names = []\n"
        "for pkg in (polgs, polsynth):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name); names.append(m.name)\n"
        "assert 'polgs.raster' in names and 'polsynth.scene' in names, names\n"
        "bad = [m for m in ('torch', 'open3d') if m in sys.modules]\n"
        "print('loaded', len(names), 'modules; test tools imported:', bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_polsynth_and_the_readers_load_without_drjit():
    """`polsynth --help`, the suite and the dataset readers do not start Dr.Jit: the modules on their import
    path (polgs.camera, polgs._xp, polgs.activation, polgs.executor) import it inside functions."""
    code = ("import sys\n"
            "import polgs, polgs.interop, polgs.interop.outputs, polgs.executor, polsynth.cli, polsynth.suite\n"
            "sys.exit(1 if 'drjit' in sys.modules else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, "importing them loaded drjit" + r.stderr
