"""Adam's state for named flat Dr.Jit arrays that others own, and the one place parameters change hands.

The update itself is Dr.Jit's (`drjit.opt.Adam`, per-parameter learning rates; changing a learning rate
or the step count does not recompile the update kernel, Dr.Jit passes them as opaque values). What this
subclass changes: it holds no parameter values, only per group the step count, the moments and the
learning rate. The model (`SurfelModel.params`) and the environment (`EnvironmentCubemap.params`) own
their arrays; `step(params)` takes their current values (with the gradients of the last backward pass)
and returns the updated ones, and `update_params` hands new values to their owners, after a step and
after density control resizes a group (then the moments follow with `remap`), as gsplat's
`_update_param_with_optimizer` does. Every parameter is a flat Float holding `rows[name]` values per
element (a surfel, or a texel's RGB); `reset_moments` zeroes those of selected elements; `state_dict` /
`load_state_dict` carry moments, step counts and learning rates through a checkpoint.
tests/test_model_optim.py checks the update against torch.optim.Adam.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping, Sequence

import drjit as dr
import drjit.opt  # noqa: F401  (the submodule is not imported by `import drjit`)
import numpy as np

from . import backend


class _LearningRates(MutableMapping):
    """`opt.lrs[name] = lr` sets a group's learning rate (a float; no kernel is recompiled)."""

    def __init__(self, opt: "Adam"):
        self._opt = opt

    def __getitem__(self, k):
        return self._opt.learning_rate(k)

    def __setitem__(self, k, lr):
        self._opt.set_learning_rate({k: float(lr)})

    def __delitem__(self, k):
        raise TypeError("every parameter group keeps a learning rate")

    def __iter__(self):
        return iter(self._opt.state)

    def __len__(self):
        return len(self._opt.state)


class Adam(dr.opt.Adam):
    """Adam (Kingma & Ba) state for a dict of flat Float arrays that hold `rows[name]` values per element.

    params: name -> Float (flat, width = n * rows[name]): the owners' arrays, read here only for their
    sizes (the optimizer keeps no reference); lrs: name -> learning rate (every group has its own; there
    is no global one). eps 1e-15 as the official code (Dr.Jit then computes m / sqrt(v + eps^2), equal to
    m / (sqrt(v) + eps) to float32 rounding where v > 0).
    """

    def __init__(self, params: Mapping, lrs: dict[str, float], rows: dict[str, int],
                 betas=(0.9, 0.999), eps: float = 1e-15):
        missing = [k for k in params if k not in lrs or k not in rows]
        if missing:
            raise ValueError(f"Adam: no learning rate or row count for {', '.join(missing)}")
        self.rows = {k: int(rows[k]) for k in params}
        # Dr.Jit's EMAs are float32 lerps (the betas rounded to float32, 1 - 0.999f = 0.000999987) and its
        # bias correction uses the betas in float64: give it the float32 values so that both agree
        b1, b2 = (float(np.float32(b)) for b in betas)
        super().__init__(lr=0.0, beta_1=b1, beta_2=b2, epsilon=eps)
        for k, v in params.items():
            self._reset(k, v, False)
            self.set_learning_rate({k: float(lrs[k])})

    # -- what drjit.opt.Optimizer's dict of parameter values becomes: nothing to read or write
    def __getitem__(self, key):
        raise TypeError(f"polgs.optim.Adam holds no parameter values ({key!r} belongs to its owner)")

    def __setitem__(self, key, value):
        raise TypeError(f"polgs.optim.Adam holds no parameter values; give {key!r} to its owner "
                        "(polgs.optim.update_params)")

    def step(self, params: Mapping) -> dict:
        """One Adam update of every group: params are the owners' current values (AD leaves holding the
        last backward pass's gradients); returns the updated values as new AD leaves, evaluated (one
        kernel for all groups). The owners take them with `update_params`.

        (Dr.Jit's step works on the values in its state: they stay there only while it runs.)"""
        for k, (_, promoted, lr, extra) in self.state.items():
            if k not in params:
                raise KeyError(f"Adam.step: no value for {k}")
            if dr.width(params[k]) != dr.width(extra[1]):
                raise ValueError(f"Adam.step: {k} holds {dr.width(params[k])} values, its moments "
                                 f"{dr.width(extra[1])} (a resize goes through update_params with an index)")
            self.state[k] = (params[k], promoted, lr, extra)
        try:
            super().step()
            return {k: s[0] for k, s in self.state.items()}
        finally:
            for k, s in self.state.items():
                self.state[k] = (None, *s[1:])

    @property
    def lrs(self) -> _LearningRates:
        return _LearningRates(self)

    def _reset(self, key, value, promoted):
        """Zero moments and step count of `key` (Dr.Jit's reset), keeping its learning rate."""
        prev = self.state.get(key)
        super()._reset(key, value, promoted)
        self.state[key] = (None, promoted, prev[2] if prev is not None else None, self.state[key][3])

    def _flat_rows(self, name: str, rows_mask: np.ndarray):
        """Bool mask over the flat values of `name` from a mask over its elements."""
        Float = type(self.state[name][3][1])
        return dr.mask_t(Float)(np.repeat(np.asarray(rows_mask, bool), self.rows[name]))

    # -- densification
    def remap(self, index: np.ndarray, names) -> None:
        """The moments of the groups `names` after a resize: index[i] is the old element that new element i
        descends from, or -1 for a fresh one (zero moments), as densification clones, splits and prunes.
        Step counts and learning rates stay. (update_params calls this with the resized values.)"""
        index = np.asarray(index, np.int64)
        for k in names:
            _, promoted, lr, (t, m, v, vmax) = self.state[k]
            r = self.rows[k]
            Float = type(m)
            flat = (np.maximum(index, 0)[:, None] * r + np.arange(r)[None]).reshape(-1)
            idx = dr.uint32_array_t(Float)(flat.astype(np.uint32))
            ok = self._flat_rows(k, index >= 0)
            m2 = dr.gather(Float, m, idx, ok)
            v2 = dr.gather(Float, v, idx, ok)
            dr.eval(m2, v2)
            self.state[k] = (None, promoted, lr, (t, m2, v2, vmax))

    def reset_moments(self, name: str, mask: np.ndarray | None = None) -> None:
        """Zero the moments of a group (all elements, or those where mask [n] is True); the step count stays
        (as 3DGS does after an opacity reset)."""
        value, promoted, lr, (t, m, v, vmax) = self.state[name]
        Float = type(m)
        if mask is None:
            m2, v2 = dr.opaque(Float, 0, dr.width(m)), dr.opaque(Float, 0, dr.width(v))
        else:
            sel = self._flat_rows(name, mask)
            m2, v2 = dr.select(sel, 0.0, m), dr.select(sel, 0.0, v)
            dr.eval(m2, v2)
        self.state[name] = (value, promoted, lr, (t, m2, v2, vmax))

    # -- state
    def moments(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(first, second) moments of a group on the host, [n, rows] each."""
        _, _, _, (_, m, v, _) = self.state[name]
        r = self.rows[name]
        return backend.host(m).reshape(-1, r), backend.host(v).reshape(-1, r)

    def state_dict(self) -> dict[str, np.ndarray]:
        """Moments (flat float32), step counts and learning rates of every group, on the host."""
        out = {}
        for k, (_, _, lr, (t, m, v, _)) in self.state.items():
            out[f"m.{k}"] = backend.host(m)
            out[f"v.{k}"] = backend.host(v)
            out[f"t.{k}"] = np.array(int(t[0]) if dr.width(t) else 0, np.int64)
            out[f"lr.{k}"] = np.array(float(lr), np.float64)
        return out

    def load_state_dict(self, state: dict[str, np.ndarray], params: Mapping) -> None:
        """Moments, step counts and learning rates of every registered group, for the owners' values
        `params` (name -> Float: the moments must fit them); ValueError when a group is missing or its
        moments do not fit its parameter."""
        new = {}
        for k, (_, promoted, lr, (t, m, v, vmax)) in self.state.items():
            width = dr.width(params[k])
            if any(f"{s}.{k}" not in state for s in ("m", "v", "t", "lr")):
                raise ValueError(f"the optimizer state has no moments or learning rate for {k}")
            Float = type(m)
            mv = []
            for key in (f"m.{k}", f"v.{k}"):
                a = np.asarray(state[key], np.float32).reshape(-1)
                if len(a) != width:
                    raise ValueError(f"optimizer moments {key} hold {len(a)} values, the parameter {width}")
                mv.append(backend.device(a, Float))
            t2 = type(t)(int(state[f"t.{k}"]))
            new[k] = (None, promoted, float(state[f"lr.{k}"]), (t2, mv[0], mv[1], vmax))
        self.state.update(new)


def update_params(owners: Sequence, values: Mapping, opt: Adam | None = None, index: np.ndarray | None = None) -> None:
    """The one place parameters change hands (docs/architecture.md, "Which component owns what state").

    owners: the components that own parameters (SurfelModel, EnvironmentCubemap: a `params` mapping and
    `assign`); values: name -> the new value of a group, the AD leaves `Adam.step` returns or host
    arrays [n', rows] from density control. Each owner takes the groups it holds. With `index` (a resize:
    new element i descends from old element index[i], -1 for a fresh one) the moments of those groups in
    `opt` follow it (`Adam.remap`); without one the moments stay as they are."""
    unknown = [k for k in values if not any(k in owner.params for owner in owners)]
    if unknown:  # checked before anything changes
        raise KeyError(f"update_params: no owner holds {', '.join(unknown)}")
    if index is not None:
        for k, v in values.items():
            n = (np.size(v) if isinstance(v, np.ndarray) else dr.width(v)) // opt.rows[k]
            if n != len(index):
                raise ValueError(f"update_params: {k} has {n} elements, the index {len(index)}")
    for owner in owners:
        mine = {k: v for k, v in values.items() if k in owner.params}
        if mine:
            owner.assign(mine)
    if index is not None:
        opt.remap(index, list(values))
