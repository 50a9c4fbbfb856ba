"""The /qtsd/cycle record, field by field: its JSON Schema, its vectors, and the controller's part.

One row per field, in one place: the recorder builds CYCLE_SCHEMA and its
vector tables from ``CYCLE_FIELDS``, and ``StepResult.record()`` (used by the
control cycle and by the replay alike) fills the fields that come from the
controller's step (``from_step``). A new field of the record is one row here,
plus whatever produces its value.

A table and nothing more, at the ground of the layers (docs/developer/layers.md): the controller
(qtsd.control) fills its part, the runtime the rest, the recorder and the readers above both use it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from qtsd.mode import Mode

# The plant's names (one meaning each, everywhere): CHANNELS are the level channels h1..h4, the keys of
# every per-level vector; the tanks are T1..T4 and the pumps A and B (qtsd.safety.keys). PUMP_KEYS are the
# keys of every per-pump vector in the log (flows and voltages).
CHANNELS = ("h1", "h2", "h3", "h4")
PUMP_KEYS = ("pump_a", "pump_b")
SETPOINT = ("h2", "h4")  # the controlled levels
SPLIT = ("gamma_a", "gamma_b")  # the split ratios (model.adaptation)
OUTLETS = ("a2", "a4")  # the outlets to the reservoir (model.adaptation)

NUM = {"type": "number"}
STR = {"type": "string"}
BOOL = {"type": "boolean"}
COUNT = {"type": "integer", "minimum": 0}  # minimum 0: Lichtblick types it uint32 as Foxglove does (int32 without it)
MODES = tuple(str(m) for m in Mode)  # safe_unconfirmed: the safe state was asked for and no write acknowledged


def keyed(keys: tuple[str, ...], what: str) -> dict:
    """The JSON Schema of a vector logged as an object keyed by ``keys``."""
    return {"type": "object", "description": what, "properties": {k: {"type": "number"} for k in keys},
            "additionalProperties": False}


def _known(value) -> list | None:
    """A vector none of whose entries is known (or no vector) as None: the field is left out of the message."""
    return None if value is None or all(v != v for v in value) else value.tolist()


@dataclass(frozen=True)
class Field:
    """One field of the cycle record: its name, its schema, and where its value comes from."""

    name: str
    schema: dict
    vector: tuple[str, ...] | None = None  # a list in memory, an object keyed by these in the log
    rows: tuple[str, ...] | None = None  # a list of such vectors (the plan: one row per step)
    from_step: Callable[[Any], Any] | None = None  # its value from the controller's StepResult
    # Decimal places kept in the log (None: every digit, as a field replay reads must be). Only where the
    # unit and what measures it allow: the reason is beside each row that sets it.
    digits: int | None = None
    detail: bool = False  # logged on /qtsd/cycle/detail, written only with recorder.detail = true


def _vec(name: str, keys: tuple[str, ...], what: str, from_step=None, digits: int | None = None) -> Field:
    return Field(name, keyed(keys, what), vector=keys, from_step=from_step, digits=digits)


# Decimal places of the rounded fields (each row says why it may be rounded).
MICRO = 6  # 1 us of a timing; 1 uV of a voltage
NANO_A = 9  # 1 nA of a loop current
FLOW = 12  # 1e-12 m^3/s = 1e-6 ml/s, three digits below the pumps' command step (see below)
# 1e-10 m (0.1 nm) of a level: the finest level step qtsd reads is 1 uA of the transmitters' 16 mA span
# (ADAM-4017+, +dd.ddd mA) over 0.25 m, 16 um, five orders above it. The fields a replay reads keep this
# many: a replay resumes from them, and half a place moves its command by the controller's gain times
# 5e-11 m, some 1e-13 m^3/s, against the 1e-9 m^3/s a replay allows (qtsd.tools.replay; measured in
# tests/tools/test_replay.py). Issue 21: these digits were a third of a compacted day's bytes.
LEVEL = 10


CYCLE_FIELDS: tuple[Field, ...] = (
    Field("t_s", NUM),
    # 1 uV: the finest input step qtsd drives is the ADAM-4017+'s 1 uA (+dd.ddd mA, ADAM-4000/5000
    # manuals, appendix B.1) across its 250 ohm shunt, 250 uV; a 16-bit USB-4716 on +-10 V steps 305 uV.
    _vec("raw_v", CHANNELS, "input voltage of each level transmitter's channel", digits=MICRO),
    # raw_v over the configured shunt (qtsd.plant.signals.shunt_currents_a), so a detail; 1 nA: 1/1000 of 1 uA
    Field("currents_a", keyed(CHANNELS, "loop current of each level transmitter"), vector=CHANNELS, digits=NANO_A,
          detail=True),
    Field("sensor_status", {"type": "array", "items": STR, "minItems": 4, "maxItems": 4}),
    _vec("levels_m", CHANNELS, "measured levels; a failed sensor's key is left out", digits=LEVEL),
    # what the estimator was fed: a level the safety layer did not trust is left out
    _vec("estimator_levels_m", CHANNELS, "levels fed to the estimator", digits=LEVEL),
    _vec("setpoint_m", SETPOINT, "setpoints of the controlled levels"),
    _vec("estimate_m", CHANNELS, "estimated levels", lambda r: r.estimate_m.tolist(), digits=LEVEL),
    _vec("disturbance_m", CHANNELS, "estimated disturbance on each tank, m per period", lambda r: r.disturbance_m.tolist(),
         digits=LEVEL),
    _vec("output_disturbance_m", CHANNELS, "estimated disturbance on each measured level, m",
         lambda r: r.output_disturbance_m.tolist(), digits=LEVEL),
    _vec("target_levels_m", CHANNELS, "steady-state target levels", lambda r: r.target_levels_m.tolist(), digits=LEVEL),
    # 1e-12 m^3/s: a pump's command step is its flow_per_volt_m3s (4e-6 by default, qtsd.config) times
    # the ADAM-4024's 1 mV (+dd.ddd V), 4e-9 m^3/s; no replay reads it (qtsd.tools.replay._state_of)
    _vec("target_flows_m3s", PUMP_KEYS, "steady-state target flows", lambda r: r.target_flows_m3s.tolist(), digits=FLOW),
    Field("target_clipped", BOOL, from_step=lambda r: bool(r.target_clipped)),
    Field("target_gave_way", {"type": "string", "description": "the controlled outputs whose target is not "
                                                             "their setpoint, e.g. h4 or h2,h4; left out: none"},
          from_step=lambda r: ",".join(r.target_gave_way) or None),
    # Where the controller's model is linearised (model.linearisation), and whether this step is the first
    # on a model re-linearised since the step before (the rebuild runs between the two cycles).
    _vec("operating_flows_m3s", PUMP_KEYS, "pump flows of the model's operating point; left out: no model (LQR)",
         lambda r: r.operating_flows_m3s.tolist()),
    Field("relinearised", BOOL, from_step=lambda r: bool(r.relinearised)),
    Field("qp_status", STR, from_step=lambda r: r.qp_status),
    Field("qp_iterations", COUNT, from_step=lambda r: int(r.qp_iterations)),
    Field("qp_solve_s", NUM, from_step=lambda r: float(r.qp_solve_s), digits=MICRO),
    # The whole plan: a third of the log's bytes, and its first row is controller_flows_m3s. A detail.
    Field("planned_flows_m3s", {"type": "array", "items": keyed(PUMP_KEYS, "the planned flows of one step")},
          rows=PUMP_KEYS, from_step=lambda r: r.planned_flows_m3s.tolist(), detail=True),
    # the flows to 1e-12 m^3/s as the target's: a replay compares its command with this one to 1e-9
    _vec("controller_flows_m3s", PUMP_KEYS, "what the controller asked for", lambda r: r.flows_m3s.tolist(), digits=FLOW),
    _vec("demand_flows_m3s", PUMP_KEYS, "the controller's own demand before the clamp to the flow limits",
         lambda r: r.demand_flows_m3s.tolist(), digits=FLOW),
    _vec("level_slack_m", CHANNELS, "worst planned violation of each tank's level limits; left out: no plan",
         lambda r: r.level_slack_m.tolist()),
    _vec("pump_flow_m3s", PUMP_KEYS, "what the pumps were given; left out: unknown", digits=FLOW),
    # the flows the controller was told the pumps got in the period before ({}: unknown)
    _vec("previous_flows_m3s", PUMP_KEYS, "flows of the period before, as the controller was told; {}: unknown",
         digits=FLOW),
    # 1 uV: the ADAM-4024 is written +dd.ddd V, 1 mV (drivers/adam_protocol.py); a 16-bit output on 10 V steps 153 uV
    _vec("output_v", PUMP_KEYS, "analog output voltage of each pump", digits=MICRO),
    Field("mode", {"type": "string", "enum": list(MODES)}),
    Field("fault", {"type": "string", "description": "left out: no fault"}),
    Field("fallback", {"type": "string", "description": "left out: the controller's own solution was used"},
          from_step=lambda r: r.fallback),
    Field("compute_s", NUM, digits=MICRO),  # timings to 1 us: perf_counter's own noise is about that
    # The safety layer's view (every run): active alarms and latched trips, and whether
    # the estimator was reinitialised after this cycle (a replay resets there too).
    Field("alarms", {"type": "array", "items": STR}),
    Field("trips", {"type": "array", "items": STR}),
    # The alarms that wait for an operator's acknowledgement, active or cleared (qtsd.safety.alarms:
    # with ``alarms`` each one's ISA-18.2 state); logs written before it (qtsd 0.1.0's) lack it.
    Field("unacknowledged", {"type": "array", "items": STR}),
    Field("controller_reset", BOOL),
    # the levels trusted again this cycle after a loss, whose tanks' estimates restarted from them
    Field("estimator_restarted", {"type": "string", "description": "e.g. h2 or h2,h4; left out: none"}),
    # Written by the daemon (not by a dry run): the cycle's timing.
    Field("cycle", COUNT),  # k: the cycle's start deadline is t0 + k * period
    Field("start_error_s", NUM, digits=MICRO),  # how late (+) or early (-) the cycle started against its schedule
    Field("cycle_s", NUM, digits=MICRO),  # wall time of the whole cycle
    Field("overrun", BOOL),  # this cycle ended after the next cycle's deadline
    Field("skipped_deadlines", COUNT),  # deadlines skipped just before this cycle
    Field("between_cycles_s", NUM, digits=MICRO),  # wall time of the controller's work after the cycle before (a re-linearisation)
    Field("read_s", NUM, digits=MICRO),  # driver time of the read
    Field("write_s", NUM, digits=MICRO),  # driver time of the write
    # model.adaptation (qtsd/control/adaptation.py): the online estimate of the split ratios, its advice,
    # the split of the model in use, then the outlets' estimate and the model's; all left out with adaptation off
    _vec("split_estimate", SPLIT, "online estimate of the split", lambda r: _known(r.split_estimate)),
    _vec("split_half_width", SPLIT, "its 95 % half-widths", lambda r: _known(r.split_half_width)),
    _vec("split_excitation_m", PUMP_KEYS, "the last window's excitation", lambda r: _known(r.split_excitation_m)),
    Field("adaptation_advice", STR, from_step=lambda r: r.adaptation_advice),
    Field("adaptation_changed", STR, from_step=lambda r: r.adaptation_changed),
    _vec("model_gamma", SPLIT, "split of the model in use", lambda r: _known(r.model_gamma)),
    _vec("outlet_estimate_m2", OUTLETS, "online estimate of the outlets", lambda r: _known(r.outlet_estimate_m2)),
    _vec("outlet_half_width_m2", OUTLETS, "its 95 % half-widths", lambda r: _known(r.outlet_half_width_m2)),
    _vec("model_outlets_m2", OUTLETS, "outlets of the model in use", lambda r: _known(r.model_outlets_m2)),
    # whether the operator froze automatic adoption: a replay that starts at a later file resumes it from here
    Field("adaptation_frozen", BOOL, from_step=lambda r: r.adaptation_frozen),
)
CYCLE_REQUIRED = ("t_s", "levels_m", "setpoint_m", "pump_flow_m3s", "mode", "qp_status", "compute_s")
STEP_FIELDS = tuple(f for f in CYCLE_FIELDS if f.from_step is not None)
DETAIL_FIELDS = tuple(f.name for f in CYCLE_FIELDS if f.detail)


def step_record(r) -> dict:
    """The controller's part of a cycle record, from its StepResult ``r``: each STEP_FIELDS row's ``from_step``,
    written out in the rows' order: every cycle makes one, and a dict comprehension over the 27 getters was
    the cycle's costliest (3.8 against 2.4 us; issue 21). tests/runtime/test_record.py holds this to the rows,
    key for key and bit for bit, on steps of every kind. A new row from the step: its line here too."""
    return {
        "estimate_m": r.estimate_m.tolist(), "disturbance_m": r.disturbance_m.tolist(),
        "output_disturbance_m": r.output_disturbance_m.tolist(), "target_levels_m": r.target_levels_m.tolist(),
        "target_flows_m3s": r.target_flows_m3s.tolist(), "target_clipped": bool(r.target_clipped),
        "target_gave_way": ",".join(r.target_gave_way) or None, "operating_flows_m3s": r.operating_flows_m3s.tolist(),
        "relinearised": bool(r.relinearised), "qp_status": r.qp_status, "qp_iterations": int(r.qp_iterations),
        "qp_solve_s": float(r.qp_solve_s), "planned_flows_m3s": r.planned_flows_m3s.tolist(),
        "controller_flows_m3s": r.flows_m3s.tolist(), "demand_flows_m3s": r.demand_flows_m3s.tolist(),
        "level_slack_m": r.level_slack_m.tolist(), "fallback": r.fallback,
        "split_estimate": _known(r.split_estimate), "split_half_width": _known(r.split_half_width),
        "split_excitation_m": _known(r.split_excitation_m), "adaptation_advice": r.adaptation_advice,
        "adaptation_changed": r.adaptation_changed, "model_gamma": _known(r.model_gamma),
        "outlet_estimate_m2": _known(r.outlet_estimate_m2), "outlet_half_width_m2": _known(r.outlet_half_width_m2),
        "model_outlets_m2": _known(r.model_outlets_m2), "adaptation_frozen": r.adaptation_frozen,
    }
