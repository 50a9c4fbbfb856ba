"""What the pump outputs are known to hold, from the writes the driver acknowledged.

A DAQ holds its outputs between writes and powers up at 0 V. A write the
driver acknowledged sets them; a write that failed may have reached some
outputs or none, so they then hold the last acknowledged value or the failed
one. Only when every write that failed since asked for the same as the last
acknowledged one are they still known. Unknown outputs make the cycle's mode
``safe_unconfirmed`` (qtsd.runtime.cycle), and the blind-time budget counts
the larger of the two flows they may be delivering.
"""

from __future__ import annotations

import math

from qtsd.plant.signals import flow_for_volts

UNKNOWN_FLOWS_M3S = (math.nan, math.nan)


class OutputLatch:
    """The outputs' state across writes: the flows the pumps got, and the volts they are known to hold."""

    def __init__(self, pumps):
        """``pumps``: the configuration's pump section (its flow/volt curves, qtsd.plant.signals)."""
        self.pumps = pumps
        # What the pumps got last cycle: the acknowledged write's flows; None: the write failed.
        self.applied_flows_m3s: tuple[float, float] | None = None
        # What the outputs hold for certain; None: unknown. A DAQ powers up at 0 V.
        self.held_v: list[float] | None = [0.0, 0.0]
        # Upper bounds on what the pumps got while no write was acknowledged.
        self._possible_flows_m3s: tuple[float, float] = (0.0, 0.0)

    def delivered_at_most_m3s(self) -> tuple[float, float]:
        """What the pumps delivered at most since the last write, for the blind-time budget."""
        if self.applied_flows_m3s is not None:
            return tuple(self.applied_flows_m3s)
        return self._possible_flows_m3s

    def written(self, volts, acknowledged: bool) -> tuple[tuple[float, float], list[float] | None]:
        """After a write of ``volts``: (the flows the pumps get, NaN where unknown; the volts held, None
        if unknown)."""
        if acknowledged:
            applied = flow_for_volts(volts, self.pumps)
            self.applied_flows_m3s, self.held_v = applied, list(volts)
            return applied, self.held_v
        before = self.delivered_at_most_m3s()
        self.applied_flows_m3s = None
        if self.held_v != list(volts):
            # It may have reached some outputs or none: the budget counts the larger of the two.
            self.held_v = None
            failed = flow_for_volts(volts, self.pumps)
            self._possible_flows_m3s = (max(before[0], failed[0]), max(before[1], failed[1]))
            return UNKNOWN_FLOWS_M3S, None
        applied = flow_for_volts(self.held_v, self.pumps)  # known: what they were last told
        self._possible_flows_m3s = applied
        return applied, self.held_v
