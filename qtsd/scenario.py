"""Dry-run scenarios: the simulated plant's truth, setpoints over time and events.

A scenario is a TOML file; the built-in default (``DEFAULT_SCENARIO``) is the
paper's Table II experiment and is spelled out in
config/scenarios/paper-table2.toml.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .config import format_validation_error, load_toml
from .errors import ConfigError

NonNeg = Annotated[float, Field(ge=0)]
Positive = Annotated[float, Field(gt=0)]
Tank = Annotated[int, Field(ge=1, le=4)]
Pump = Annotated[int, Field(ge=1, le=2)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PlantTruth(Strict):
    """What the simulated plant really is; may differ from the controller's model."""

    gamma_a: Annotated[float, Field(ge=0, le=1)] = 0.25
    gamma_b: Annotated[float, Field(ge=0, le=1)] = 0.25
    # 0 is a shut valve (the identification experiments shut the T2 or T4 outlet).
    outlet_areas_m2: Annotated[list[NonNeg], Field(min_length=4, max_length=4)] = [8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6]
    initial_levels_m: Annotated[list[NonNeg], Field(min_length=4, max_length=4)] = [0.05, 0.03, 0.05, 0.03]
    sensor_noise_std_m: NonNeg = 0.0
    # Section II.B: the common wall taken out, the pair is one tank (initial levels even out).
    wall_removed_t1_t2: bool = False
    wall_removed_t3_t4: bool = False
    # The true pump drive (pump A, pump B); None: exactly the configuration's [pumps].
    # Lets a dry run rehearse the pump calibration against a pump the config has wrong.
    pump_flow_per_volt_m3s: Annotated[list[Positive], Field(min_length=2, max_length=2)] | None = None
    pump_zero_flow_voltage_v: Annotated[list[float], Field(min_length=2, max_length=2)] | None = None


class Setpoint(Strict):
    at_s: NonNeg
    h2_m: Positive
    h4_m: Positive


class OutletArea(Strict):
    """A valve moved: the outlet (or wall hole) of ``tank`` now has ``area_m2``."""

    kind: Literal["outlet_area"]
    at_s: NonNeg
    tank: Tank
    area_m2: NonNeg


class Leak(Strict):
    """An extra hole of ``area_m2`` from ``tank`` to the reservoir."""

    kind: Literal["leak"]
    at_s: NonNeg
    tank: Tank
    area_m2: NonNeg


class SensorOpen(Strict):
    """Transmitter wire broken: the channel reads 0 mA for ``duration_s``."""

    kind: Literal["sensor_open"]
    at_s: NonNeg
    channel: Tank
    duration_s: Positive


class SensorStuck(Strict):
    """The transmitter holds its last output for ``duration_s``."""

    kind: Literal["sensor_stuck"]
    at_s: NonNeg
    channel: Tank
    duration_s: Positive


class SensorBias(Strict):
    """The transmitter reads ``bias_m`` too high from ``at_s`` on."""

    kind: Literal["sensor_bias"]
    at_s: NonNeg
    channel: Tank
    bias_m: float


class PumpFail(Strict):
    """The pump delivers no flow for ``duration_s``, whatever it is told."""

    kind: Literal["pump_fail"]
    at_s: NonNeg
    pump: Pump
    duration_s: Positive


class DaqError(Strict):
    """Every read of the DAQ raises for ``duration_s``."""

    kind: Literal["daq_error"]
    at_s: NonNeg
    duration_s: Positive


Event = Annotated[
    Union[OutletArea, Leak, SensorOpen, SensorStuck, SensorBias, PumpFail, DaqError],
    Field(discriminator="kind"),
]


class Scenario(Strict):
    duration_s: Positive = 1500.0
    seed: int = 0
    plant: PlantTruth = PlantTruth()
    setpoint: Annotated[list[Setpoint], Field(min_length=1)] = [Setpoint(at_s=0.0, h2_m=0.0935, h4_m=0.0675)]
    event: list[Event] = []

    @model_validator(mode="after")
    def _ordered(self):
        times = [s.at_s for s in self.setpoint]
        if times != sorted(times):
            raise ValueError("setpoint entries must be in order of at_s")
        if times[0] != 0:
            raise ValueError("the first setpoint must be at_s = 0")
        for s in self.setpoint:
            if s.at_s >= self.duration_s:
                raise ValueError(f"setpoint at_s = {s.at_s} is not before duration_s = {self.duration_s}")
        return self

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


def parse_scenario(data: dict, where: str = "scenario") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, where)) from None


def load_scenario(path: str | Path | None) -> Scenario:
    if path is None:
        return DEFAULT_SCENARIO
    return parse_scenario(load_toml(path), str(path))
