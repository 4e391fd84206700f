"""Checks attached to the fields of the config dataclasses (polgs/config.py, polgs/densify.py).

A field's check is part of its type: `Annotated[float, Range(0, 1)]` bounds it, and the type itself says the
rest (bool: true or false; Literal: one of its values; int: an integer; float: a finite number; `| None`:
may be unset; a dataclass: a component, checked field by field); `Annotated[tuple[int, ...], Increasing(...)]`
is an increasing list of integers in bounds (a schedule in iterations). `Hidden[...]` (tyro's Suppress) keeps a
field out of the command line and its --help: a knob nobody moves from its default (docs/method.md,
"Configuration and hidden settings"). tyro reads the same annotations to make the flags, so a field, its flag, its help
(the comment after it) and its check are written once.

`parse(text, leaf)` reads a command-line text as a field's value (`polgs fit --set KEY=VALUE` for the hidden
fields, polgs/config.py `set_hidden`). `validate(obj)` checks a dataclass and its components; a bad value is one ValueError naming the flag and
the config.json key (`--lambda-dssim (objective.lambda_dssim) must be at most 1, got 2.0`), or the key
alone for a hidden field.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from typing import Literal, get_args, get_origin

from tyro.conf import Suppress, arg

# Upper bounds: past them a value is a typo, not a plan (docs/guarantees.md, "The limits it enforces");
# the sizes that decide memory (n_init, hull_grid, env_resolution, mesh_resolution, the images) are also
# checked against the machine's memory before the work starts (polgs/limits.py).
MAX_ITERATIONS = 10_000_000  # iterations and every schedule in iterations (> a week of a fit at ~15 it/s)
MAX_SEED = 2**32 - 1  # seeds are 32-bit (numpy and Dr.Jit generators)
MAX_COUNT = 2**31 - 1  # surfel counts: Dr.Jit's 32-bit indices
MAX_LAMBDA = 1e3  # loss weights (the defaults are <= 5)
MAX_TSDF = 1290  # mesh_resolution: open3d's UniformTSDFVolume counts its resolution³ voxels in a 32-bit int
MAX_LR = 1.0  # Adam learning rates (lr_means × the scene's extent): a step of 1 moves a value by ~1
MAX_LEVELS = 4  # coarse_to_fine: at most 4 doublings (views binned 16 x 16 at the start; polgs/coarse.py)

Hidden = Suppress  # no flag and no --help line: set from Python or config.json only

_ARG = type(arg())  # tyro's flag settings in a field's Annotated metadata (arg(name=...))
_HIDDEN = get_args(Suppress[int])[1:]


@dataclass(frozen=True, eq=False)  # eq=False: typing caches Annotated[...] by equality, and 1 == 1.0
class Range:
    """The bounds of a number: lo <= v (lo < v with lo_open) and v <= hi (v < hi with hi_open); None: unbounded."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False


@dataclass(frozen=True, eq=False)
class Increasing:
    """A tuple of integers, each in lo..hi, strictly increasing, at most max_len of them (None: any number)."""

    lo: int = 0
    hi: int = MAX_ITERATIONS
    max_len: int | None = None


@dataclass(frozen=True)
class Leaf:
    """One field of a config tree: its config.json key (dotted), its flag (None: hidden), its type and its
    bounds (a Range, or Increasing for a tuple)."""

    key: str
    flag: str | None
    kind: object
    range: Range | Increasing | None
    optional: bool


def _split(hint) -> tuple[object, tuple]:
    """(type without Annotated, metadata)."""
    if get_origin(hint) is typing.Annotated:
        base, *meta = get_args(hint)
        inner, more = _split(base)
        return inner, (*meta, *more)
    return hint, ()


def _optional(t) -> tuple[object, bool]:
    if get_origin(t) in (typing.Union, types.UnionType):
        args = [a for a in get_args(t) if a is not type(None)]
        if len(args) == 1 and len(args) < len(get_args(t)):
            return _split(args[0])[0], True
    return t, False


def _fields(cls: type, key: str, flag: str, hidden: bool):
    """(field name, Leaf or None, the component's (cls, key, flag, hidden) or None) per field of `cls`."""
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        t, meta = _split(hints[f.name])
        names = [m.name for m in meta if isinstance(m, _ARG) and m.name is not None]
        name = (names[0] if names else f.name).replace("_", "-")
        hid = hidden or any(m in _HIDDEN for m in meta)
        t, optional = _optional(t)
        if dataclasses.is_dataclass(t):  # a component: arg(name="") adds no prefix to its flags
            yield f.name, None, (t, f"{key}{f.name}.", flag + (f"{name}." if name else ""), hid)
        else:
            rng = next((m for m in meta if isinstance(m, (Range, Increasing))), None)
            yield f.name, Leaf(key + f.name, None if hid else flag + name, t, rng, optional), None


def leaves(cls: type, key: str = "", flag: str = "--", hidden: bool = False) -> list[Leaf]:
    """Every field of dataclass `cls`, components unfolded (a component annotated arg(name="") adds no
    prefix to its flags, any other its name and a dot: --densify.start)."""
    out = []
    for _, leaf, sub in _fields(cls, key, flag, hidden):
        out += [leaf] if leaf else leaves(*sub)
    return out


def get(obj, key: str):
    """obj's field at the dotted `key` (a Leaf's key)."""
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _check(v, leaf: Leaf) -> None:
    where = f"{leaf.flag} ({leaf.key})" if leaf.flag else leaf.key
    t = leaf.kind
    if v is None:
        if leaf.optional:
            return
        raise ValueError(f"{where} must be set")
    if get_origin(t) is Literal:
        if v not in get_args(t):
            raise ValueError(f"{where} must be one of {', '.join(map(str, get_args(t)))}, got {v!r}")
        return
    if t is bool:
        if not isinstance(v, bool):
            raise ValueError(f"{where} must be true or false, got {v!r}")
        return
    if t is int and (isinstance(v, bool) or not isinstance(v, int)):
        raise ValueError(f"{where} must be an integer, got {v!r}")
    if t is float and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
        raise ValueError(f"{where} must be a finite number, got {v!r}")
    if get_origin(t) is tuple:
        _check_increasing(v, leaf.range or Increasing(None, None), where)
        return
    r = leaf.range
    if r is None:
        return
    if r.lo is not None and (v <= r.lo if r.lo_open else v < r.lo):
        raise ValueError(f"{where} must be {'greater than' if r.lo_open else 'at least'} {r.lo}, got {v}")
    if r.hi is not None and (v >= r.hi if r.hi_open else v > r.hi):
        raise ValueError(f"{where} must be {'less than' if r.hi_open else 'at most'} {r.hi}, got {v}")


def parse(text: str, leaf: Leaf):
    """The value `text` (a command line's `--set KEY=VALUE`) stands for in `leaf`'s type, checked as a field
    is: true/false for a bool, one of the values of a Literal, an integer, a finite number, none for an
    optional field, integers separated by commas or spaces for a tuple; ValueError naming the key (`_check`'s
    message: a text that is none of these is reported as the value it is)."""
    t, s = leaf.kind, text.strip()
    v: object = s
    if leaf.optional and s.lower() == "none":
        v = None
    elif t is bool and s.lower() in ("true", "false"):
        v = s.lower() == "true"
    elif get_origin(t) is Literal:
        v = next((a for a in get_args(t) if str(a) == s), s)
    elif t in (int, float) or get_origin(t) is tuple:
        num = int if t is not float else float
        try:
            v = tuple(map(int, s.replace(",", " ").split())) if get_origin(t) is tuple else num(s)
        except ValueError:
            pass
    _check(v, leaf)
    return v


def _check_increasing(v, r: Increasing, where: str) -> None:
    if not isinstance(v, tuple) or any(isinstance(x, bool) or not isinstance(x, int) for x in v):
        raise ValueError(f"{where} must be a list of integers, got {v!r}")
    if r.max_len is not None and len(v) > r.max_len:
        raise ValueError(f"{where} takes at most {r.max_len} values, got {len(v)}")
    low = any(x < r.lo for x in v) if r.lo is not None else False
    high = any(x > r.hi for x in v) if r.hi is not None else False
    if low or high or any(b <= a for a, b in zip(v, v[1:])):
        bounds = f" from {r.lo}" * (r.lo is not None) + f" to {r.hi}" * (r.hi is not None)
        raise ValueError(f"{where} must be increasing{bounds}, got {' '.join(map(str, v))}")


def validate(obj, key: str = "", flag: str = "--", hidden: bool = False):
    """`obj` (a config dataclass) when every field passes its check; ValueError naming the first that does not."""
    for name, leaf, sub in _fields(type(obj), key, flag, hidden):
        v = getattr(obj, name)
        if leaf is not None:
            _check(v, leaf)
        elif not isinstance(v, sub[0]):
            raise ValueError(f"{key}{name} must be a {sub[0].__name__}, got {v!r:.40}")
        else:
            validate(v, *sub[1:])
    return obj
