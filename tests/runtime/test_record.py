"""The cycle record's one table (qtsd.record): the schema, the vectors and the controller's part agree.

A field of the record is one row of qtsd.record.CYCLE_FIELDS; these tests
fail when a StepResult attribute is not logged, or when the record a real
cycle writes holds a key the schema does not declare.
"""

from __future__ import annotations

import dataclasses

from drivers.sim import SimDriver
from qtsd.config import Config
from qtsd.control import StepResult, build_controller
from qtsd.runtime.cycle import ControlCycle
from qtsd.record import CYCLE_FIELDS, STEP_FIELDS
from qtsd.recording.writer import CYCLE_SCHEMA, DETAIL_SCHEMA, encode, encode_cycle
from qtsd.runtime.clock import VirtualClock
from qtsd.scenario import DEFAULT_SCENARIO


class _Reads:
    """Stands in for a StepResult and notes which attributes a row reads."""

    def __init__(self, real: StepResult):
        self.real, self.read = real, set()

    def __getattr__(self, name):
        self.read.add(name)
        return getattr(self.real, name)


def _step() -> StepResult:
    config = Config()
    controller = build_controller(config)
    return controller.step([0.13, 0.09, 0.05, 0.06], (0.0935, 0.0675))


def test_every_attribute_of_a_step_result_has_a_row_in_the_record():
    probe = _Reads(_step())
    for f in STEP_FIELDS:
        f.from_step(probe)
    assert probe.read == {f.name for f in dataclasses.fields(StepResult)}


def test_the_schema_holds_exactly_the_rows():
    # every row in one of the two channels, in the table's order; the detail one joins its cycle by t_s
    assert list(CYCLE_SCHEMA["properties"]) == [f.name for f in CYCLE_FIELDS if not f.detail]
    assert list(DETAIL_SCHEMA["properties"]) == ["t_s", *(f.name for f in CYCLE_FIELDS if f.detail)]
    assert set(CYCLE_SCHEMA["required"]) <= set(CYCLE_SCHEMA["properties"])
    # no field a replay reads is a detail (qtsd.tools.replay: its inputs and the state it starts from)
    replay_reads = {"t_s", "estimator_levels_m", "levels_m", "setpoint_m", "previous_flows_m3s", "pump_flow_m3s",
                    "controller_reset", "estimator_restarted", "qp_status", "cycle", "controller_flows_m3s",
                    "estimate_m", "disturbance_m", "output_disturbance_m", "operating_flows_m3s", "target_levels_m"}
    assert replay_reads <= set(CYCLE_SCHEMA["properties"])
    # and keeps at least 0.1 nm of a level and 1e-12 m^3/s of a flow (docs/log.md, "Digits and details")
    for f in CYCLE_FIELDS:
        if f.name in replay_reads and f.digits is not None:
            assert f.digits >= (10 if f.name.endswith("_m") else 12), f.name


def test_a_real_cycle_writes_only_declared_fields_with_the_declared_types():
    config = Config()
    clock = VirtualClock(config.controller.period_s)
    driver = SimDriver(DEFAULT_SCENARIO, config, clock)
    driver.open()
    cycle = ControlCycle(config, driver, build_controller(config))
    record = cycle.run(0.0, (0.0935, 0.0675)).record
    message, detail = encode_cycle(record)
    assert set(message) <= set(CYCLE_SCHEMA["properties"]) and set(detail) <= set(DETAIL_SCHEMA["properties"])
    assert "planned_flows_m3s" in detail and "currents_a" in detail
    python_types = {"number": (int, float), "integer": int, "boolean": bool, "string": str, "array": list,
                    "object": dict}
    for schema, fields in ((CYCLE_SCHEMA, message), (DETAIL_SCHEMA, detail)):
        for key, value in fields.items():
            expected = schema["properties"][key]["type"]
            assert isinstance(value, python_types[expected]), (key, value, expected)


def test_a_plan_that_starts_above_a_level_limit_says_how_far_it_accepts_the_violation():
    # the field added as the "one row" test of qtsd.record: the MPC's soft level limits (control/mpc.py:
    # s_lo, s_hi) in the record, in metres; a plan at the setpoint keeps every limit
    config = Config()
    at_setpoint = build_controller(config).step([0.13, 0.09, 0.05, 0.06], (0.0935, 0.0675)).record()
    assert max(at_setpoint["level_slack_m"]) < 1e-9
    over = config.limits.level_max_m + 0.02
    above = build_controller(config).step([over, 0.09, 0.05, 0.06], (0.0935, 0.0675)).record()
    assert 0.001 < above["level_slack_m"][0] <= 0.02 and max(above["level_slack_m"][1:]) < 1e-9
    assert encode("/qtsd/cycle", above)["level_slack_m"]["h1"] == above["level_slack_m"][0]
    lqr = build_controller(config, "lqr").step([0.13, 0.09, 0.05, 0.06], (0.0935, 0.0675)).record()
    assert encode("/qtsd/cycle", lqr)["level_slack_m"] == {}  # no plan: unknown, left out


def _steps_of_every_kind():
    """StepResults of the MPC (unconstrained, on a limit, a NaN setpoint held, a failed channel, a
    re-linearised model, adaptation on, each disturbance model) and of the LQR."""
    from qtsd.config import parse_config
    from qtsd.plant.physics import integrate

    designs = [{}, {"model": {"linearisation": "target"}}, {"model": {"adaptation": "adopt"}},
               {"observer": {"disturbance_model": "input"}}, {"observer": {"disturbance_model": "output"}}]
    for data in designs:
        config = parse_config(data)
        for kind in ("mpc", "lqr") if not data else ("mpc",):
            ctl = build_controller(config, kind)
            h, applied = (0.06, 0.05, 0.05, 0.04), None
            for k in range(90):
                sp = (0.0935, 0.0675) if k < 40 else (float("nan"), 0.06) if k < 45 else (0.12, 0.05)
                levels = list(h)
                if 60 <= k < 65:
                    levels[2] = float("nan")  # a lost channel
                r = ctl.step(levels, sp, applied)
                yield r
                applied = r.flows_m3s
                h = integrate(h, applied, config.model.tanks(), config.controller.period_s)
        yield build_controller(config).step([config.limits.level_max_m + 0.02, 0.09, 0.05, 0.06], (0.0935, 0.0675))


def test_the_step_record_is_every_row_s_getter_in_the_rows_order():
    """qtsd.record.step_record writes the rows' getters out: the same keys in the same order, the same values
    (by repr: to the bit, NaN and -0.0 included), on steps of every kind, so a row's getter is what the log gets."""
    from qtsd.record import step_record

    kinds = set()
    for r in _steps_of_every_kind():
        by_rows = {f.name: f.from_step(r) for f in STEP_FIELDS}
        made = step_record(r)
        assert list(made) == list(by_rows)
        assert repr(made) == repr(by_rows)
        assert repr(r.record()) == repr(by_rows)
        kinds.add((r.qp_status, r.fallback is not None, r.split_estimate is not None, r.relinearised))
    # the kinds the steps above were meant to have: a plan, the LQR, a held setpoint, adaptation, a rebuild
    statuses = {k[0] for k in kinds}
    assert {"UNCONSTRAINED", "not_used"} <= statuses and len(statuses) >= 3
    assert any(k[1] for k in kinds) and any(k[2] for k in kinds) and any(k[3] for k in kinds)
