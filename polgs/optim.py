"""Adam over named flat Dr.Jit arrays: `drjit.opt.Adam` plus the row bookkeeping densification needs.

The update itself is Dr.Jit's (`drjit.opt.Adam`, per-parameter learning rates; changing a learning rate
or the step count does not recompile the update kernel, Dr.Jit passes them as opaque values). What this
subclass adds: every parameter is a flat Float holding `rows[name]` values per element (a surfel, or a
texel's RGB), and densification clones, splits and prunes elements, so `remap` gathers the rows of the
moment buffers and `reset_moments` zeroes those of selected elements; `state_dict` / `load_state_dict`
carry moments, step counts and learning rates through a checkpoint. tests/test_model_optim.py checks the
update against torch.optim.Adam.
"""

from __future__ import annotations

from collections.abc import MutableMapping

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
    """Adam (Kingma & Ba) on a dict of flat Float arrays that hold `rows[name]` values per element.

    params: name -> Float (flat, width = n * rows[name]); lrs: name -> learning rate (every group has its
    own; there is no global one). eps 1e-15 as the official code (Dr.Jit then computes
    m / sqrt(v + eps^2), equal to m / (sqrt(v) + eps) to float32 rounding where v > 0).
    The optimizer owns copies of the parameters: read them back with `opt.params` after each step.
    """

    def __init__(self, params: dict, lrs: dict[str, float], rows: dict[str, int],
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
            self[k] = v
            self.set_learning_rate({k: float(lrs[k])})

    # -- the dict views the trainer uses
    @property
    def params(self) -> dict:
        """name -> current value (AD leaf); a new dict each call (assign with opt[name] = value)."""
        return {k: s[0] for k, s in self.state.items()}

    @property
    def lrs(self) -> _LearningRates:
        return _LearningRates(self)

    def _reset(self, key, value, promoted):
        """Zero moments and step count of `key` (Dr.Jit's reset), keeping its learning rate."""
        prev = self.state.get(key)
        super()._reset(key, value, promoted)
        if prev is not None:
            self.state[key] = (*self.state[key][:2], prev[2], self.state[key][3])

    def _flat_rows(self, name: str, rows_mask: np.ndarray):
        """Bool mask over the flat values of `name` from a mask over its elements."""
        Float = type(self.state[name][3][1])
        return dr.mask_t(Float)(np.repeat(np.asarray(rows_mask, bool), self.rows[name]))

    # -- densification
    def remap(self, index: np.ndarray, new_values: dict[str, np.ndarray]) -> None:
        """Replace the groups in `new_values` by those host arrays [n', rows]; their moments follow `index`.

        index[i] is the old element that new element i descends from, or -1 for a fresh one (zero
        moments), as densification clones, splits and prunes. Step counts and learning rates stay.
        """
        index = np.asarray(index, np.int64)
        for k, val in new_values.items():
            val = np.asarray(val, np.float32).reshape(-1, self.rows[k])
            if len(val) != len(index):
                raise ValueError(f"remap: {k} has {len(val)} elements, the index {len(index)}")
            value, promoted, lr, (t, m, v, vmax) = self.state[k]
            r = self.rows[k]
            Float = type(m)
            flat = (np.maximum(index, 0)[:, None] * r + np.arange(r)[None]).reshape(-1)
            idx = dr.uint32_array_t(Float)(flat.astype(np.uint32))
            ok = self._flat_rows(k, index >= 0)
            m2 = dr.gather(Float, m, idx, ok)
            v2 = dr.gather(Float, v, idx, ok)
            p = backend.device(val)
            dr.enable_grad(p)
            dr.eval(m2, v2)
            self.state[k] = (p, promoted, lr, (t, m2, v2, vmax))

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

    def load_state_dict(self, state: dict[str, np.ndarray], fresh: tuple[str, ...] = ()) -> None:
        """Moments, step counts and (when present) learning rates of every registered group; the
        parameters themselves are set beforehand (opt[name] = value). A group in `fresh` that the state
        lacks starts from zero moments; ValueError when another group is missing or its moments do not
        fit its parameter."""
        new = {}
        for k, (value, promoted, lr, (t, m, v, vmax)) in self.state.items():
            if f"m.{k}" not in state or f"v.{k}" not in state or f"t.{k}" not in state:
                if k in fresh:
                    new[k] = (value, promoted, lr, (type(t)(0), dr.opaque(type(m), 0, dr.width(value)),
                                                    dr.opaque(type(v), 0, dr.width(value)), vmax))
                    continue
                raise ValueError(f"the optimizer state has no moments for {k}")
            Float = type(m)
            mv = []
            for key in (f"m.{k}", f"v.{k}"):
                a = np.asarray(state[key], np.float32).reshape(-1)
                if len(a) != dr.width(value):
                    raise ValueError(f"optimizer moments {key} hold {len(a)} values, the parameter {dr.width(value)}")
                mv.append(backend.device(a, Float))
            t2 = type(t)(int(state[f"t.{k}"]))
            lr2 = float(state[f"lr.{k}"]) if f"lr.{k}" in state else lr
            new[k] = (value, promoted, lr2, (t2, mv[0], mv[1], vmax))
        self.state.update(new)
