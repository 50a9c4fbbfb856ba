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
        """Both pumps' commands, each clamped as ``clamp`` does (written out: this runs every cycle)."""
        lo, hi, safe = self.flow_min_m3s, self.flow_max_m3s, self.safe_flows_m3s
        return [safe[j] if not -math.inf < q < math.inf else 0.0 if q == 0.0 else min(max(q, lo), hi)
                for j, q in enumerate(flows_m3s)]

    def safe(self) -> list[float]:
        """The whole plant's safe state: each pump's safe flow."""
        return list(self.safe_flows_m3s)
