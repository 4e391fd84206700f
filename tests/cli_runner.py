"""A command's `main` run inside the test process, as a subprocess would run it: what it prints on stdout
and stderr, its exit status, and nothing of the process it leaves changed (signal handlers, environment,
working directory, Dr.Jit's thread count).

Why: a subprocess costs ~1.2 s of start-up and imports per call (Python, numpy, scipy, Dr.Jit; then the
kernels traced again), the call itself ~0.02-0.06 s for an error or a small eval. The I/O and hostile-data
suites make hundreds of calls. tests/test_cli_runner.py runs the same commands both ways and compares
them; a case that needs a process of its own (an environment read at import, a signal, a fake module on
PYTHONPATH) still runs in one (test_cli_io.polgs's `process=True`).
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import traceback
from pathlib import Path
from typing import Callable, Sequence

ROOT = Path(__file__).resolve().parents[1]


def run_main(main: Callable[[list[str]], int], args: Sequence, prog: str, cwd=None, env: dict | None = None
             ) -> subprocess.CompletedProcess:
    """main(args) with stdout and stderr captured -> CompletedProcess(returncode, stdout, stderr), like
    `python -m prog args` with the variables `env` set (POLGS_DEBUG and POLSYNTH_DEBUG unset): SystemExit's
    code is the status, an exception that escapes main is a traceback on stderr and status 1 (what the
    interpreter does), and the signal handlers, os.environ, the working directory and Dr.Jit's thread count
    are those of before the call."""
    import drjit as dr

    argv = [str(a) for a in args]
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    environ, here, threads = dict(os.environ), os.getcwd(), dr.thread_count()
    out, err = io.StringIO(), io.StringIO()
    try:
        for k in ("POLGS_DEBUG", "POLSYNTH_DEBUG"):
            os.environ.pop(k, None)
        os.environ.update({k: str(v) for k, v in (env or {}).items()})
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as e:
                rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                if e.code is not None and not isinstance(e.code, int):
                    print(e.code, file=sys.stderr)
            except BaseException:  # noqa: BLE001 - what the interpreter would print
                traceback.print_exc()
                rc = 1
    finally:
        os.chdir(here)
        os.environ.clear()
        os.environ.update(environ)
        for s, h in saved.items():
            signal.signal(s, h)
        if dr.thread_count() != threads:
            dr.set_thread_count(threads)
    return subprocess.CompletedProcess([prog, *argv], 0 if rc is None else rc, out.getvalue(), err.getvalue())


def command(prog: str, *args, env: dict | None = None) -> subprocess.CompletedProcess:
    """`PROG ARGS` (polgs or polsynth: PROG.cli's main) run in this process from the repository root (run_main)."""
    import importlib

    return run_main(importlib.import_module(f"{prog}.cli").main, args, prog, cwd=ROOT, env=env)


def polgs(*args, env: dict | None = None) -> subprocess.CompletedProcess:
    """`polgs ARGS` run in this process (command)."""
    return command("polgs", *args, env=env)
