"""bench/gathers.py times the real step in both gather modes alternately (and leaves nothing but the
mode it set), and its command line rejects bad input with one line."""

import subprocess
import sys

import numpy as np
import pytest

from bench_scripts import ROOT, assert_names_the_machine, load, sphere_dataset
from polgs import backend as B
from polgs import llvm_target as LT


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return sphere_dataset(tmp_path_factory, "sphere-gathers")


@pytest.mark.skipif(not (B.set_backend("llvm") == "llvm" and LT.available()),
                    reason="this Dr.Jit / CPU has no switchable LLVM gather lowering (not x86)")
def test_alternate_times_both_modes(sphere, tmp_path):
    before = LT.current()
    try:
        tr = load("step").make_trainer(sphere, 300, tmp_path / "run", hull_grid=32, env_resolution=8, warmup=1)
        n0 = tr.model.n
        r = load("gathers").alternate(tr, it0=2, steps=2, warmup=1)
        assert set(r) == {"vector", "scalar"}
        assert all(len(v) == 2 and np.isfinite(v).all() and (v > 0).all() for v in r.values())
        assert tr.model.n == n0  # density control off: the same surfels in every timed step
    finally:
        LT.configure(before)


def test_cli_bad_input_one_line(sphere, tmp_path):
    script = str(ROOT / "bench" / "gathers.py")
    for args, msg in (([str(tmp_path / "nope")], "no dataset directory"),
                      ([str(sphere), "--checkpoint", str(tmp_path / "none.npz")], "no checkpoint file"),
                      ([str(sphere), "--steps", "0"], "must be positive")):
        r = subprocess.run([sys.executable, script, *args], capture_output=True, text=True)
        assert r.returncode != 0 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)


def test_cli_probe_only(sphere):
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "gathers.py"), str(sphere), "--probe-only",
                        "--threads", "1"], capture_output=True, text=True)
    if not LT.available():
        assert r.returncode != 0 and "no switchable" in r.stderr
        return
    assert r.returncode == 0, r.stderr
    assert "auto picks" in r.stdout and "Trainer.step" not in r.stdout
    assert_names_the_machine(r.stdout, threads=1)
