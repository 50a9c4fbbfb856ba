"""The configuration file: TOML validated by pydantic, SI units with the unit in each key.

Every default is the paper's rig and tuning (Table I, eq. (12), 4 s period),
so an empty file is a valid configuration of the simulated paper plant.
Errors become one ``ConfigError`` naming the key, the value and the rule.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import ConfigError
from .physics import TankParameters

Positive = Annotated[float, Field(gt=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]
Four = Annotated[list[Positive], Field(min_length=4, max_length=4)]
Two = Annotated[list[Positive], Field(min_length=2, max_length=2)]


class Section(BaseModel):
    # inf and nan are valid TOML floats but never a valid plant number
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ModelSection(Section):
    """The controller's model of the plant (Table I), and where it is linearised."""

    tank_areas_m2: Four = [0.0033] * 4
    outlet_areas_m2: Four = [8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6]
    gamma_a: Fraction = 0.25
    gamma_b: Fraction = 0.25
    gravity_m_s2: Positive = 9.8
    tank_height_m: Positive = 0.20
    # Linearisation point: the pump flows of eq. (10); the levels follow from (5).
    operating_flows_m3s: Two = [8.33e-6, 7.5e-6]

    def tanks(self) -> TankParameters:
        return TankParameters(
            tank_areas_m2=tuple(self.tank_areas_m2),
            outlet_areas_m2=tuple(self.outlet_areas_m2),
            gamma_a=self.gamma_a,
            gamma_b=self.gamma_b,
            gravity_m_s2=self.gravity_m_s2,
            tank_height_m=self.tank_height_m,
        )


class LimitsSection(Section):
    """Eq. (12): levels are soft limits of the MPC, flows are hard."""

    level_min_m: Annotated[float, Field(ge=0)] = 0.02
    level_max_m: Positive = 0.19
    flow_min_m3s: Annotated[float, Field(ge=0)] = 4.15e-6
    flow_max_m3s: Positive = 13.85e-6

    @model_validator(mode="after")
    def _ordered(self):
        if self.level_min_m >= self.level_max_m:
            raise ValueError(f"level_min_m ({self.level_min_m}) must be below level_max_m ({self.level_max_m})")
        if self.flow_min_m3s >= self.flow_max_m3s:
            raise ValueError(f"flow_min_m3s ({self.flow_min_m3s}) must be below flow_max_m3s ({self.flow_max_m3s})")
        return self


class ControllerSection(Section):
    """Which controller runs, how often, and its weights.

    Weights are given by Bryson's rule: a level error of ``level_error_scale_m``
    costs as much as a flow deviation of ``flow_scale_m3s`` from the target or
    a change of ``flow_change_scale_m3s`` between two cycles. The LQR uses
    the same level and flow weights.
    """

    kind: Literal["mpc", "lqr"] = "mpc"
    period_s: Positive = 4.0
    horizon: Annotated[int, Field(ge=1, le=200)] = 30  # prediction horizon N, in periods
    control_horizon: Annotated[int, Field(ge=1, le=200)] = 8  # free moves; the input is held after them
    level_error_scale_m: Four = [0.01, 0.002, 0.01, 0.002]
    flow_scale_m3s: Positive = 2e-6
    flow_change_scale_m3s: Positive = 2e-6
    # Exact-penalty weight on the worst predicted level-limit violation,
    # as cost per metre of violation; large enough that the limits hold
    # whenever the QP can hold them.
    level_limit_penalty_per_m: Positive = 1e7
    solver_max_iter: Annotated[int, Field(ge=5, le=1000)] = 100


class ObserverSection(Section):
    """Observer (14)-(15) on the augmented model (13).

    ``kalman``: steady-state Kalman filter from the noise levels below.
    ``poles``: pole placement at ``poles`` (8 real values inside the unit circle).
    """

    design: Literal["kalman", "poles"] = "kalman"
    process_noise_std_m: Positive = 2e-4
    disturbance_noise_std_m: Positive = 1e-4
    measurement_noise_std_m: Positive = 1e-3
    poles: list[float] | None = None
    # B_d of (13), 4 x n_d; identity by default (n_d = p = 4).
    disturbance_matrix: list[list[float]] = Field(
        default_factory=lambda: [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)]
    )

    @model_validator(mode="after")
    def _shapes(self):
        widths = {len(r) for r in self.disturbance_matrix}
        if len(self.disturbance_matrix) != 4 or len(widths) != 1 or 0 in widths:
            raise ValueError("disturbance_matrix must have 4 non-empty rows of equal length")
        if self.design == "poles":
            if self.poles is None:
                raise ValueError("design = 'poles' needs poles = [... 8 values ...]")
            n = 4 + len(self.disturbance_matrix[0])
            if len(self.poles) != n:
                raise ValueError(f"poles must have {n} entries (states + disturbances), got {len(self.poles)}")
        return self


class SensorsSection(Section):
    """Pressure transmitters: 4-20 mA across a shunt, two-point calibration per channel."""

    shunt_resistance_ohm: Positive = 220.0
    level_at_4ma_m: Annotated[list[float], Field(min_length=4, max_length=4)] = [0.0] * 4
    level_at_20ma_m: Four = [0.25] * 4


class PumpsSection(Section):
    """Pump drive: flow = flow_per_volt * (V - zero_flow_voltage) above the dead zone."""

    zero_flow_voltage_v: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.5, 0.5]
    flow_per_volt_m3s: Two = [4.0e-6, 4.0e-6]
    output_min_v: float = 0.0
    output_max_v: float = 5.0


class DriverSection(Section):
    kind: Literal["sim"] = "sim"
    # ADC of the simulated DAQ (the USB-4716: 16 bit over 0-5 V at the gain used).
    adc_bits: Annotated[int, Field(ge=8, le=24)] = 16
    adc_range_v: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 5.0]


class RecorderSection(Section):
    """The daemon's flight recorder: a directory of MCAP files, one run per subdirectory.

    A new file every ``rotate_interval_s`` or when a file passes
    ``rotate_size_bytes``; files older than ``retain_age_s`` are deleted, and
    the oldest go first while all of them together exceed ``retain_total_bytes``.
    ``fsync`` makes each cycle survive a power cut as well as a killed process.
    ``compact`` rewrites each closed file with large chunks (about half the size).
    """

    directory: str = "/var/lib/qtsd/logs"
    rotate_interval_s: Positive = 3600.0
    rotate_size_bytes: Annotated[int, Field(ge=64 * 1024)] = 64 * 1024 * 1024
    retain_age_s: Positive = 30 * 86400.0
    retain_total_bytes: Annotated[int, Field(ge=1024 * 1024)] = 2 * 1024**3
    fsync: bool = True
    compact: bool = True

    @model_validator(mode="after")
    def _budget_holds_a_file(self):
        if self.retain_total_bytes < 2 * self.rotate_size_bytes:
            raise ValueError(f"retain_total_bytes ({self.retain_total_bytes}) must hold at least two files of "
                             f"rotate_size_bytes ({self.rotate_size_bytes})")
        return self


class Config(Section):
    model: ModelSection = ModelSection()
    limits: LimitsSection = LimitsSection()
    controller: ControllerSection = ControllerSection()
    observer: ObserverSection = ObserverSection()
    sensors: SensorsSection = SensorsSection()
    pumps: PumpsSection = PumpsSection()
    driver: DriverSection = DriverSection()
    recorder: RecorderSection = RecorderSection()

    @model_validator(mode="after")
    def _limits_inside_tanks(self):
        if self.limits.level_max_m >= self.model.tank_height_m:
            raise ValueError(
                f"limits.level_max_m ({self.limits.level_max_m}) must be below model.tank_height_m "
                f"({self.model.tank_height_m}): the tanks overflow there"
            )
        return self


def format_validation_error(err: ValidationError, where: str) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            lines.append(f"{where}: unknown key `{key}`")
        elif e["type"] == "missing":
            lines.append(f"{where}: missing key `{key}`")
        else:
            lines.append(f"{where}: `{key}` = {e['input']!r}: {msg}")
    return "\n".join(lines)


def load_toml(path: str | Path) -> dict:
    """Read a TOML file or raise ConfigError naming the file and the fault."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read: {e}") from None


def parse_config(data: dict, where: str = "configuration") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, where)) from None


def load_config(path: str | Path | None) -> Config:
    """The validated configuration of ``path``, or the built-in defaults for None."""
    if path is None:
        return Config()
    return parse_config(load_toml(path), str(path))
