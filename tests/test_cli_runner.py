"""tests/cli_runner.py against the real thing: the same commands run as `python -m polgs.cli` / `python -m
polsynth.cli` subprocesses and through `run_main` in this process give the same exit status, the same
stdout and the same stderr (the times in a status line aside), and `run_main` leaves the process as it found
it."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import drjit as dr
import pytest

from analytic_scene import make_sphere_dataset
from cli_runner import command, run_main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--iterations", "2", "--n-init", "500", "--hull-grid", "32", "--warmup", "1", "--env-resolution", "8",
        "--mesh", "none", "--checkpoint-every", "1", "--log-every", "1", "--quiet", "--threads", "1"]


def both(prog: str, *args, env=None) -> tuple[subprocess.CompletedProcess, subprocess.CompletedProcess]:
    e = {**os.environ, **(env or {})}
    for k in ("POLGS_DEBUG", "POLSYNTH_DEBUG"):
        e.pop(k, None)
    sub = subprocess.run([sys.executable, "-m", f"{prog}.cli", *map(str, args)], capture_output=True, text=True,
                         cwd=ROOT, env=e)
    here = command(prog, *args, env=env)
    return sub, here


def same(sub, here):
    assert sub.stdout or sub.stderr  # something to compare
    times = re.compile(r"\bin \d+(\.\d+)? s\b")
    assert here.returncode == sub.returncode, (here.returncode, sub.returncode, here.stderr, sub.stderr)
    assert here.stdout == sub.stdout
    assert times.sub("in T s", here.stderr) == times.sub("in T s", sub.stderr)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("runner")
    make_sphere_dataset(root / "A", n_views=4, size=32)
    make_sphere_dataset(root / "B", n_views=4, size=32, seed=1)
    return root


def test_usage_errors_and_version_are_the_same(tmp_path):
    for args in (["--version"], ["fit"], ["nope"], ["fit", tmp_path / "x", "-o", tmp_path / "r", "--iterations", "x"],
                 ["fit", tmp_path / "x", "-o", tmp_path / "r", "--lr-means", "1e30"]):
        same(*both("polgs", *args))
    same(*both("polsynth", "render", tmp_path / "missing.xml", "-o", tmp_path / "ds", "--views", "0"))


def test_a_fit_an_eval_and_a_refusal_are_the_same(data, tmp_path):
    from polgs.cli import main

    sub = subprocess.run([sys.executable, "-m", "polgs.cli", "fit", data / "A", "-o", tmp_path / "a", *TINY],
                         capture_output=True, text=True, cwd=ROOT)
    here = run_main(main, ["fit", data / "A", "-o", tmp_path / "b", *TINY], "polgs", cwd=ROOT)
    assert sub.returncode == 0 and "polgs fit: done" in sub.stderr, sub.stderr
    here.stderr = here.stderr.replace(str(tmp_path / "b"), str(tmp_path / "a"))  # the run folder is named
    same(sub, here)
    same(*both("polgs", "eval", tmp_path / "a", "--gt", data / "B", "--points", "1000"))
    same(*both("polgs", "eval", tmp_path / "a", "--gt", data / "A", "--points", "1000", env={"POLGS_MEMORY_GIB": "x"}))


def test_run_main_leaves_the_process_as_it_found_it(data, tmp_path):
    from polgs.cli import main

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    env, cwd, threads = dict(os.environ), os.getcwd(), dr.thread_count()
    r = run_main(main, ["fit", data / "A", "-o", tmp_path / "r", *TINY], "polgs", cwd=ROOT, env={"POLGS_X": "1"})
    assert r.returncode == 0, r.stderr
    assert "polgs fit: done" in r.stderr and r.stdout == ""
    assert {s: signal.getsignal(s) for s in handlers} == handlers
    assert dict(os.environ) == env and os.getcwd() == cwd and dr.thread_count() == threads

    def boom(argv):
        raise RuntimeError("escaped")

    r = run_main(boom, [], "x")
    assert r.returncode == 1 and "Traceback" in r.stderr and "RuntimeError: escaped" in r.stderr
