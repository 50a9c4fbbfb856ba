"""The blind bounds' all-measured cycle as it was before its written-out fast path (3c484a4): every anchor
through BlindLevels._carry_anchors. Tests hold the fast path to it."""

from __future__ import annotations


def all_measured_by_carry(blind, known, prev_known, inflow, dt, run_start) -> None:
    """BlindLevels._all_measured before 3c484a4, on ``blind``."""
    areas = blind.areas_m2
    blind._pair_m[0] = blind._pair_m[1] = None
    for u, low in ((0, 1), (2, 3)):
        if prev_known[u] is not None and dt > 0:
            blind._from_upper_m3s[low] = inflow[u] - areas[u] * (known[u] - prev_known[u]) / dt
    blind._carry_anchors(0.0, known, known, run_start)
    blind._known_m, blind.bound_m = known, [None] * 4
