"""What both commands, `polgs` and `polsynth`, do alike: exit status, errors, `--version`, help.

- Exit status: 0 done; 2 the command line is wrong (an unknown option, a bad or contradicting option value:
  fix the command); 1 the work failed (a missing or bad input file, a used output folder, a failed fit or
  render, a full disk, a bug); 130 interrupted (Ctrl-C / SIGTERM).
- Every failure is ONE line `PROG: error: ...` on stderr, never a traceback (POLGS_DEBUG=1 /
  POLSYNTH_DEBUG=1 show it). Status and progress go to stderr too; stdout holds only results
  (`polgs eval`'s metrics line). A Python warning raised while a command runs is one status line
  `PROG: warning: ...` (`warnings_as_status`; no file name or source line).
- `PROG --version` prints `PROG VERSION`; every `--help` shows each option's default.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import io
import os
import re
import sys
import warnings
from typing import Callable

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(ValueError):
    """The command line is wrong: a bad option value or a contradiction (exit status 2); one line."""


def one_line(e, limit: int | None = None, typed: bool = False) -> str:
    """An error (or any message) as one line: white space folded to single spaces; with `typed` its type name
    in front (`KeyError: 'x'`), and the type name alone for an empty message; cut to `limit` characters
    (ending in '...'). The one formatting of error text for every message of both commands."""
    s = " ".join(str(e).split())
    if typed or not s:
        s = f"{type(e).__name__}: {s}" if s else type(e).__name__
    return s if limit is None or len(s) <= limit else s[: limit - 3] + "..."


def os_error_text(e: OSError) -> str:
    where = f"{e.filename}: " if e.filename else ""
    msg = f"{where}{e.strerror or e}"
    if e.errno == errno.ENOSPC:
        msg += (" (every output is written to a temporary sibling and renamed, so a file needs its own size "
                "free again while it is replaced: a checkpoint needs twice its size)")
    return msg


# ------------------------------------------------------------------------------------ signals
# SIGTERM is Ctrl-C: both commands call handle_signals() first thing in main(), so from then on either
# signal raises KeyboardInterrupt (where a loop has its own handler, polgs.fit's training, that one
# applies: it stops after the step with a checkpoint). A KeyboardInterrupt raised inside a Python callback
# of Dr.Jit or Mitsuba comes back as their RuntimeError; `run` tells it by the signal recorded here.
_signalled: list[int] = []


def _on_signal(signum, frame):  # noqa: ARG001
    _signalled.append(signum)
    raise KeyboardInterrupt


def handle_signals() -> None:
    """SIGINT and SIGTERM raise KeyboardInterrupt (recorded for `run`) from now on in this process."""
    import signal

    _signalled.clear()  # a command run in-process again (polsynth suite's units) starts afresh
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _on_signal)


@contextlib.contextmanager
def warnings_as_status(prog: str):
    """Inside: every Python warning shown is the status line `PROG: warning: MESSAGE` on stderr (the filters,
    e.g. `-W error`, still apply); the previous way of showing warnings comes back on exit."""

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {one_line(message)}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def run(prog: str, func: Callable, args, *, debug_env: str, failures: tuple = (),
        interrupted: tuple = (), interrupt_note: str = "interrupted") -> int:
    """func(args) with the exit-status rule above: UsageError -> 2; `failures` (expected runtime errors,
    ValueError, FileNotFoundError, OSError) and anything unforeseen -> 1; KeyboardInterrupt, `interrupted`
    and any error after a SIGINT/SIGTERM (handle_signals) -> 130 (their message, or `interrupt_note`)."""
    debug = bool(os.environ.get(debug_env))
    try:
        try:
            with warnings_as_status(prog):
                return func(args)
        except Exception as e:
            if _signalled and not debug and not isinstance(e, interrupted):
                raise KeyboardInterrupt from None  # the interrupt, wrapped by Dr.Jit/Mitsuba (or what it broke)
            raise
    except UsageError as e:
        if debug:
            raise
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except interrupted as e:
        print(f"{prog}: {one_line(e)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print(f"{prog}: {interrupt_note}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError as e:  # past the estimates (polgs/limits.py): still one line
        if debug:
            raise
        print(f"{prog}: error: out of memory{f' ({one_line(e)})' if str(e) else ''}; use smaller sizes "
              "(docs/guarantees.md, 'The limits it enforces')", file=sys.stderr)
        return EXIT_FAILURE
    except (*failures, FileNotFoundError, ValueError) as e:
        if debug:
            raise
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return EXIT_FAILURE
    except OSError as e:  # unwritable or full disk, read-only folder, ...
        if debug:
            raise
        print(f"{prog}: error: {one_line(os_error_text(e))}", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as e:  # a bug or an unforeseen environment problem: still one line by default
        if debug:
            raise
        print(f"{prog}: internal error: {type(e).__name__}: {one_line(e)} ({debug_env}=1 shows the traceback)",
              file=sys.stderr)
        return EXIT_FAILURE


# ------------------------------------------------------------------------------------ argparse (polsynth)
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse help with every option's default, as tyro's help shows it."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == argparse.SUPPRESS \
                or "%(default)" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """argparse with the rule above: a usage error is one line on stderr and exit status 2."""

    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", HelpFormatter)
        super().__init__(*a, **kw)

    def error(self, message: str) -> None:
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


# ------------------------------------------------------------------------------------ tyro (polgs)
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_RULE = set("─-+╭╮╰╯ ")


def _tyro_message(text: str) -> str:
    """tyro's error box as one line: its first section (the title where that is empty) and a 'perhaps you
    meant' hint. tyro draws the box in UTF-8 (title in the top border) or, for other encodings, in ASCII
    (title, then a rule)."""
    text = _ANSI.sub("", text)
    boxed = "╭" in text
    sections, title = [[]], ""
    for raw in text.splitlines():
        line = raw.strip().strip("│|").strip()
        if line.startswith(("╭", "╰")):
            title = title or line.strip("╭╮─ ")
            sections.append([])
        elif line and set(line) <= _RULE:
            sections.append([])
        elif line:
            sections[-1].append(line)
    sections = [sec for sec in sections if sec]
    if not boxed and sections:
        title = " ".join(sections.pop(0))
    msg = " ".join(sections[0]) if sections else title
    for sec in sections[1:]:
        if sec[0].lower().startswith("perhaps you meant") and len(sec) > 1:
            msg += f" (perhaps {sec[1].split()[0].rstrip(',')})"
    return " ".join(msg.split()) or "bad command line"


def tyro_cli(cls, argv: list[str], prog: str, default=None, description: str | None = None):
    """tyro.cli(cls) on argv; its errors become one UsageError line (help goes to stdout, exit 0)."""
    import tyro

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            kw = {} if default is None else {"default": default}
            out = tyro.cli(cls, args=argv, prog=prog, description=description, **kw)
    except SystemExit as e:
        if e.code in (0, None):
            raise
        raise UsageError(_tyro_message(err.getvalue())) from None
    sys.stderr.write(err.getvalue())  # warnings, if any
    return out
