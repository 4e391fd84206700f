"""run/checkpoint.npz: packing the components' states, reading them back, and `CheckpointError`.

`pack_checkpoint` merges the components' state dicts (docs/dataset-format.md, "Run folder");
`open_checkpoint` reads one back, refusing another dataset's (polgs/fingerprint.py), and
`checkpoint_states` splits it into the components' states again. Only this polgs's layout (version 2) is
read: an older checkpoint is one error line (fit again). `trim_log` drops the log lines a resume redoes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import write_atomic
from .fingerprint import differences
from .runfolder import RunError

CHECKPOINT_VERSION = 2  # meta["version"]; absent: version 1 (polgs 0.1, before components owned their state)


class CheckpointError(RunError):
    """A checkpoint cannot be resumed: unreadable, another dataset's, another version, or it does not fit
    the fit's config; the message names the file."""


class _Arrays(dict):
    """The arrays of a checkpoint, all read (so a truncated member is found before any is used)."""

    @property
    def files(self) -> list[str]:
        return list(self)


def open_checkpoint(path: Path, fingerprint: dict | None = None) -> tuple[_Arrays, dict]:
    """(arrays, meta) of run/checkpoint.npz; CheckpointError naming the file when it is unreadable, or when
    `fingerprint` is given and the checkpoint was made on another dataset."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {path}")
    try:
        with np.load(path) as data:
            arrays = _Arrays({k: data[k] for k in data.files})
        meta = json.loads(bytes(arrays["meta"]).decode())
        if not isinstance(meta, dict) or "iteration" not in meta:
            raise ValueError("its meta record lacks the iteration")
    except Exception as e:  # zipfile.BadZipFile, EOFError, KeyError, ValueError, OSError ...
        raise CheckpointError(f"{path} is truncated or corrupt ({type(e).__name__}: "
                              f"{str(e).strip() or 'no detail'}); remove it to start over") from None
    recorded = meta.get("dataset")
    if fingerprint is not None and recorded is not None:
        diff = differences(recorded, fingerprint)
        if diff:
            raise CheckpointError(f"{path} was made on another dataset ({recorded.get('source') or 'unknown'}): "
                                  f"{'; '.join(diff)}; fit into a new folder, or use the checkpoint's dataset")
    return arrays, meta


def pack_checkpoint(states: dict[str, dict], meta: dict) -> dict[str, np.ndarray]:
    """The members of checkpoint.npz from each component's state_dict(): its arrays as
    '<component>.<key>', every other value (numbers, strings, rng states) in the JSON member 'meta' under
    meta['state'][component][key], next to `meta` (iteration, config, dataset fingerprint)."""
    arrays, rest = {}, {}
    for comp, st in states.items():
        for k, v in st.items():
            if isinstance(v, np.ndarray):
                arrays[f"{comp}.{k}"] = v
            else:
                rest.setdefault(comp, {})[k] = v
    meta = {**meta, "version": CHECKPOINT_VERSION, "state": rest}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    return arrays


def checkpoint_states(path: Path, arrays: dict, meta: dict) -> dict[str, dict]:
    """Each component's state (the inverse of pack_checkpoint) from open_checkpoint's (arrays, meta);
    CheckpointError naming the file for any other version than this polgs writes."""
    version = meta.get("version", 1)
    if version != CHECKPOINT_VERSION:
        by = "an older" if isinstance(version, int) and version < CHECKPOINT_VERSION else "another"
        raise CheckpointError(f"{path} is a version {version} checkpoint (written by {by} polgs); this polgs "
                              f"resumes version {CHECKPOINT_VERSION} only: fit again into a new folder, or "
                              "with --force")
    states = {comp: dict(st) for comp, st in meta.get("state", {}).items()}
    for name, a in arrays.items():
        if name == "meta":
            continue
        comp, _, key = name.partition(".")
        states.setdefault(comp, {})[key] = a
    return states


def checkpoint_meta(path: Path) -> dict:
    """The meta record (iteration, config, dataset fingerprint, ...) of a checkpoint."""
    return open_checkpoint(path)[1]


def trim_log(path: Path, iteration: int) -> None:
    """Drop the lines of log.jsonl past `iteration` (written after the checkpoint a resume starts from)."""
    path = Path(path)
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill
            continue
        if isinstance(rec, dict) and rec.get("iteration", 0) <= iteration:
            keep.append(line)
    write_atomic(path, lambda tmp: tmp.write_text("".join(k + "\n" for k in keep)))
