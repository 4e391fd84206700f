"""Output folders a command writes (a run folder, a converted dataset) and the error a run folder gives.

- `RunError`: a run folder (or another output folder) cannot be used: not empty, not a fit's, not finished,
  its renders changed; polgs.checkpoint's `CheckpointError` is one. One line; exit status 1
  (polgs/commandline.py).
- `prepare_output`: a command that writes a folder refuses a non-empty one unless told `--force`,
  which empties it first (never a folder that holds the input or the working directory).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from .atomic import writable_folder
from .folderlock import is_lock_file


class RunError(ValueError):
    """A run folder or an output folder cannot be used as asked; the message says what and where."""


def _is_within(a: Path, b: Path) -> bool:
    """a == b or a lies inside b (both resolved)."""
    try:
        a.relative_to(b)
        return True
    except ValueError:
        return False


def prepare_output(out: str | os.PathLike, force: bool, inputs: tuple = (), what: str = "output folder",
                   hint: str = "") -> Path:
    """Make `out` an empty, writable folder: a non-empty one is refused unless `force`, which empties it
    (refused when it is or holds an input, the working directory or the home folder). Lock files
    (polgs/folderlock.py) do not count and stay: the caller holds the folder's lock first."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunError(f"{what} {out} exists and is not a folder")
    if out.is_dir() and any(not is_lock_file(p.name) for p in out.iterdir()):
        if not force:
            raise RunError(f"{what} {out} is not empty; choose a new folder, {hint}or pass --force to empty "
                           "it first")
        r = out.resolve()
        guards = [Path(i).resolve() for i in inputs] + [Path.cwd().resolve(), Path.home().resolve()]
        for g in guards:
            if _is_within(g, r):
                raise RunError(f"--force would empty {out}, which holds {g}; choose another {what}")
        for p in out.iterdir():
            if is_lock_file(p.name):  # this command's own lock (polgs/folderlock.py)
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    return writable_folder(out, RunError, what)
