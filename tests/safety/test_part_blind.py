"""qtsd.safety.blind alone: a cycle with every tank measured and every reading changed (most cycles on noisy
transmitters) makes each tank's anchors written out; they must be those _carry_anchors makes.

The reference is BlindLevels with that cycle through _carry_anchors, as every such cycle went before; both
are fed the same random cycles (blind tanks, stuck ones retracted, readings that repeat) and must hold the
same anchors, bounds and times after each, and give the same rise rates for the blind-time budget."""

from __future__ import annotations

import math
import random

from qtsd.config import Config
from qtsd.safety.blind import BlindLevels
from helpers.blind_reference import all_measured_by_carry

MODEL = Config().model


class Reference(BlindLevels):
    """_all_measured with every cycle's anchors through _carry_anchors."""

    def _all_measured(self, known, prev_known, inflow, dt, run_start) -> None:
        all_measured_by_carry(self, known, prev_known, inflow, dt, run_start)


def _state(b: BlindLevels) -> str:
    return repr((b._anchor, b._run_anchor, b.since_s, b.bound_m, b._pair_m, b._known_m, b._by_height,
                 b._from_upper_m3s, b._inflow_m3))


def test_the_written_out_anchors_of_a_quiet_cycle_are_carry_anchors():
    rng = random.Random(3)
    quiet = 0
    for _ in range(40):
        made = [cls(MODEL.tank_areas_m2, MODEL.gamma_a, MODEL.gamma_b, MODEL.tank_height_m) for cls in (BlindLevels, Reference)]
        levels = [rng.uniform(0.02, 0.18) for _ in range(4)]
        for k in range(150):
            levels = [min(max(h + rng.gauss(0, 0.003), 0.0), 0.2) for h in levels]
            fed = [math.nan if rng.random() < 0.08 else h for h in levels]
            run_start = [rng.random() < 0.9 for _ in range(4)]
            retract = [rng.random() < 0.03 and not run_start[i] for i in range(4)]
            quiet += all(run_start) and not any(retract) and all(h == h for h in fed)
            flows = (rng.uniform(0, 2e-5), rng.uniform(0, 2e-5))
            for b in made:
                b.update(4.0 * k, list(fed), list(run_start), list(retract), flows)
            assert _state(made[0]) == _state(made[1])
            blind = [i for i in range(4) if made[0].bound_m[i] is not None]
            assert [made[0].rise_rate_m_s(i, flows) for i in blind] == [made[1].rise_rate_m_s(i, flows) for i in blind]
    assert quiet > 1000  # the written-out cycle was taken, and often
