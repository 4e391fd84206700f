"""Shared by the round-trip tests (tests/test_roundtrip.py, tests/test_roundtrip_mono.py): the short fit + eval
schedule they all use, run as real `polgs fit` / `polgs eval` processes, several at once.

The fits of one module are independent, so they run concurrently: one-thread fits (`--threads 1`, the
bit-reproducible setting) each keep one core busy, so on 2 cores two of them finish in the time of one."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def cli(*args) -> subprocess.CompletedProcess:
    """`python -m <args>` in a subprocess; a non-zero exit fails the test with the tail of its stderr."""
    r = subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, f"{' '.join(map(str, args[:2]))}: {r.stderr[-3000:]}"
    return r


def fit_eval(src: Path, gt: Path, run: Path, iterations: int, *extra) -> dict:
    """The round trips' short schedule (64², n_init 4000, densify from 50 every 50), then `polgs eval` of the
    run against gt: its metrics.json."""
    cli("polgs.cli", "fit", src, "-o", run, "--iterations", iterations, "--n-init", 4000, "--hull-grid", 64,
        "--warmup", min(150, iterations), "--env-resolution", 16, "--mesh-resolution", 128,
        "--densify.start", 50, "--densify.interval", 50, "--quiet", *extra)
    cli("polgs.cli", "eval", run, "--gt", gt, "--points", 20000)
    return json.loads((run / "metrics.json").read_text())


def fit_eval_all(jobs: dict[str, tuple]) -> dict[str, dict]:
    """fit_eval(*args) for every name -> args of jobs, all at once (each in its own processes): name -> metrics.
    Every job runs to its end; the first failure, if any, is raised after all have finished."""
    with ThreadPoolExecutor(max_workers=len(jobs)) as pool:
        futures = {name: pool.submit(fit_eval, *args) for name, args in jobs.items()}
        return {name: f.result() for name, f in futures.items()}
