"""One writer per output folder: a lock file created with O_EXCL that names its holder (docs/guarantees.md).

`polgs fit` (and `--resume`), `polgs bench`, `polsynth suite` hold FOLDER/.polgs-lock for their whole run;
`polsynth render` holds FOLDER/.polgs-lock.views-A-B for the views A..B-1 it renders, so shards of one
dataset render side by side while two writers of the same views, or a shard beside a whole render, do not.
The file holds {"pid", "host", "start", "command"}; `start` (the process's start time in clock ticks, from
/proc) tells a live holder from a new process that reuses a dead holder's pid. A lock whose holder is gone
(killed: SIGKILL, a crash, power loss) is stale and taken over with a status line; a live holder's lock is a
LockError naming the folder and the holder (exit status 1). A lock taken on another host cannot be checked:
it is refused, and the message says which file to remove once that run is known to be gone.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Callable, Iterator

from .atomic import cannot_write

LOCK = ".polgs-lock"  # the whole folder; a span's lock is LOCK + ".views-A-B"
_GUARD = LOCK + ".takeover"  # serializes the takeover of stale locks (fcntl.flock)
_YOUNG_S = 10.0  # an unreadable lock file younger than this is being written by its holder


class LockError(RuntimeError):
    """Another live process writes the folder (exit status 1); one line naming the folder and the holder."""


def is_lock_file(name: str) -> bool:
    """Whether a folder entry is one of these lock files (an emptiness check passes over them)."""
    return name == LOCK or name.startswith(LOCK + ".")


def _start_ticks(pid: int) -> int | None:
    """Start time of process `pid` in clock ticks since boot (Linux /proc; None elsewhere or when gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])  # field 22; the name in (...) may hold spaces


def _alive(pid: int, start: int | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    now = _start_ticks(pid)
    return start is None or now is None or now == start


def _record() -> dict:
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "start": _start_ticks(pid),
            "command": " ".join([Path(sys.argv[0]).name if sys.argv else "python", *sys.argv[1:]])[:300]}


def _read(path: Path) -> dict | None:
    """The holder recorded in `path`; None for a file without a readable record; FileNotFoundError if gone."""
    text = path.read_text()
    try:
        d = json.loads(text)
    except json.JSONDecodeError:
        return None
    return d if isinstance(d, dict) and isinstance(d.get("pid"), int) else None


def _span(name: str) -> tuple[int, int] | None:
    """(a, b) of a span lock's name, None for the whole-folder lock."""
    tail = name[len(LOCK):]
    if not tail.startswith(".views-"):
        return None
    a, b = tail[len(".views-"):].split("-")
    return int(a), int(b)


def _conflicts(mine: tuple[int, int] | None, other: tuple[int, int] | None) -> bool:
    return mine is None or other is None or (mine[0] < other[1] and other[0] < mine[1])


def _holder_text(d: dict | None) -> str:
    if d is None:
        return "a process that is still writing its lock file"
    host = d.get("host")
    here = host == socket.gethostname()
    return f"pid {d['pid']}" + ("" if here or not host else f" on host {host}") + \
        (f" ({d['command']})" if d.get("command") else "")


def _stale(path: Path, d: dict | None) -> bool:
    if d is None:
        return time.time() - path.stat().st_mtime > _YOUNG_S
    if d.get("host") not in (None, socket.gethostname()):
        return False  # cannot tell: refused
    return not _alive(d["pid"], d.get("start"))


def _take_over(path: Path, folder: Path, log: Callable[[str], None]) -> bool:
    """Remove `path` if its holder is gone (checked again under the takeover guard, so that of two takers
    only one removes it: the other finds the winner's fresh lock)."""
    try:
        if not _stale(path, _read(path)):
            return False
    except FileNotFoundError:
        return True
    with open(folder / _GUARD, "a") as guard:
        fcntl.flock(guard, fcntl.LOCK_EX)
        try:
            d = _read(path)
            if not _stale(path, d):
                return False
            path.unlink()
        except FileNotFoundError:
            return True
        finally:
            fcntl.flock(guard, fcntl.LOCK_UN)
    who = f"pid {d['pid']}" if d else "an unfinished lock file"
    log(f"took over the stale lock {path} (held by {who}, which is gone)")
    return True


def _refuse(folder: Path, path: Path, d: dict | None, what: str) -> LockError:
    d_host = (d or {}).get("host")
    fix = (f"; if that run is gone, remove {path}" if d_host not in (None, socket.gethostname()) else "")
    return LockError(f"{what} {folder} is in use by {_holder_text(d)}{fix}; wait for it to finish or choose "
                     "another folder")


def acquire(folder: str | os.PathLike, prog: str, span: tuple[int, int] | None = None, what: str = "folder"
            ) -> Path:
    """Create `folder` (parents too) and its lock (`span`: views a..b-1 only); the lock file's path. A
    takeover is a status line `PROG: took over ...` on stderr; LockError when a live process holds the
    folder or an overlapping span."""
    folder = Path(folder)

    def log(s: str) -> None:
        print(f"{prog}: {s}", file=sys.stderr)

    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f"{what} {folder} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise cannot_write(LockError, what, folder, e) from None
    name = LOCK if span is None else f"{LOCK}.views-{span[0]}-{span[1]}"
    path = folder / name
    data = json.dumps(_record())
    for _ in range(8):  # a takeover, then the create again
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            if _take_over(path, folder, log):
                continue
            try:
                raise _refuse(folder, path, _read(path), what) from None
            except FileNotFoundError:  # released meanwhile
                continue
        except OSError as e:  # a read-only folder, ...
            raise cannot_write(LockError, what, folder, e) from None
        try:
            with os.fdopen(fd, "w") as f:
                f.write(data)
        except BaseException:  # a full disk, a signal: no lock file without its holder
            path.unlink(missing_ok=True)
            raise
        break
    else:
        raise LockError(f"could not lock {what} {folder}: its lock file {path} keeps changing")
    # the other locks of the folder: the whole-folder lock excludes every span, spans exclude overlaps
    for other in sorted(folder.iterdir()):
        if other.name == name or not is_lock_file(other.name) or other.name == _GUARD:
            continue
        try:
            if not _conflicts(span, _span(other.name)):
                continue
            d = _read(other)
            if _stale(other, d) and _take_over(other, folder, log):
                continue
        except FileNotFoundError:
            continue
        except ValueError:  # a stray file with the lock's prefix: not ours, ignored
            continue
        release(path)
        raise _refuse(folder, other, d, what)
    return path


def release(path: Path) -> None:
    """Remove the lock file `path` if this process still holds it."""
    with contextlib.suppress(OSError):
        d = _read(path)
        if d is not None and d.get("pid") == os.getpid():
            path.unlink()


@contextlib.contextmanager
def held(folder: str | os.PathLike, prog: str, span: tuple[int, int] | None = None, what: str = "folder"
         ) -> Iterator[Path]:
    """`acquire` for the block; released at its end, also on an exception or Ctrl-C."""
    path = acquire(folder, prog, span, what)
    try:
        yield path
    finally:
        release(path)
