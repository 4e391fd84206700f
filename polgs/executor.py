"""Independent work units on a local process pool or a Ray cluster (docs/suites.md, "Executors").

One home for what `polsynth suite` and `polgs bench` share: a unit is a module-level function and
its arguments; `run_units` runs them on `local` (a process pool, one CPU share per worker) or `ray`
(tasks on an existing cluster, or a local one), retries a failed unit a bounded number of times,
shows one overall progress bar with ETA plus one line per finished or failed unit, and returns an
`Outcome` per unit (the failure report). Results travel back to the driver as return values (through
Ray's object store on a cluster); `on_result` consumes them on the driver, one at a time.
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .commandline import one_line

EXECUTORS = ("local", "ray")


class ExecutorError(RuntimeError):
    """The executor cannot start (Ray missing, cluster unreachable, bad sizes); one line."""


@dataclass
class Unit:
    key: str  # unique; names the unit in progress lines and the failure report
    fn: Callable  # a module-level function (pickled by reference)
    args: tuple = ()  # Ray ObjectRefs among them are resolved on the worker


@dataclass
class Outcome:
    key: str
    ok: bool
    attempts: int
    errors: list[str] = field(default_factory=list)  # one line per failed attempt
    seconds: float = 0.0  # wall time of the successful attempt


def _error_line(e: BaseException) -> str:
    """A unit's error as one line of the failure report (its type named, at most 300 characters)."""
    return one_line(e, limit=300, typed=True)


def available_cpus() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return list(range(os.cpu_count() or 1))


def pin_threads(threads: int, cpus: list[int] | None = None) -> None:
    """Limit this process to `cpus` (Linux affinity) and its thread pools to `threads` threads.

    Dr.Jit's pool is set to max(2, threads): with Dr.Jit 1.5 / Mitsuba 3.9.1 a pool of 1 hangs in
    Mitsuba's scene loading (measured; docs/suites.md), and with the affinity set a second thread
    only shares the worker's core.
    """
    threads = max(1, int(threads))
    if cpus and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cpus)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    try:
        import drjit as dr
    except ImportError:
        return
    n = max(2, threads)
    if dr.thread_count() != n:
        dr.set_thread_count(n)


def _call(fn: Callable, threads: int, cpus: list[int] | None, *args):
    """What a worker runs: pin, then the unit (its arguments at the top level, where Ray resolves ObjectRefs)."""
    pin_threads(threads, cpus)
    return fn(*args)


def ray_init(address: str | None = None, num_cpus: int | None = None):
    """The `ray` module with a connection: the one already made in this process, the cluster at
    `address` ('auto' for the local node's), or a new local cluster of `num_cpus` CPUs."""
    try:
        import ray
    except ImportError:
        raise ExecutorError("--executor ray needs Ray: pip install 'polgs[cluster]'") from None
    if ray.is_initialized():
        return ray
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            # workers import this checkout's packages, not another installed copy
            src = str(Path(__file__).resolve().parents[1])
            path = os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH")) if p)
            start_local_ray(ray, num_cpus=num_cpus or len(available_cpus()),
                            runtime_env={"env_vars": {"PYTHONPATH": path}}, **kw)
    except Exception as e:  # ConnectionError, RuntimeError, ...
        where = f"the Ray cluster at {address}" if address else "a local Ray cluster"
        raise ExecutorError(f"cannot start or reach {where}: {_error_line(e)}") from None
    return ray


def start_local_ray(ray, tries: int = 3, **kw) -> None:
    """ray.init(**kw) for a new local cluster, tried up to `tries` times: on a loaded machine Ray's raylet
    gives up when its dashboard agent takes over 15 s to start (a fixed timeout, ray-project/ray#65983),
    and init fails with "The current node timed out during startup"."""
    for k in range(tries):
        try:
            ray.init(**kw)
            return
        except Exception:
            ray.shutdown()
            if k == tries - 1:
                raise


class _Progress:
    """One overall bar (units done / total, ETA) and a line per finished or failed unit."""

    def __init__(self, total: int, desc: str, enabled: bool = True):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="unit", file=sys.stderr, dynamic_ncols=True,
                        disable=not enabled or total == 0)
        self.desc = desc
        self.enabled = enabled

    def line(self, text: str) -> None:
        if self.enabled:
            self.bar.write(f"{self.desc}: {text}", file=sys.stderr)

    def step(self) -> None:
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run_units(units: list[Unit], executor: str = "local", *, workers: int | None = None, threads: int | None = None,
              retries: int = 2, address: str | None = None, on_result: Callable[[Unit, Any], None] | None = None,
              fresh_process: bool = False, desc: str = "units", progress: bool = True) -> list[Outcome]:
    """Run every unit; each failed attempt is retried up to `retries` times (then reported, not raised).

    local: `workers` processes (default: one per available CPU), each pinned to `threads` CPUs of its
    own (default: an equal share). ray: one task per unit asking for `threads` CPUs (default 1); Ray
    places them on the cluster. `fresh_process` runs each unit in a new worker process, so a unit's
    peak memory is its own. `on_result(unit, value)` runs on the driver; if it raises, the attempt
    counts as failed.
    """
    if executor not in EXECUTORS:
        raise ExecutorError(f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    if retries < 0:
        raise ExecutorError("--retries must be at least 0")
    keys = [u.key for u in units]
    if len(set(keys)) != len(keys):
        raise ExecutorError("unit keys must be unique")
    prog = _Progress(len(units), desc, progress)
    try:
        if executor == "local":
            return _run_local(units, workers, threads, retries, on_result, fresh_process, prog)
        return _run_ray(units, threads, retries, address, on_result, fresh_process, prog)
    finally:
        prog.close()


def _finish(unit: Unit, out: Outcome, value: Any, t0: float, on_result, prog: _Progress) -> bool:
    """Hand a successful value to on_result; True if the unit is done."""
    try:
        if on_result is not None:
            on_result(unit, value)
    except Exception as e:
        out.errors.append(f"on the driver: {_error_line(e)}")
        return False
    out.ok, out.seconds = True, time.perf_counter() - t0
    prog.line(f"done {unit.key} ({out.seconds:.1f} s" + (f", attempt {out.attempts})" if out.attempts > 1 else ")"))
    return True


def _failed(unit: Unit, out: Outcome, retries: int, prog: _Progress) -> bool:
    """Report a failed attempt; True if the unit should be tried again."""
    again = out.attempts <= retries
    prog.line(f"FAILED {unit.key} (attempt {out.attempts} of {retries + 1}): {out.errors[-1]}"
              + ("; retrying" if again else "; giving up"))
    return again


def _run_local(units, workers, threads, retries, on_result, fresh_process, prog) -> list[Outcome]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    cpus = available_cpus()
    workers = max(1, min(workers or len(cpus), max(len(units), 1)))
    threads = threads or max(1, len(cpus) // workers)
    # worker slot k owns CPUs [k*threads, (k+1)*threads) of the available ones (wrapping if oversubscribed)
    slots = {k: [cpus[(k * threads + j) % len(cpus)] for j in range(threads)] for k in range(workers)}
    prog.line(f"local executor: {workers} worker(s) x {threads} thread(s)")
    ctx = mp.get_context("spawn")  # never fork a process that holds Dr.Jit/LLVM threads

    def new_pool():
        return ProcessPoolExecutor(workers, mp_context=ctx, max_tasks_per_child=1 if fresh_process else None)

    outcomes = {u.key: Outcome(u.key, False, 0) for u in units}
    pending, running, free = deque(units), {}, sorted(slots)
    pool = new_pool()
    try:
        while pending or running:
            while pending and free:
                u, k = pending.popleft(), free.pop(0)
                outcomes[u.key].attempts += 1
                running[pool.submit(_call, u.fn, threads, slots[k], *u.args)] = (u, k, time.perf_counter())
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            broken = False
            for f in done:
                u, k, t0 = running.pop(f)
                free.append(k)
                out = outcomes[u.key]
                try:
                    value = f.result()
                except BrokenProcessPool:
                    broken = True
                    out.errors.append("a worker process died (killed or out of memory)")
                except Exception as e:
                    out.errors.append(_error_line(e))
                else:
                    if _finish(u, out, value, t0, on_result, prog):
                        prog.step()
                        continue
                if _failed(u, out, retries, prog):
                    pending.append(u)
                else:
                    prog.step()
            if broken:  # every unit still running in the dead pool failed with it
                for f, (u, k, _t) in list(running.items()):
                    free.append(k)
                    outcomes[u.key].errors.append("a worker process died (killed or out of memory)")
                    (pending.append(u) if _failed(u, outcomes[u.key], retries, prog) else prog.step())
                running.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = new_pool()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return [outcomes[u.key] for u in units]


def _ray_error(e: BaseException) -> str:
    cause = getattr(e, "cause", None)  # RayTaskError carries the unit's own exception
    return _error_line(cause) if isinstance(cause, BaseException) else _error_line(e)


def _run_ray(units, threads, retries, address, on_result, fresh_process, prog) -> list[Outcome]:
    ray = ray_init(address)
    threads = threads or 1
    opts = {"num_cpus": threads, "max_retries": 0, "retry_exceptions": False}
    if fresh_process:
        opts["max_calls"] = 1
    remote = ray.remote(**opts)(_call)
    prog.line(f"ray executor: {ray.cluster_resources().get('CPU', 0):.0f} CPUs in the cluster, {threads} per task")
    outcomes = {u.key: Outcome(u.key, False, 0) for u in units}
    running = {}

    def submit(u):
        outcomes[u.key].attempts += 1
        running[remote.remote(u.fn, threads, None, *u.args)] = (u, time.perf_counter())

    for u in units:
        submit(u)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        ref = ready[0]
        u, t0 = running.pop(ref)
        out = outcomes[u.key]
        try:
            value = ray.get(ref)
        except Exception as e:  # RayTaskError, WorkerCrashedError, NodeDiedError, ...
            out.errors.append(_ray_error(e))
        else:
            del ref  # let the object store free the result once on_result is through
            if _finish(u, out, value, t0, on_result, prog):
                prog.step()
                continue
        if _failed(u, out, retries, prog):
            submit(u)
        else:
            prog.step()
    return [outcomes[u.key] for u in units]


# --- moving folders through the object store ------------------------------------------------------

def list_files(root: str | os.PathLike) -> list[str]:
    """Every file under `root`, as sorted relative POSIX names."""
    root = Path(root)
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def pack_files(root: str | os.PathLike, names: list[str]) -> dict[str, bytes]:
    """{relative name: bytes} of files under `root` (for results returned without a shared file system)."""
    root = Path(root)
    return {n: (root / n).read_bytes() for n in names}


def unpack_files(root: str | os.PathLike, files: dict[str, bytes], last: Callable[[str], bool] = lambda n: False
                 ) -> None:
    """Write `files` under `root` atomically; names for which `last(name)` is true are written after the rest
    (completion markers, so a crash never leaves a marker without its files)."""
    from .atomic import write_atomic

    root = Path(root)
    for n in sorted(files, key=lambda n: (bool(last(n)), n)):
        if Path(n).is_absolute() or ".." in Path(n).parts:
            raise ValueError(f"refusing to write {n!r} outside {root}")
        data = files[n]
        write_atomic(root / n, lambda tmp, data=data: tmp.write_bytes(data))
