"""Adam over named flat Dr.Jit arrays, with per-group learning rates and resizable state.

Our own optimizer rather than mi.ad.Adam: polgs does not import Mitsuba, and densification needs to
gather/append rows of the moment buffers, which this class does explicitly (`remap`).
Scalars that change every step (learning rate, bias correction) are passed opaquely so the update
kernel compiles once.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from . import backend


class Adam:
    """Adam (Kingma & Ba) on a dict of flat Float arrays that hold `row` values per element."""

    def __init__(self, params: dict, lrs: dict[str, float], rows: dict[str, int],
                 betas=(0.9, 0.999), eps: float = 1e-15):
        self.params = params  # name -> Float (grad enabled), flat, len = n * rows[name]
        self.lrs = dict(lrs)
        self.rows = dict(rows)
        self.b1, self.b2 = betas
        self.eps = eps
        self.t = {k: 0 for k in params}
        Float = backend.ad().Float
        self.m = {k: dr.zeros(Float, dr.width(v)) for k, v in params.items()}
        self.v = {k: dr.zeros(Float, dr.width(v)) for k, v in params.items()}

    def step(self, names=None) -> None:
        """One Adam update of every group (or those in `names`) from its current gradient."""
        Float = backend.ad().Float
        for k in names or list(self.params):
            p = self.params[k]
            g = dr.grad(p)
            if dr.width(g) != dr.width(p):  # no gradient reached this group
                continue
            self.t[k] += 1
            t = self.t[k]
            lr_t = self.lrs[k] * np.sqrt(1 - self.b2**t) / (1 - self.b1**t)
            lr = dr.opaque(Float, lr_t)
            g = dr.detach(g)
            m = self.b1 * self.m[k] + (1 - self.b1) * g
            v = self.b2 * self.v[k] + (1 - self.b2) * dr.square(g)
            new = dr.detach(p) - lr * m / (dr.sqrt(v) + self.eps)
            dr.schedule(m, v, new)
            self.m[k], self.v[k] = m, v
            p = Float(new)
            dr.enable_grad(p)
            self.params[k] = p
        dr.eval(*self.params.values(), *self.m.values(), *self.v.values())

    def remap(self, index: np.ndarray, new_values: dict[str, np.ndarray]) -> None:
        """Replace every group by `new_values` (host arrays [n', rows]); moments follow `index`.

        index[i] is the old element that new element i descends from, or -1 for a fresh one (zero
        moments), as densification clones, splits and prunes.
        """
        index = np.asarray(index, np.int64)
        for k, val in new_values.items():
            r = self.rows[k]
            out = []
            for buf in (self.m[k], self.v[k]):
                old = backend.host(buf).reshape(-1, r)
                nb = np.zeros((len(index), r), np.float32)
                ok = index >= 0
                nb[ok] = old[index[ok]]
                out.append(backend.device(nb))
            self.m[k], self.v[k] = out
            p = backend.device(val)
            dr.enable_grad(p)
            self.params[k] = p

    def reset_moments(self, name: str, mask: np.ndarray | None = None) -> None:
        """Zero the moments of a group (all elements, or those where mask is True)."""
        r = self.rows[name]
        for store in (self.m, self.v):
            a = backend.host(store[name]).reshape(-1, r)
            if mask is None:
                a[:] = 0
            else:
                a[mask] = 0
            store[name] = backend.device(a)

    def state(self) -> dict[str, np.ndarray]:
        """Host copy of the moments and step counts (for checkpoints)."""
        out = {}
        for k in self.params:
            out[f"m.{k}"] = backend.host(self.m[k])
            out[f"v.{k}"] = backend.host(self.v[k])
            out[f"t.{k}"] = np.array(self.t[k])
        return out

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        for k in self.params:
            if f"m.{k}" not in state:  # a group older checkpoints lack (roughness): fresh moments
                self.m[k] = dr.zeros(backend.ad().Float, dr.width(self.params[k]))
                self.v[k] = dr.zeros(backend.ad().Float, dr.width(self.params[k]))
                self.t[k] = 0
                continue
            self.m[k] = backend.device(state[f"m.{k}"])
            self.v[k] = backend.device(state[f"v.{k}"])
            self.t[k] = int(state[f"t.{k}"])
