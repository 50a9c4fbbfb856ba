"""plain_rates, eq. (1) at one point written out for the usual plant, gives level_rates' floats to the bit:
on the rig's and the Table II plant's parameters, at random levels and flows, on both sides and inside the
laminar band of every orifice (coupled levels that meet, T2 and T4 running empty), below the floor, and at
NaN and infinite levels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.plant.physics import LAMINAR_BAND_M, level_rates, plain_rates

TANKS = {"model": parse_config({}).model.tanks(),
         "table2 truth": parse_config({}).model.tanks().with_changes(gamma_a=0.40, gamma_b=0.35)}


def _points(rng, n: int = 4000):
    band = LAMINAR_BAND_M
    for _ in range(n):
        h = rng.uniform(-0.01, 0.25, 4)
        kind = rng.integers(4)
        if kind == 1:  # coupled levels within or about the laminar band
            h[0] = h[1] + rng.uniform(-3, 3) * band
            h[2] = h[3] + rng.uniform(-3, 3) * band
        elif kind == 2:  # T2, T4 near empty
            h[1], h[3] = rng.uniform(-2, 2, 2) * band
        yield tuple(h.tolist()), tuple(rng.uniform(0.0, 4e-5, 2).tolist())
    for odd in (math.nan, math.inf, -math.inf, 0.0, -0.0, band, -band):
        for i in range(4):
            h = [0.1, 0.08, 0.09, 0.07]
            h[i] = odd
            yield tuple(h), (1e-5, 2e-5)


@pytest.mark.parametrize("name", TANKS)
def test_plain_rates_are_level_rates(name):
    p, rng = TANKS[name], np.random.default_rng(5)
    differ = [(h, q) for h, q in _points(rng)
              if repr(plain_rates(*h, *q, p)) != repr(level_rates(q, p)(*h))]
    assert not differ, f"{len(differ)} points differ, the first (levels, flows): {differ[0]}"
