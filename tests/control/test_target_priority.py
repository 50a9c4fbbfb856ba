"""controller.target_priority: the lexicographic target when the limits keep h2 and h4 apart (issue 12).

The expected levels come from eq. (5) of the true plant (ERRATA.md: its inverse is linear in
the flows), searched by brute force over the pump flows within eq. (12)'s limits, not from the
controller. The run is `qtsd sim`'s dry run on config/scenarios/priority-h2.toml, noise-free.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.control import OffsetFreeMpc
from qtsd.errors import ConfigError
from qtsd.plant.physics import integrate, steady_state_levels
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "priority-h2.toml"


def scenario(noise_m=0.0):
    s = load_scenario(SCENARIO)
    return s.model_copy(update={"plant": s.plant.model_copy(update={"sensor_noise_std_m": noise_m})})


def closest_h4_with_h2_held(config, plant, h2_m, h4_m):
    """Eq. (5) of the plant, by brute force: of the steady states with h2 = h2_m and both flows within the
    limits (q1 from a2 sqrt(2 g h2) = (1 - ga) q1 + gb q2), the h4 closest to h4_m."""
    lim, g = config.limits, plant.gravity_m_s2
    a2 = plant.outlet_areas_m2[1]
    best = None
    for q2 in np.linspace(lim.flow_min_m3s, lim.flow_max_m3s, 20001):
        q1 = (a2 * math.sqrt(2 * g * h2_m) - plant.gamma_b * q2) / (1 - plant.gamma_a)
        if not lim.flow_min_m3s <= q1 <= lim.flow_max_m3s:
            continue
        h = steady_state_levels((q1, q2), plant)
        if np.any(h > lim.level_max_m) or np.any(h < lim.level_min_m):
            continue
        if best is None or abs(h[3] - h4_m) < abs(best - h4_m):
            best = h[3]
    return best


def test_the_setpoint_is_unreachable_so_one_output_must_give_way():
    s = scenario()
    config = parse_config({})
    plant = config.model.tanks().with_changes(gamma_a=s.plant.gamma_a, gamma_b=s.plant.gamma_b)
    h4 = closest_h4_with_h2_held(config, plant, 0.100, 0.058)
    assert h4 is not None and abs(h4 - 0.058) > 1e-3  # the nearest h4 with h2 held is millimetres off


@pytest.mark.slow
def test_with_h2_first_h2_is_held_and_h4_comes_as_close_as_the_limits_allow():
    s = scenario()
    config = parse_config({"controller": {"target_priority": ["h2", "h4"]}})
    summary = run_scenario(s, config)
    seg = summary.segments[-1]
    assert abs(seg.offset_h2_m) < 1e-4  # the Done-when: within 0.1 mm (signed mean, true level)
    plant = config.model.tanks().with_changes(gamma_a=s.plant.gamma_a, gamma_b=s.plant.gamma_b)
    expected_h4 = closest_h4_with_h2_held(config, plant, 0.100, 0.058)
    assert seg.offset_h4_m + 0.058 == pytest.approx(expected_h4, abs=1e-4)
    assert summary.worst_level_violation_m == 0.0 and summary.worst_flow_violation_m3s == 0.0


def test_without_a_priority_both_give_way():
    """Today's weighted trade-off, for contrast: h2 gives up more than the 0.1 mm a priority holds."""
    seg = run_scenario(scenario(), parse_config({})).segments[-1]
    assert abs(seg.offset_h2_m) > 3e-4 and abs(seg.offset_h4_m) > 1e-3


def test_with_h4_first_h4_is_held():
    seg = run_scenario(scenario(), parse_config({"controller": {"target_priority": ["h4"]}})).segments[-1]
    assert abs(seg.offset_h4_m) < 1e-4
    assert abs(seg.offset_h2_m) > 1e-3


def test_the_record_names_the_output_that_gave_way():
    config = parse_config({"controller": {"target_priority": ["h2", "h4"]}})
    ctl = OffsetFreeMpc(config)
    plant = config.model.tanks().with_changes(gamma_a=0.40, gamma_b=0.35)
    h = np.array([0.12, 0.09, 0.08, 0.07])
    for _ in range(5):
        res = ctl.step(h, (0.0935, 0.0675))  # the operating point: reachable
        h = np.array(integrate(h, res.flows_m3s, plant, 4.0))
    assert res.record().get("target_gave_way") is None
    for _ in range(150):
        res = ctl.step(h, (0.100, 0.058))
        h = np.array(integrate(h, res.flows_m3s, plant, 4.0))
    assert res.target_clipped
    assert res.record()["target_gave_way"] == "h4"
    assert res.target_levels_m[1] == pytest.approx(0.100, abs=1e-6)  # the model's target holds h2 exactly


@pytest.mark.parametrize("priority, why", [(["h2", "h2"], "names an output twice"),
                                           (["h3"], "target_priority.0"),
                                           (["h2", "h4", "h2"], "at most 2")])
def test_a_bad_priority_is_refused_with_its_key(priority, why):
    with pytest.raises(ConfigError, match="target_priority") as e:
        parse_config({"controller": {"target_priority": priority}})
    assert why in str(e.value)
