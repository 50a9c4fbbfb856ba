"""States for comparing the MPC's QP with a reference solver, in the QP's scaled units (mm, ml/s)."""

from __future__ import annotations

import numpy as np


def constrained_states(model, count: int, seed: int):
    """(dx0, x_target, u_target, u_prev) from the operating point to about 50 mm away, targets inside the limits
    (a third of them at the operating point), and every tenth with h1 0.5-3 mm above its level limit and its
    target 5 mm below it: some cycles have no active limit, some a flow bound, some a level limit. ``model``
    is the controller's (qtsd.control.model: x_min, x_max, u_min, u_max)."""
    rng = np.random.default_rng(seed)
    for k in range(count):
        dx0 = rng.normal(0.0, [2.0, 1.0, 2.0, 1.0]) * (1 + k % 5 * 6)
        x_t = rng.uniform(model.x_min + 2, model.x_max - 2) * (k % 3 != 0)
        u_t = rng.uniform(model.u_min + 0.5, model.u_max - 0.5) * (k % 3 != 0)
        if k % 10 == 0:
            x_t[0] = model.x_max[0] - 5.0
            dx0[0] = 5.0 + rng.uniform(0.5, 3.0)
        yield dx0, x_t, u_t, u_t + rng.normal(0.0, 0.5, 2)
