"""Names and relative paths read from input files that become file names: one rule, checked where they are
parsed (docs/guarantees.md, "Names read from files").

A view name, a suite entry name, a manifest's dataset folder or a dataset's file path comes from a file that
someone else may have written; joined to an output folder it must stay inside it. `safe_name` accepts one
file-name component: 1 to NAME_MAX characters out of letters, digits and `_ - . +`, not starting with `.`
(so never `.` or `..`, no separator, no hidden file). `safe_relpath` accepts a relative path whose every
`/`-separated component is such a name. Every reader (polgs/dataset.py, the foreign layouts of
polgs/interop, polsynth/suite.py, the suite manifest of polgs/manifest.py) and the dataset writer call them.
"""

from __future__ import annotations

import re

NAME_MAX = 128
_SAFE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")
RULE = f"letters, digits and _ - . + only, at most {NAME_MAX}, not starting with '.'"


def _reason(name) -> str | None:
    """Why `name` is not a safe file-name component (None when it is)."""
    if not isinstance(name, str):
        return f"a {type(name).__name__}, not a string"
    if not name:
        return "empty"
    if "/" in name or "\\" in name:
        return "holds a path separator"
    if name in (".", ".."):
        return "names a folder, not a file"
    if len(name) > NAME_MAX:
        return f"{len(name)} characters long"
    if name.startswith("."):
        return "starts with '.'"
    if not _SAFE.fullmatch(name):
        bad = next(c for c in name if not re.fullmatch(r"[A-Za-z0-9_.+-]", c))
        return f"holds {bad!r}"
    return None


def safe_name(name, where: str, what: str = "name", error: type[Exception] = ValueError) -> str:
    """`name` when it is one safe file-name component (module docstring); else `error` whose one line
    names `where` (the file it was read from), `what` it is and the name."""
    why = _reason(name)
    if why is not None:
        raise error(f"{where}: {what} {name!r:.80} is not a safe file name ({why}; allowed: {RULE})")
    return name


def safe_relpath(rel, where: str, what: str = "path", error: type[Exception] = ValueError) -> str:
    """`rel` when it is a relative path of safe components joined by '/' (module docstring); else `error`."""
    if not isinstance(rel, str) or not rel:
        raise error(f"{where}: {what} {rel!r:.80} must be a relative path (a non-empty string)")
    if rel.startswith("/"):
        raise error(f"{where}: {what} {rel!r:.80} is absolute; it must be relative to its folder")
    for part in rel.split("/"):
        why = _reason(part)
        if why is not None:
            raise error(f"{where}: {what} {rel!r:.80} leaves its folder or is unsafe (component {part!r:.40} "
                        f"{why}; allowed per component: {RULE})")
    return rel
