"""Work units for the executor tests (imported by the workers by module name)."""

import os
from pathlib import Path


def flaky(flag: str, value: int) -> int:
    """Fails on the first attempt (leaving `flag`), succeeds on the next."""
    p = Path(flag)
    if not p.exists():
        p.write_text("tried")
        raise RuntimeError("first attempt fails on purpose")
    return value


def crash_once(flag: str, value: int) -> int:
    """Kills its worker process on the first attempt, succeeds on the next."""
    p = Path(flag)
    if not p.exists():
        p.write_text("tried")
        os._exit(3)
    return value


def always_fails(value: int) -> int:
    raise ValueError(f"unit {value} is broken")


def threads_seen() -> tuple:
    import drjit as dr

    return (len(os.sched_getaffinity(0)), dr.thread_count(), os.environ.get("OMP_NUM_THREADS"))
