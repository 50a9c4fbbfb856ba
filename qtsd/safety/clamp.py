"""The output clamp: what a pump may be given, whatever asked for it.

Pure. Every command is clamped to the flow limits (``[limits]`` flow_min_m3s .. flow_max_m3s, the
range in which the pump curve was identified); 0 (pump off) is the one value outside them that is
allowed. A command that is not a number gets the pump's configured safe flow (``[safety]``
safe_flows_m3s, 0 or within the limits: qtsd.config checks it).
"""

from __future__ import annotations

import math


class OutputClamp:
    """The flow limits and the safe flows, applied to one cycle's commands."""

    def __init__(self, flow_min_m3s: float, flow_max_m3s: float, safe_flows_m3s):
        self.flow_min_m3s, self.flow_max_m3s = flow_min_m3s, flow_max_m3s
        self.safe_flows_m3s = tuple(safe_flows_m3s)

    def clamp(self, q: float, pump: int) -> float:
        """Pump ``pump``'s command ``q`` (m3/s) within the flow limits, 0 kept, NaN to its safe flow."""
        if not math.isfinite(q):
            return self.safe_flows_m3s[pump]
        if q == 0.0:
            return 0.0  # pump off
        return min(max(q, self.flow_min_m3s), self.flow_max_m3s)

    def clamped(self, flows_m3s) -> list[float]:
        """Both pumps' commands, each clamped as ``clamp`` does. Written out for the two pumps, min() and max()
        as the comparisons they make (the same value, the same object): this runs every cycle."""
        lo, hi, safe, inf = self.flow_min_m3s, self.flow_max_m3s, self.safe_flows_m3s, math.inf
        q_a, q_b = flows_m3s
        return [safe[0] if not -inf < q_a < inf else 0.0 if q_a == 0.0 else lo if lo > q_a else hi if hi < q_a else q_a,
                safe[1] if not -inf < q_b < inf else 0.0 if q_b == 0.0 else lo if lo > q_b else hi if hi < q_b else q_b]

    def safe(self) -> list[float]:
        """The whole plant's safe state: each pump's safe flow."""
        return list(self.safe_flows_m3s)
