"""Dry-run scenarios: the simulated plant's truth, setpoints over time and events.

A scenario is a TOML file; the built-in default (``DEFAULT_SCENARIO``) is the
paper's Table II experiment and is spelled out in
config/scenarios/paper-table2.toml.

A document like the configuration, and beside it in the layers (docs/developer/layers.md): the runtime
logs its events and the dry run plays it; the simulated driver, below both, reads its plant truth and
events by their fields and ``kind`` alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from qtsd.config import PERIOD_MIN_S, Config, format_validation_error, load_toml
from qtsd.section import OUTPUT_MAX_V, OUTPUT_MIN_V
from qtsd.errors import ConfigError

# A scenario is at most 116 days (1e7 s): longer than any rehearsal, and every time in it fits.
DURATION_MAX_S = 1e7
# A dry run keeps every cycle in memory (about 100 bytes each): 2.5 million cycles is 116 days at 4 s.
MAX_DRY_RUN_CYCLES = 2_500_000

Time = Annotated[float, Field(ge=0, le=DURATION_MAX_S)]
Duration = Annotated[float, Field(gt=0, le=DURATION_MAX_S)]
Hole = Annotated[float, Field(ge=0, le=0.1)]  # m^2; within the tank's own area (checked with the config)
Height = Annotated[float, Field(ge=0, le=10.0)]  # m; within the tank (checked with the config)
Tank = Annotated[int, Field(ge=1, le=4)]
Pump = Annotated[int, Field(ge=1, le=2)]


class Strict(BaseModel):
    """The base of every scenario table: no unknown key, no inf or nan, no text or boolean for a number."""

    # As the configuration: no inf or nan, no string or boolean taken for a number.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class PlantTruth(Strict):
    """What the simulated plant really is; may differ from the controller's model."""

    gamma_a: Annotated[float, Field(ge=0, le=1)] = 0.25
    gamma_b: Annotated[float, Field(ge=0, le=1)] = 0.25
    # 0 is a shut valve (the identification experiments shut the T2 or T4 outlet).
    outlet_areas_m2: Annotated[list[Hole], Field(min_length=4, max_length=4)] = [8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6]
    initial_levels_m: Annotated[list[Height], Field(min_length=4, max_length=4)] = [0.05, 0.03, 0.05, 0.03]
    sensor_noise_std_m: Annotated[float, Field(ge=0, le=1.0)] = 0.0
    # Section II.B: the common wall taken out, the pair is one tank (initial levels even out).
    wall_removed_t1_t2: bool = False
    wall_removed_t3_t4: bool = False
    # The true pump drive (pump A, pump B); None: exactly the configuration's [pumps].
    # Lets a dry run rehearse the pump calibration against a pump the config has wrong.
    pump_flow_per_volt_m3s: Annotated[list[Annotated[float, Field(gt=0, le=1e-3)]],
                                      Field(min_length=2, max_length=2)] | None = None
    pump_zero_flow_voltage_v: Annotated[list[Annotated[float, Field(ge=OUTPUT_MIN_V, le=OUTPUT_MAX_V)]],
                                        Field(min_length=2, max_length=2)] | None = None


class Setpoint(Strict):
    """From ``at_s`` on, the levels of T2 and T4 the controller is asked to hold."""

    at_s: Time
    h2_m: Annotated[float, Field(gt=0, le=10.0)]
    h4_m: Annotated[float, Field(gt=0, le=10.0)]


class OutletArea(Strict):
    """A valve moved: the outlet (or wall hole) of ``tank`` now has ``area_m2``."""

    kind: Literal["outlet_area"]
    at_s: Time
    tank: Tank
    area_m2: Hole


class Leak(Strict):
    """An extra hole of ``area_m2`` from ``tank`` to the reservoir."""

    kind: Literal["leak"]
    at_s: Time
    tank: Tank
    area_m2: Hole


class SensorOpen(Strict):
    """Transmitter wire broken: the channel reads 0 mA for ``duration_s``."""

    kind: Literal["sensor_open"]
    at_s: Time
    channel: Tank
    duration_s: Duration


class SensorStuck(Strict):
    """The transmitter holds its last output for ``duration_s``."""

    kind: Literal["sensor_stuck"]
    at_s: Time
    channel: Tank
    duration_s: Duration


class SensorBias(Strict):
    """The transmitter reads ``bias_m`` too high from ``at_s`` on."""

    kind: Literal["sensor_bias"]
    at_s: Time
    channel: Tank
    bias_m: Annotated[float, Field(ge=-1.0, le=1.0)]


class PumpFail(Strict):
    """The pump delivers no flow for ``duration_s``, whatever it is told."""

    kind: Literal["pump_fail"]
    at_s: Time
    pump: Pump
    duration_s: Duration


class DaqError(Strict):
    """Every read of the DAQ raises for ``duration_s``."""

    kind: Literal["daq_error"]
    at_s: Time
    duration_s: Duration


Event = Annotated[
    Union[OutletArea, Leak, SensorOpen, SensorStuck, SensorBias, PumpFail, DaqError],
    Field(discriminator="kind"),
]


class Scenario(Strict):
    """A dry run's script: its length and seed, the plant's truth, the setpoints and the events."""

    duration_s: Annotated[float, Field(ge=PERIOD_MIN_S, le=DURATION_MAX_S)] = 1500.0
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0  # numpy's generators take a non-negative seed
    plant: PlantTruth = PlantTruth()
    setpoint: Annotated[list[Setpoint], Field(min_length=1, max_length=10_000)] = [
        Setpoint(at_s=0.0, h2_m=0.0935, h4_m=0.0675)
    ]
    event: Annotated[list[Event], Field(max_length=10_000)] = []

    @model_validator(mode="after")
    def _ordered(self):
        times = [s.at_s for s in self.setpoint]
        for a, b in zip(times, times[1:]):
            if b == a:
                raise ValueError(f"two setpoint entries at at_s = {a}: each needs its own time")
        if times != sorted(times):
            raise ValueError("setpoint entries must be in order of at_s")
        if times[0] != 0:
            raise ValueError("the first setpoint must be at_s = 0")
        for s in self.setpoint:
            if s.at_s >= self.duration_s:
                raise ValueError(f"setpoint at_s = {s.at_s} is not before duration_s = {self.duration_s}")
        return self

    def check_fits(self, config: Config, where: str = "scenario") -> None:
        """Raise ConfigError unless the plant truth fits the configured tanks (levels, holes, setpoints)."""
        model = config.model
        top = model.tank_height_m
        for i, h in enumerate(self.plant.initial_levels_m, start=1):
            if h > top:
                raise ConfigError(f"{where}: `plant.initial_levels_m` of T{i} ({h} m) is above the tank top "
                                  f"(model.tank_height_m = {top} m)")
        for s in self.setpoint:
            if max(s.h2_m, s.h4_m) > top:
                raise ConfigError(f"{where}: setpoint at_s = {s.at_s} (h2 {s.h2_m} m, h4 {s.h4_m} m) is above the "
                                  f"tank top (model.tank_height_m = {top} m)")
        holes = [(f"plant.outlet_areas_m2 of T{i}", i, a) for i, a in enumerate(self.plant.outlet_areas_m2, start=1)]
        holes += [(f"event at_s = {e.at_s} ({e.kind})", e.tank, e.area_m2) for e in self.event
                  if isinstance(e, (OutletArea, Leak))]
        for what, tank, area in holes:
            if area >= model.tank_areas_m2[tank - 1]:
                raise ConfigError(f"{where}: {what}: area {area} m2 is not smaller than the tank "
                                  f"(model.tank_areas_m2 = {model.tank_areas_m2[tank - 1]} m2)")

    def dry_run_cycles(self, period_s: float, where: str = "scenario") -> int:
        """How many cycles of ``period_s`` a dry run of this scenario has, or ConfigError."""
        n = int(self.duration_s / period_s + 1e-9)
        if n < 1:
            raise ConfigError(f"{where}: `duration_s` ({self.duration_s:g} s) is shorter than one "
                              f"controller.period_s ({period_s:g} s)")
        if n > MAX_DRY_RUN_CYCLES:
            raise ConfigError(f"{where}: `duration_s` ({self.duration_s:g} s) is {n} cycles of {period_s:g} s, "
                              f"more than the {MAX_DRY_RUN_CYCLES} a dry run holds in memory")
        return n

    def setpoint_at(self, t_s: float) -> Setpoint:
        current = self.setpoint[0]
        for s in self.setpoint:
            if s.at_s <= t_s:
                current = s
        return current

    def segments(self):
        """(start_s, end_s, setpoint) for each setpoint segment."""
        ends = [s.at_s for s in self.setpoint[1:]] + [self.duration_s]
        return [(s.at_s, e, s) for s, e in zip(self.setpoint, ends)]


# The paper's Section IV / Table II: plant gammas 0.40/0.35 against a model at
# 0.25/0.25, starting away from the operating point, the reference moving at 500 s.
DEFAULT_SCENARIO = Scenario(
    duration_s=1500.0,
    seed=1,
    plant=PlantTruth(
        gamma_a=0.40,
        gamma_b=0.35,
        initial_levels_m=[0.06, 0.05, 0.05, 0.04],
        sensor_noise_std_m=0.0005,
    ),
    setpoint=[
        Setpoint(at_s=0.0, h2_m=0.0935, h4_m=0.0675),
        Setpoint(at_s=500.0, h2_m=0.110, h4_m=0.080),
    ],
)


def scenario_key(loc, data: dict) -> list:
    """Pydantic's ``loc`` in a scenario as the key a campaign sets (qtsd.campaign.spec): entries from 1.

    One numbering everywhere: ``setpoint.2`` is the second ``[[setpoint]]`` of the file, and
    ``event.leak.1`` the first ``[[event]]`` of kind leak, in errors as in campaign keys and results.
    From 1 because a TOML file shows no index: its reader counts the tables, first, second.
    """
    loc = list(loc)
    if len(loc) < 2 or not isinstance(loc[1], int) or loc[0] not in ("setpoint", "event"):
        return loc
    if loc[0] == "event" and len(loc) >= 3 and isinstance(loc[2], str):  # (event, i, kind, ...): pydantic's tag
        events = data.get("event") if isinstance(data.get("event"), list) else []
        n = sum(isinstance(e, dict) and e.get("kind") == loc[2] for e in events[: loc[1]]) + 1
        return ["event", loc[2], n, *loc[3:]]
    return [loc[0], loc[1] + 1, *loc[2:]]


def parse_scenario(data: dict, where: str = "scenario") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, where, Scenario, lambda loc: scenario_key(loc, data))) from None


def load_scenario(path: str | Path | None, config: Config | None = None) -> Scenario:
    """The scenario of ``path`` (the built-in default for None); with ``config``, checked to fit its tanks."""
    scenario = DEFAULT_SCENARIO if path is None else parse_scenario(load_toml(path), str(path))
    if config is not None:
        scenario.check_fits(config, str(path) if path is not None else "built-in scenario")
    return scenario
