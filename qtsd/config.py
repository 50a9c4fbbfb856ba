"""The configuration file: TOML validated by pydantic, SI units with the unit in each key.

Every default is the paper's rig and tuning (Table I, eq. (12), 4 s period),
so an empty file is a valid configuration of the simulated paper plant.
Errors become one ``ConfigError`` naming the key, the value and the rule.
"""

from __future__ import annotations

import os
import re
import stat
import tomllib
from pathlib import Path
from typing import Annotated, Literal, Union, get_args

from pydantic import BaseModel, Discriminator, Field, Tag, ValidationError, model_validator

from drivers import driver_kinds, driver_section

from qtsd import DEFAULT_SOCKET_PATH
from qtsd.errors import ConfigError, did_you_mean
from qtsd.plant.physics import TankParameters, setpoint_feasible
from qtsd.plant.signals import flow_for_volts
from qtsd.section import Section, Volts

NE43_MIN_MA, NE43_MAX_MA = 3.8, 20.5  # the measuring range of a 4-20 mA loop (NAMUR NE43)

# Limits on the file itself, checked before it is parsed: no shipped file comes near them, and
# they keep a hostile or mistaken file (a log, a 35 MB array) from costing seconds and gigabytes.
MAX_FILE_BYTES = 256 * 1024  # the shipped files are under 4 KiB
MAX_NESTING = 16  # arrays and inline tables inside one another (the deepest key needs 2)
MAX_PROBLEMS_SHOWN = 3

# Physical bounds. Each keeps a number where the plant can be and where the numerics
# (Bryson weights 1/scale^2, the exact discretisation, the Kalman DARE) stay finite.
PERIOD_MIN_S, PERIOD_MAX_S = 0.1, 3600.0
STALL_MIN_S = 0.05  # a hardware cycle's read and write alone take milliseconds (`qtsd bench --drivers`)
FLOW_MAX_M3S = 1e-3  # 1 l/s: far above any laboratory pump
LEVEL_MAX_M = 10.0  # a tank height or calibration span beyond this is not a laboratory tank

Fraction = Annotated[float, Field(ge=0, le=1)]
Area = Annotated[float, Field(ge=1e-5, le=1.0)]  # a tank cross-section, m^2
Hole = Annotated[float, Field(ge=1e-9, le=0.1)]  # an outlet or wall hole, m^2
Flow = Annotated[float, Field(gt=0, le=FLOW_MAX_M3S)]
Level = Annotated[float, Field(ge=0, le=LEVEL_MAX_M)]
Noise = Annotated[float, Field(ge=1e-7, le=1.0)]  # a standard deviation in m per period
FlowScale = Annotated[float, Field(ge=1e-9, le=FLOW_MAX_M3S)]
Seconds = Annotated[float, Field(ge=0.001, le=86400.0)]


class ModelSection(Section):
    """The controller's model of the plant (Table I), and where it is linearised."""

    tank_areas_m2: Annotated[list[Area], Field(min_length=4, max_length=4)] = [0.0033] * 4
    outlet_areas_m2: Annotated[list[Hole], Field(min_length=4, max_length=4)] = [8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6]
    gamma_a: Fraction = 0.25
    gamma_b: Fraction = 0.25
    gravity_m_s2: Annotated[float, Field(ge=1.0, le=30.0)] = 9.8
    tank_height_m: Annotated[float, Field(gt=0, le=LEVEL_MAX_M)] = 0.20
    # Linearisation point: the pump flows of eq. (10); the levels follow from (5).
    operating_flows_m3s: Annotated[list[Flow], Field(min_length=2, max_length=2)] = [8.33e-6, 7.5e-6]
    # "fixed": the MPC's model stays linearised there. "target": successive linearisation, re-linearised
    # at the target's steady state whenever that lies more than relinearise_threshold_m (any tank) away.
    linearisation: Literal["fixed", "target"] = "fixed"
    relinearise_threshold_m: Annotated[float, Field(ge=1e-4, le=1.0)] = 0.005
    # "off": the split ratios are the configuration's. "advise": the MPC estimates gamma_a, gamma_b and the
    # outlets a2, a4 online (qtsd/control/adaptation.py), logs the estimate and an event when its advice changes.
    # "adopt": and switches its model to a confident estimate, at most once per adaptation_period_s.
    adaptation: Literal["off", "advise", "adopt"] = "off"
    adaptation_period_s: Annotated[float, Field(ge=60.0, le=86400.0)] = 300.0

    @model_validator(mode="after")
    def _holes_smaller_than_tanks(self):
        for i, (hole, area) in enumerate(zip(self.outlet_areas_m2, self.tank_areas_m2), start=1):
            if hole >= area:
                raise ValueError(f"outlet_areas_m2 of T{i} ({hole}) must be smaller than its tank_areas_m2 ({area})")
        return self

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

    level_min_m: Level = 0.02
    level_max_m: Annotated[float, Field(gt=0, le=LEVEL_MAX_M)] = 0.19
    flow_min_m3s: Annotated[float, Field(ge=0, le=FLOW_MAX_M3S)] = 4.15e-6
    flow_max_m3s: Flow = 13.85e-6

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
    period_s: Annotated[float, Field(ge=PERIOD_MIN_S, le=PERIOD_MAX_S)] = 4.0
    horizon: Annotated[int, Field(ge=1, le=200)] = 30  # prediction horizon N, in periods
    control_horizon: Annotated[int, Field(ge=1, le=200)] = 8  # free moves; the input is held after them
    level_error_scale_m: Annotated[list[Annotated[float, Field(ge=1e-5, le=1.0)]],
                                   Field(min_length=4, max_length=4)] = [0.01, 0.002, 0.01, 0.002]
    flow_scale_m3s: FlowScale = 2e-6
    flow_change_scale_m3s: FlowScale = 2e-6
    # Exact-penalty weight on the worst predicted level-limit violation,
    # as cost per metre of violation; large enough that the limits hold
    # whenever the QP can hold them.
    level_limit_penalty_per_m: Annotated[float, Field(ge=1.0, le=1e12)] = 1e7
    solver_max_iter: Annotated[int, Field(ge=5, le=1000)] = 100
    # When the limits keep both h2 and h4 from their setpoints: the first named is held as
    # close as the limits allow, the other gives way ([]: traded by the weights above).
    target_priority: Annotated[list[Literal["h2", "h4"]], Field(max_length=2)] = []

    @model_validator(mode="after")
    def _free_moves_within_horizon(self):
        if self.control_horizon > self.horizon:
            raise ValueError(f"control_horizon ({self.control_horizon}) must not exceed horizon ({self.horizon})")
        if len(set(self.target_priority)) != len(self.target_priority):
            raise ValueError(f"target_priority {self.target_priority} names an output twice")
        return self


DisturbanceMatrix = Annotated[
    list[Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(max_length=8)]], Field(max_length=8)
]
DISTURBANCE_MODELS = ("state", "input", "output", "mixed")


def _identity(n: int) -> list[list[float]]:
    return [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]


class ObserverSection(Section):
    """Observer (14)-(15) on the augmented model (13), with its disturbance model.

    ``kalman``: steady-state Kalman filter from the noise levels below.
    ``poles``: pole placement at ``poles`` (4 + n_d real values inside the unit circle).

    ``disturbance_model`` (x+ = A x + B u + B_d d, y = C x + C_d d):
    ``state``: B_d = ``disturbance_matrix`` (identity by default, the paper's), C_d = 0;
    ``input``: B_d = B (a disturbance on each pump's flow), C_d = 0, n_d = 2;
    ``output``: B_d = 0, C_d = I (a disturbance on each measured level), n_d = 4;
    ``mixed``: B_d = ``disturbance_matrix`` and C_d = ``output_disturbance_matrix``, both given.
    """

    design: Literal["kalman", "poles"] = "kalman"
    process_noise_std_m: Noise = 2e-4
    disturbance_noise_std_m: Noise = 1e-4
    measurement_noise_std_m: Noise = 1e-3
    poles: Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(max_length=16)] | None = None
    disturbance_model: Literal["state", "input", "output", "mixed"] = "state"
    # B_d of (13), 4 x n_d (state: identity when not given, n_d = p = 4; mixed: required). The default
    # stays the identity itself, so that a configuration recorded before 0.2 equals today's default.
    disturbance_matrix: DisturbanceMatrix | None = Field(default_factory=lambda: _identity(4))
    # C_d, 4 x n_d: only with disturbance_model = "mixed" (required there).
    output_disturbance_matrix: DisturbanceMatrix | None = None

    @model_validator(mode="after")
    def _shapes(self):
        kind = self.disturbance_model
        given = "disturbance_matrix" in self.model_fields_set and self.disturbance_matrix is not None
        # A recorded configuration (model_dump, a log's metadata, a campaign's run file) carries the
        # default identity with every model: for input and output that is no matrix given.
        if kind in ("input", "output") and given and self.disturbance_matrix == _identity(4):
            given = False
        if kind in ("input", "output") and given:
            raise ValueError(f"disturbance_matrix is for disturbance_model = 'state' or 'mixed', not {kind!r}")
        if kind != "mixed" and self.output_disturbance_matrix is not None:
            raise ValueError(f"output_disturbance_matrix is for disturbance_model = 'mixed', not {kind!r}")
        if kind == "mixed" and (not given or self.output_disturbance_matrix is None):
            raise ValueError("disturbance_model = 'mixed' needs disturbance_matrix and output_disturbance_matrix")
        for name in ("disturbance_matrix", "output_disturbance_matrix"):
            matrix = getattr(self, name)
            if matrix is None:
                continue
            widths = {len(r) for r in matrix}
            if len(matrix) != 4 or len(widths) != 1 or 0 in widths:
                raise ValueError(f"{name} must have 4 non-empty rows of equal length")
        if kind == "mixed" and len(self.disturbance_matrix[0]) != len(self.output_disturbance_matrix[0]):
            raise ValueError(
                f"disturbance_matrix has {len(self.disturbance_matrix[0])} columns and output_disturbance_matrix "
                f"{len(self.output_disturbance_matrix[0])}: both must have n_d columns"
            )
        if self.design == "poles":
            if self.poles is None:
                raise ValueError("design = 'poles' needs poles = [... 4 + n_d values ...]")
            n = 4 + self.n_disturbances
            if len(self.poles) != n:
                raise ValueError(f"poles must have {n} entries (states + disturbances), got {len(self.poles)}")
        return self

    @property
    def n_disturbances(self) -> int:
        if self.disturbance_model == "input":
            return 2
        if self.disturbance_model == "output" or self.disturbance_matrix is None:
            return 4
        return len(self.disturbance_matrix[0])


class SensorsSection(Section):
    """Pressure transmitters: 4-20 mA across a shunt, a calibration per channel.

    The two-point zero/span is the default. A channel with a non-empty
    ``level_polynomial_ma_to_m`` entry uses that fitted polynomial instead:
    level in m = c0 + c1*I + c2*I^2 + ... with I the loop current in mA.
    """

    shunt_resistance_ohm: Annotated[float, Field(ge=1.0, le=10000.0)] = 220.0
    level_at_4ma_m: Annotated[list[Annotated[float, Field(ge=-LEVEL_MAX_M, le=LEVEL_MAX_M)]],
                              Field(min_length=4, max_length=4)] = [0.0] * 4
    level_at_20ma_m: Annotated[list[Annotated[float, Field(ge=-LEVEL_MAX_M, le=LEVEL_MAX_M)]],
                               Field(min_length=4, max_length=4)] = [0.25] * 4
    # At most degree 7: a fit of a transmitter needs a few terms, and 20.5**301 overflows a double.
    level_polynomial_ma_to_m: Annotated[
        list[Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(max_length=8)]],
        Field(min_length=4, max_length=4),
    ] = [[], [], [], []]

    @model_validator(mode="after")
    def _monotone_polynomials(self):
        for ch, (lo, hi) in enumerate(zip(self.level_at_4ma_m, self.level_at_20ma_m), start=1):
            if hi <= lo:
                raise ValueError(f"channel {ch}: level_at_20ma_m ({hi}) must be above level_at_4ma_m ({lo}): "
                                 "a level must rise with the loop current")
        for ch, coeffs in enumerate(self.level_polynomial_ma_to_m, start=1):
            if not coeffs:
                continue
            if len(coeffs) < 2:
                raise ValueError(f"level_polynomial_ma_to_m of channel {ch} needs at least 2 coefficients (c0, c1)")
            # The NE43 clamp and the observer assume a level that rises with the current.
            grid = [NE43_MIN_MA + (NE43_MAX_MA - NE43_MIN_MA) * k / 200 for k in range(201)]
            levels = [sum(c * i**p for p, c in enumerate(coeffs)) for i in grid]
            if any(b <= a for a, b in zip(levels, levels[1:])):
                raise ValueError(
                    f"level_polynomial_ma_to_m of channel {ch} is not increasing over "
                    f"{NE43_MIN_MA}-{NE43_MAX_MA} mA: a level must rise with the loop current"
                )
        return self


class PumpsSection(Section):
    """Pump drive: flow = flow_per_volt * (V - zero_flow_voltage) above the dead zone.

    A pump with a non-empty measured table (``flow_table_v`` and
    ``flow_table_m3s``, same length, volts increasing) uses piecewise-linear
    interpolation of the table instead; flows may stay at 0 over the dead
    zone at the start and must rise strictly after it, so the table inverts.
    """

    zero_flow_voltage_v: Annotated[list[Volts], Field(min_length=2, max_length=2)] = [0.5, 0.5]
    flow_per_volt_m3s: Annotated[list[Flow], Field(min_length=2, max_length=2)] = [4.0e-6, 4.0e-6]
    output_min_v: Volts = 0.0
    output_max_v: Volts = 5.0
    flow_table_v: Annotated[list[Annotated[list[Volts], Field(max_length=256)]],
                            Field(min_length=2, max_length=2)] = [[], []]
    flow_table_m3s: Annotated[list[Annotated[list[Annotated[float, Field(ge=0, le=FLOW_MAX_M3S)]],
                                             Field(max_length=256)]],
                              Field(min_length=2, max_length=2)] = [[], []]

    @model_validator(mode="after")
    def _monotone_tables(self):
        if self.output_min_v >= self.output_max_v:
            raise ValueError(f"output_min_v ({self.output_min_v}) must be below output_max_v ({self.output_max_v})")
        for pump, (vs, qs) in enumerate(zip(self.flow_table_v, self.flow_table_m3s), start=1):
            if not vs and not qs:
                continue
            if len(vs) != len(qs) or len(vs) < 2:
                raise ValueError(
                    f"pump {pump}: flow_table_v and flow_table_m3s need the same number of points, at least 2 "
                    f"(got {len(vs)} and {len(qs)})"
                )
            if any(b <= a for a, b in zip(vs, vs[1:])):
                raise ValueError(f"pump {pump}: flow_table_v must be strictly increasing, got {vs}")
            running = [q for q in qs if q > 0.0]
            dead = qs[: len(qs) - len(running)]
            if any(q != 0.0 for q in dead) or any(b <= a for a, b in zip(running, running[1:])) or not running:
                raise ValueError(
                    f"pump {pump}: flow_table_m3s must be 0 over the dead zone and then strictly increasing, got {qs}"
                )
        return self


class SafetySection(Section):
    """The safety layer's rules: it runs after the controller and decides what reaches the pumps.

    Levels per tank T1..T4. A level at or above ``trip_level_m`` stops every
    pump that feeds that tank (directly, or through the tank that drains into
    it) and latches until an operator resets it below ``trip_level_m -
    trip_deadband_m``. Alarms warn and do not act.
    """

    trip_level_m: Annotated[list[Level], Field(min_length=4, max_length=4)] = [0.195] * 4
    trip_deadband_m: Annotated[float, Field(gt=0, le=1.0)] = 0.01
    high_alarm_m: Annotated[list[Level], Field(min_length=4, max_length=4)] = [0.19] * 4
    low_alarm_m: Annotated[list[Level], Field(min_length=4, max_length=4)] = [0.015] * 4
    alarm_deadband_m: Annotated[float, Field(gt=0, le=1.0)] = 0.002
    # Per pump: 0 stops it, anything else is a fixed flow within the flow limits.
    safe_flows_m3s: Annotated[list[Annotated[float, Field(ge=0, le=FLOW_MAX_M3S)]],
                              Field(min_length=2, max_length=2)] = [0.0, 0.0]
    # A reading further than this from eq. (1)'s one-period prediction (plus the learnt
    # trend) moved faster than the tank can: held back as implausible.
    level_jump_margin_m: Annotated[float, Field(gt=0, le=1.0)] = 0.005
    stuck_cycles: Annotated[int, Field(ge=2, le=1_000_000)] = 15  # identical raw readings in a row = a stuck sensor
    divergence_m: Annotated[float, Field(gt=0, le=1.0)] = 0.02  # |estimate - measurement| beyond this ...
    divergence_cycles: Annotated[int, Field(ge=1, le=1_000_000)] = 5  # ... this many cycles reinitialises the estimator
    solver_fallback_cycles: Annotated[int, Field(ge=1, le=1_000_000)] = 8  # fallbacks in a row before the safe state
    # A cycle slower than this writes the safe state (default: one period); at most one period.
    stall_s: Annotated[float, Field(ge=STALL_MIN_S, le=PERIOD_MAX_S)] | None = None
    reopen_backoff_s: Annotated[list[Annotated[float, Field(ge=0.01, le=3600.0)]],
                                Field(min_length=2, max_length=2)] = [1.0, 30.0]  # first, max

    @model_validator(mode="after")
    def _ordered(self):
        for i in range(4):
            if not self.low_alarm_m[i] < self.high_alarm_m[i] <= self.trip_level_m[i]:
                raise ValueError(
                    f"tank T{i + 1}: need low_alarm_m < high_alarm_m <= trip_level_m, got "
                    f"{self.low_alarm_m[i]}, {self.high_alarm_m[i]}, {self.trip_level_m[i]}"
                )
        if self.reopen_backoff_s[0] > self.reopen_backoff_s[1]:
            raise ValueError("reopen_backoff_s = [first, max] needs first <= max")
        return self


class ServiceSection(Section):
    """The daemon: its control socket and what it starts with."""

    socket_path: str = DEFAULT_SOCKET_PATH
    socket_mode: Annotated[str, Field(pattern=r"^0?[0-7]{3}$")] = "0660"  # octal file permissions
    socket_group: str | None = None  # chgrp the socket to this group (e.g. "qtsd-operators")
    max_request_bytes: Annotated[int, Field(ge=64, le=1 << 20)] = 4096
    max_clients: Annotated[int, Field(ge=1, le=256)] = 16
    client_idle_s: Seconds = 30.0  # a client silent this long is disconnected
    # h2, h4; a feasible steady state, by the rule the socket's `setpoint` command applies
    initial_setpoint_m: Annotated[list[Level], Field(min_length=2, max_length=2)] | None = None
    log_every_cycle: bool = False  # one service-log line per cycle (else one per event)
    # SCHED_FIFO priority for the loop (1-99), so a busy machine cannot delay a cycle; needs
    # CAP_SYS_NICE (the unit file sets the policy itself instead). None: the normal scheduler.
    realtime_priority: Annotated[int, Field(ge=1, le=99)] | None = None


class RecorderSection(Section):
    """The daemon's flight recorder: a directory of MCAP files, one run per subdirectory.

    A new file every ``rotate_interval_s`` or when a file passes
    ``rotate_size_bytes``; files older than ``retain_age_s`` are deleted, and
    the oldest go first while all of them together exceed ``retain_total_bytes``.
    ``fsync``: fsync(2) of the file after every cycle and of the directory once a file is made, so a
    committed cycle is on the storage device (a power cut loses at most the cycle in progress, if the
    device keeps what it acknowledged), not only in the page cache that survives a killed process.
    ``compact`` rewrites each closed file with large chunks (about a quarter of the size).
    ``detail`` also logs the cycle's detail fields (the whole plan) on /qtsd/cycle/detail.
    """

    directory: str = "/var/lib/qtsd/logs"
    rotate_interval_s: Annotated[float, Field(ge=1.0, le=366 * 86400.0)] = 3600.0
    rotate_size_bytes: Annotated[int, Field(ge=64 * 1024, le=1 << 40)] = 64 * 1024 * 1024
    retain_age_s: Annotated[float, Field(ge=1.0, le=100 * 366 * 86400.0)] = 30 * 86400.0
    retain_total_bytes: Annotated[int, Field(ge=1024 * 1024, le=1 << 50)] = 2 * 1024**3
    fsync: bool = True
    compact: bool = True
    detail: bool = False

    @model_validator(mode="after")
    def _budget_holds_a_file(self):
        if self.retain_total_bytes < 2 * self.rotate_size_bytes:
            raise ValueError(f"retain_total_bytes ({self.retain_total_bytes}) must hold at least two files of "
                             f"rotate_size_bytes ({self.rotate_size_bytes})")
        return self


# The [driver] table: one section per registered driver, each in its own module (drivers.REGISTRY).
DRIVER_KINDS = driver_kinds()
DriverSection = SimDriverSection = driver_section("sim")  # the default: a file without [driver] runs the simulated DAQ


def _driver_kind(value) -> str:
    # A [driver] table without `kind` is the simulated DAQ, as it always was.
    if isinstance(value, dict):
        return value.get("kind", "sim")
    return getattr(value, "kind", "sim")


AnyDriverSection = Annotated[
    Union[tuple(Annotated[driver_section(kind), Tag(kind)] for kind in DRIVER_KINDS)],
    Discriminator(_driver_kind),
]


class Config(Section):
    """The whole configuration of one rig: its sections, checked one by one and against each other."""

    model: ModelSection = ModelSection()
    limits: LimitsSection = LimitsSection()
    controller: ControllerSection = ControllerSection()
    observer: ObserverSection = ObserverSection()
    sensors: SensorsSection = SensorsSection()
    pumps: PumpsSection = PumpsSection()
    driver: AnyDriverSection = DriverSection()
    safety: SafetySection = SafetySection()
    service: ServiceSection = ServiceSection()
    recorder: RecorderSection = RecorderSection()

    @model_validator(mode="after")
    def _rules_across_sections(self):
        if self.limits.level_max_m >= self.model.tank_height_m:
            raise ValueError(
                f"limits.level_max_m ({self.limits.level_max_m}) must be below model.tank_height_m "
                f"({self.model.tank_height_m}): the tanks overflow there"
            )
        lim, saf = self.limits, self.safety
        for i, h in enumerate(saf.trip_level_m):
            if not lim.level_max_m < h < self.model.tank_height_m:
                raise ValueError(
                    f"safety.trip_level_m[{i}] ({h}) must lie between limits.level_max_m ({lim.level_max_m}) "
                    f"and model.tank_height_m ({self.model.tank_height_m})"
                )
        for j, q in enumerate(saf.safe_flows_m3s):
            if q != 0.0 and not lim.flow_min_m3s <= q <= lim.flow_max_m3s:
                raise ValueError(
                    f"safety.safe_flows_m3s[{j}] ({q}) must be 0 (pump off) or within the flow limits "
                    f"[{lim.flow_min_m3s}, {lim.flow_max_m3s}]"
                )
        period_s = self.controller.period_s
        if saf.stall_s is not None and saf.stall_s > period_s:
            raise ValueError(f"safety.stall_s ({saf.stall_s}) must not exceed controller.period_s ({period_s})")
        pumps = self.pumps
        full_flows_m3s = flow_for_volts((pumps.output_max_v, pumps.output_max_v), pumps)
        for name, q in zip("AB", full_flows_m3s):
            if q < lim.flow_min_m3s:
                raise ValueError(
                    f"pump {name} gives {q:.4g} m3/s at pumps.output_max_v "
                    f"({pumps.output_max_v} V), below limits.flow_min_m3s ({lim.flow_min_m3s}): it cannot run "
                    "(check pumps.zero_flow_voltage_v, flow_per_volt_m3s or the flow table)"
                )
        self.driver.check_with(self)  # a driver's own rules against the other sections
        if self.service.initial_setpoint_m is not None:
            h2, h4 = self.service.initial_setpoint_m
            why = setpoint_feasible(h2, h4, self.model.tanks(), self)
            if why is not None:
                raise ValueError(f"service.initial_setpoint_m = [{h2:g}, {h4:g}] is not a steady state the "
                                 f"plant can hold: {why}")
        return self


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _models_in(annotation) -> list:
    """The pydantic models an annotation holds (through Annotated, unions, lists and None)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in get_args(annotation) for m in _models_in(arg)]


def _keys_at(root, loc) -> list[str]:
    """The keys the table at pydantic's ``loc`` may have, walked from the model ``root`` (for `did you mean`).

    A part of ``loc`` that no model there has as a field is a union's tag (a driver's or an event's kind).
    """
    models = [root]
    for part in loc:
        if isinstance(part, int):
            continue  # a list's index: the models are its items'
        fields = [m.model_fields[part] for m in models if part in m.model_fields]
        if fields:
            models = [m for f in fields for m in _models_in(f.annotation)]
        else:
            models = [m for m in models if part in get_args(getattr(m.model_fields.get("kind"), "annotation", None))]
    return [name for m in models for name in m.model_fields]


def _problem(e: dict, root=None, shown=None) -> str:
    """One problem of a validation error; ``shown`` turns pydantic's ``loc`` into the key the user reads."""
    loc = list(shown(e["loc"]) if shown else e["loc"])
    if len(loc) >= 2 and loc[0] == "driver" and loc[1] in DRIVER_KINDS:
        del loc[1]  # the union's tag, not a key of the file
    key = ".".join(str(p) for p in loc) or "(top level)"
    msg = e["msg"].removeprefix("Value error, ")
    if e["type"] == "union_tag_invalid":
        given = e["input"].get("kind") if isinstance(e["input"], dict) else e["input"]
        if loc and loc[0] == "driver":
            return (f"`{key}.kind` = {_short(given)}: unknown driver kind; use one of {', '.join(DRIVER_KINDS)}"
                    + did_you_mean(given, DRIVER_KINDS))
        expected = (e.get("ctx") or {}).get("expected_tags", "")
        return (f"`{key}.kind` = {_short(given)}: unknown kind; use one of {expected}"
                + did_you_mean(given, re.findall(r"'([^']*)'", expected)))
    if e["type"] == "extra_forbidden":
        hint = ""
        if root is not None:
            *table, name = loc
            hint = did_you_mean(name, _keys_at(root, e["loc"][:-1]), "".join(f"{p}." for p in table))
        return f"unknown key `{key}`{hint}"
    if e["type"] == "missing":
        return f"missing key `{key}`"
    if e["type"] == "value_error" and isinstance(e["input"], dict):
        # a rule across the keys of a table: the message names them, the table itself says nothing
        return msg if key == "(top level)" else f"`{key}`: {msg}"
    return f"`{key}` = {_short(e['input'])}: {msg}"


def format_validation_error(err: ValidationError, where: str, root=None, shown=None) -> str:
    """One line: the problem, or the count and the first few (a huge file must not make a huge message).

    ``root``: the model validated, so that an unknown key gets `did you mean`; ``shown``: pydantic's
    ``loc`` as the file's key (a scenario numbers its entries from 1, qtsd.scenario).
    """
    problems = [_problem(e, root, shown) for e in err.errors(include_url=False)[:MAX_PROBLEMS_SHOWN]]
    n = err.error_count()
    if n == 1:
        return f"{where}: {problems[0]}"
    more = f"; and {n - len(problems)} more" if n > len(problems) else ""
    return f"{where}: {n} problems: " + "; ".join(problems) + more


# What can hide a bracket from the count: strings (multi-line first) and comments (TOML 1.0.0).
_TOML_NOT_BRACKETS = re.compile(
    r'"""(?:[^\\]|\\.)*?"""|\'\'\'.*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'[^\'\n]*\'|#[^\n]*', re.DOTALL
)


def toml_nesting(text: str) -> int:
    """The deepest nesting of arrays and inline tables in TOML ``text`` (strings and comments skipped).

    tomllib recurses once per level, so a file of 5000 ``[`` would exhaust the stack;
    this count is a loop, checked before parsing.
    """
    depth = deepest = 0
    for c in re.findall(r"[\[\]{}]", _TOML_NOT_BRACKETS.sub("", text)):
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth = max(0, depth - 1)
    return deepest


def read_regular_file(path: str | Path, what: str = "TOML file") -> bytes:
    """The bytes of a regular file of at most MAX_FILE_BYTES, or ConfigError.

    Opened non-blocking and checked with fstat before reading: a FIFO or a device
    given by mistake is refused instead of hanging the command.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a {what}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{path}: is a directory, not a {what}")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{path}: not a regular file (a FIFO, socket or device), not a {what}")
        if st.st_size > MAX_FILE_BYTES:
            raise ConfigError(f"{path}: {st.st_size} bytes, more than the {MAX_FILE_BYTES} a {what} may have")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_FILE_BYTES:  # grew while being read
        raise ConfigError(f"{path}: more than the {MAX_FILE_BYTES} bytes a {what} may have")
    return data


def load_toml(path: str | Path) -> dict:
    """Read a TOML file or raise ConfigError naming the file and the fault."""
    data = read_regular_file(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text (byte {e.start})") from None
    depth = toml_nesting(text)
    if depth > MAX_NESTING:
        raise ConfigError(f"{path}: arrays or tables nested {depth} deep, more than the {MAX_NESTING} allowed")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:  # the nesting count above should make this unreachable
        raise ConfigError(f"{path}: arrays or tables nested too deeply") from None


def parse_config(data: dict, where: str = "configuration") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, where, Config)) from None


def load_config(path: str | Path | None) -> Config:
    """The validated configuration of ``path``, or the built-in defaults for None."""
    if path is None:
        return Config()
    return parse_config(load_toml(path), str(path))
