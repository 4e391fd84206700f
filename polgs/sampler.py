"""The order in which training visits its views: each view once per epoch, epochs shuffled by a seeded rng."""

from __future__ import annotations

import numpy as np


class ViewSampler:
    """`next()` gives the index of the next training view; `state_dict` holds the rest of the epoch and
    the rng, so that a resumed fit visits the views in the same order as an uninterrupted one."""

    def __init__(self, n_views: int, seed: int = 0):
        if n_views < 1:
            raise ValueError(f"a view sampler needs at least one view, got {n_views}")
        self.n = int(n_views)
        self.rng = np.random.default_rng(seed)
        self.order: list[int] = []  # the rest of the epoch, taken from the end

    def next(self) -> int:
        if not self.order:
            self.order = [int(i) for i in self.rng.permutation(self.n)]
        return int(self.order.pop())

    def state_dict(self) -> dict:
        return {"order": [int(i) for i in self.order], "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        """ValueError when a field is missing or the order names a view this sampler does not have."""
        missing = [k for k in ("order", "rng") if k not in state]
        if missing:
            raise ValueError(f"the view-sampler state lacks {', '.join(missing)}")
        order = [int(i) for i in np.asarray(state["order"]).reshape(-1)]
        if any(not 0 <= i < self.n for i in order):
            raise ValueError(f"the view-sampler state names views outside 0..{self.n - 1}")
        self.order = order
        self.rng.bit_generator.state = state["rng"]
