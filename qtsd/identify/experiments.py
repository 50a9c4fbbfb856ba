"""The identification experiments of Section II.B, as an operator runs them in manual mode.

Each experiment is a plant set-up (a wall taken out, an outlet valve shut,
the tanks filled) and a schedule of manual pump flows, the flows an operator
gives with ``qtsd ctl mode manual --flows A B``. ``plan()`` turns one into a
scenario of the simulated plant plus that schedule, so that the procedure
can be rehearsed in a dry run before it is run on the rig.

The schedules are planned on the configured model (the operator's best
knowledge), not on the simulated truth, and stay clear of overflow for any
split ratio near the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from qtsd.errors import QtsdError

if TYPE_CHECKING:  # names for the annotations only: the parser reads EXPERIMENTS without loading these
    from qtsd.config import Config
    from qtsd.scenario import PlantTruth, Scenario


@dataclass(frozen=True)
class Phase:
    """From ``start_s`` on, the pumps are held at ``flows_m3s`` (0: stopped, driven at 0 V whatever the
    configured zero-flow voltage, so that a pump whose dead zone ends lower gives nothing either)."""

    start_s: float
    flows_m3s: tuple[float, float]


@dataclass(frozen=True)
class Experiment:
    """An identification experiment of Section II.B: the set-up, and the keys it identifies."""

    kind: str
    identifies: str  # the configuration keys it gives
    setup: str  # what the operator does to the rig before starting, in words
    period_s: float | None  # recommended sampling period; None: the configured one


EXPERIMENTS = {
    e.kind: e
    for e in (
        Experiment("drain-a2", "model.outlet_areas_m2[2] (a2), eq. (2)",
                   "take out the common wall of T1 and T2, fill the merged tank, stop both pumps", None),
        Experiment("drain-a4", "model.outlet_areas_m2[4] (a4), eq. (2)",
                   "take out the common wall of T3 and T4, fill the merged tank, stop both pumps", None),
        # h1 - h2 evens out in about 50 s: a 4 s sample gives too few points, so sample at 1 s.
        Experiment("wall-a1", "model.outlet_areas_m2[1] (a1), eq. (3)",
                   "all walls in, outlets open; pump A fills T1, then stops (three times); pump B off", 1.0),
        Experiment("wall-a3", "model.outlet_areas_m2[3] (a3), eq. (3)",
                   "all walls in, outlets open; pump B fills T3, then stops (three times); pump A off", 1.0),
        # The rig holds about 2 litres: one pump per fill gives each step twice the time.
        Experiment("pump-a", "pumps.flow_per_volt_m3s[1] and pumps.zero_flow_voltage_v[1] (pump A)",
                   "empty the rig, shut the outlets of T2 and T4; pump A alone at four flows", 1.0),
        Experiment("pump-b", "pumps.flow_per_volt_m3s[2] and pumps.zero_flow_voltage_v[2] (pump B)",
                   "empty the rig, shut the outlets of T2 and T4; pump B alone at four flows", 1.0),
        Experiment("steady-states", "model.gamma_a and model.gamma_b, from eq. (5)",
                   "all walls in, all outlets open; hold several flow pairs until the levels settle", None),
    )
}

# How long a flow pair is held in the steady-state experiment: the slowest
# time constant of the paper's rig is about 150 s; 1500 s settles a
# 50 mm step to well below the sensor noise.
STEADY_HOLD_S = 1500.0
FILLED_LEVEL_M = 0.18  # where a drain test starts: just below the 0.19 m limit


def _kind(kind: str) -> Experiment:
    try:
        return EXPERIMENTS[kind]
    except KeyError:
        raise QtsdError(f"unknown experiment {kind!r}; one of: {', '.join(EXPERIMENTS)}") from None


def _flow(config: Config, fraction: float) -> float:
    """A flow at ``fraction`` of the way from the lower to the upper flow limit (12)."""
    lim = config.limits
    return lim.flow_min_m3s + fraction * (lim.flow_max_m3s - lim.flow_min_m3s)


def _schedule(config: Config, kind: str) -> tuple[list[Phase], float]:
    """The manual flows over time and the experiment's duration."""
    off = (0.0, 0.0)
    if kind in ("drain-a2", "drain-a4"):
        return [Phase(0.0, off)], 600.0
    if kind in ("wall-a1", "wall-a3"):
        # Three times: the pump fills the upper tank for 240 s (close to its steady state), then
        # stops for 120 s while the upper tank empties into the lower one through the wall.
        q = _flow(config, 0.7)
        burst = (q, 0.0) if kind == "wall-a1" else (0.0, q)
        phases = []
        for k in range(3):
            phases += [Phase(360.0 * k, burst), Phase(360.0 * k + 240.0, off)]
        return phases, 1080.0
    if kind in ("pump-a", "pump-b"):
        # Pumps off for 20 s (the water must stay put: outlets shut), then the pump alone at four
        # flows for 35 s each: the rig fills by about 0.1 m, clear of the top.
        phases, t = [Phase(0.0, off)], 20.0
        for fraction in (0.05, 0.15, 0.85, 0.95):  # two low, two high: the most leverage for q(V)
            q = _flow(config, fraction)
            phases.append(Phase(t, (q, 0.0) if kind == "pump-a" else (0.0, q)))
            t += 35.0
        phases.append(Phase(t, off))
        return phases, t + 10.0
    if kind == "steady-states":
        pairs = [(0.2, 0.2), (0.5, 0.2), (0.2, 0.5), (0.4, 0.4)]
        phases = [Phase(STEADY_HOLD_S * k, (_flow(config, a), _flow(config, b))) for k, (a, b) in enumerate(pairs)]
        return phases, STEADY_HOLD_S * len(pairs)
    raise AssertionError(kind)


def _setup(truth: PlantTruth, kind: str) -> PlantTruth:
    """The scenario's plant truth with the experiment's changes to the rig."""
    a = list(truth.outlet_areas_m2)
    h = list(truth.initial_levels_m)
    changes: dict = {}
    if kind == "drain-a2":
        changes = {"wall_removed_t1_t2": True, "initial_levels_m": [FILLED_LEVEL_M, FILLED_LEVEL_M, h[2], h[3]]}
    elif kind == "drain-a4":
        changes = {"wall_removed_t3_t4": True, "initial_levels_m": [h[0], h[1], FILLED_LEVEL_M, FILLED_LEVEL_M]}
    elif kind in ("wall-a1", "wall-a3"):
        changes = {"initial_levels_m": [0.02] * 4}  # the outlets stay open: see analyse.fit_wall
    elif kind in ("pump-a", "pump-b"):
        a[1] = a[3] = 0.0
        changes = {"outlet_areas_m2": a, "initial_levels_m": [0.02] * 4}
    return truth.model_copy(update=changes)


@dataclass(frozen=True)
class Plan:
    """An experiment as it will run: the rig set up, its phases of pump flows, the sampling period."""

    experiment: Experiment
    scenario: Scenario  # the rig as set up, with the truth of the simulated plant
    phases: list[Phase]
    period_s: float


def plan(kind: str, scenario: Scenario, config: Config, period_s: float | None = None) -> Plan:
    """The dry run of experiment ``kind`` on the plant of ``scenario`` (its events are kept)."""
    experiment = _kind(kind)
    phases, duration_s = _schedule(config, kind)
    period = period_s or experiment.period_s or config.controller.period_s
    rig = scenario.model_copy(update={
        "plant": _setup(scenario.plant, kind),
        "duration_s": duration_s,
        "setpoint": scenario.setpoint[:1],
    })
    return Plan(experiment, rig, phases, period)
