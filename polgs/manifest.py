"""A suite's manifest, OUT/manifest.json (docs/suites.md): `polsynth suite` writes it (polsynth/suite.py),
`polsynth suite` (a rerun) and `polgs bench` read it through `read_manifest`, which checks what both use:
the format and every entry's `name` and `dataset` (folder names under OUT: safe names, polgs/names.py).
"""

from __future__ import annotations

import os
from pathlib import Path

from .atomic import read_json_object
from .names import safe_name

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "polsynth-suite"
MANIFEST_VERSION = 1


def read_manifest(folder: str | os.PathLike, error: type[Exception] = ValueError) -> dict:
    """The manifest of suite folder `folder`; `error` with one line naming the file and the key when it is
    not a polsynth suite manifest or an entry lacks a safe `name` or `dataset`."""
    p = Path(folder) / MANIFEST
    m = read_json_object(p, error)
    if m.get("format") != MANIFEST_FORMAT:
        raise error(f"{p}: key 'format' is {m.get('format')!r:.40}, not {MANIFEST_FORMAT!r}: not a polsynth suite "
                    "manifest")
    entries = m.get("entries")
    if not isinstance(entries, list):
        raise error(f"{p}: key 'entries' must be a list of objects, got {entries!r:.40}")
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise error(f"{p}: entries[{i}] must be an object, got {e!r:.40}")
        for key in ("name", "dataset"):
            if key not in e:
                raise error(f"{p}: entries[{i}] lacks key {key!r}")
            safe_name(e[key], str(p), f"entries[{i}].{key}", error)
    return m
