"""bench/raster.py runs its variants (tile layouts x gather lowerings) round robin and reports each."""

import os
import subprocess
import sys

from bench_scripts import assert_names_the_machine

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _run(*args):
    return subprocess.run([sys.executable, os.path.join(ROOT, "bench", "raster.py"), *args], capture_output=True,
                          text=True, timeout=600)


def test_layout_variants_are_timed_side_by_side():
    r = _run("--sizes", "300:32", "--steps", "1", "--torch-steps", "0", "--threads", "1",
             "--layout", "8/1/16/16,default")
    assert r.returncode == 0, r.stderr
    rows = [ln.split() for ln in r.stdout.splitlines() if ln.split()[:2] == ["300", "32"]]
    assert [row[2] for row in rows] == ["8/1/16/16", "default"], r.stdout
    # the same surfels binned into 8x8 tiles and into the backend's tiles: at most as many entries with 8x8
    e8, ed = int(rows[0][3]), int(rows[1][3])
    assert 0 < e8 <= ed
    assert "ratios to 8/1/16/16" in r.stdout
    assert_names_the_machine(r.stdout, threads=1)


def test_bad_layout_is_one_clear_line():
    r = _run("--sizes", "300:32", "--layout", "4/4/3/16")
    assert r.returncode != 0 and "--layout" in r.stderr and "Traceback" not in r.stderr


def test_gather_variants_are_timed_side_by_side():
    """--gathers vector,scalar: both lowerings round robin on the same surfels (the same entries)."""
    r = _run("--sizes", "300:32", "--steps", "1", "--torch-steps", "0", "--threads", "1", "--gathers", "vector,scalar")
    assert r.returncode == 0, r.stderr
    rows = [ln.split() for ln in r.stdout.splitlines() if ln.split()[:2] == ["300", "32"]]
    assert [row[2] for row in rows] == ["vector", "scalar"], r.stdout
    assert rows[0][3] == rows[1][3] != "0"
    assert "ratios to vector" in r.stdout


def test_bad_gathers_is_one_clear_line():
    r = _run("--sizes", "300:32", "--gathers", "vector,fast")
    assert r.returncode != 0 and "--gathers" in r.stderr and "Traceback" not in r.stderr
