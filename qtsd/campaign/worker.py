"""What a Dask worker does with a task's runs, each on its own: the dry run (qtsd.sim.dry_run.run_scenario)
and its results row.

The row holds the run's parameters, per setpoint segment the signed offset, the ripple and
the IAE of the true h2 and h4 (from the dry run's own summary), the safety layer's
interventions (cycles not in auto, trips, blind stops, gain alarms; per segment and in
total), the violations, failed solves, clipped targets and alarms, whether each setpoint is a steady state the true
plant can hold within the limits, and whether the plant's steady-state gain has the
model's sign. A run that raises gives a row with status "failed" and the error.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
import time
import traceback

import numpy as np

# The safety layer's interventions (qtsd.sim.dry_run.add_interventions), per segment and in total: a row
# whose result the safety layer decided says so.
SAFETY_FIELDS = ("cycles_not_auto", "trips", "blind_stops", "gain_alarms")
SEGMENT_FIELDS = ("setpoint_h2_m", "setpoint_h4_m", "offset_h2_m", "offset_h4_m", "ripple_h2_m", "ripple_h4_m",
                  "iae_h2_m_s", "iae_h4_m_s", "reachable", *SAFETY_FIELDS)
RUN_FIELDS = ("worst_offset_m", "worst_level_violation_m", "worst_flow_violation_m3s", "failed_solves",
              "clipped_targets", "alarms_raised", "faulty_cycles", "cycles", "unreachable_setpoints",
              "gain_sign_differs", *SAFETY_FIELDS, "wall_s")


class AlarmCounter:
    """Counts the alarms raised: an alarm name present in a cycle's record and not in the cycle before."""

    def __init__(self):
        self.raised = 0
        self._active: set = set()

    def __call__(self, runner, t_s, record, truth) -> None:
        now = set(record.get("alarms") or ())
        self.raised += len(now - self._active)
        self._active = now


def gain_sign(gamma_a: float, gamma_b: float) -> float:
    """Sign of the steady-state gain's determinant, 1 - gamma_a - gamma_b (0: h2 and h4 not independent).
    Rounded first: 1 - 0.55 - 0.45 is -5.6e-17 in doubles, which would call a singular gain negative."""
    return float(np.sign(round(1.0 - gamma_a - gamma_b, 12)))


def true_plant_at(scenario, config, t_s: float):
    """The true plant's tanks and leak areas once the events up to ``t_s`` have taken effect."""
    from qtsd.scenario import Leak, OutletArea

    truth = scenario.plant
    tanks = config.model.tanks().with_changes(gamma_a=truth.gamma_a, gamma_b=truth.gamma_b,
                                              outlet_areas_m2=tuple(truth.outlet_areas_m2))
    areas, leaks = list(tanks.outlet_areas_m2), [0.0] * 4
    for e in sorted(scenario.event, key=lambda e: e.at_s):
        if e.at_s <= t_s and isinstance(e, OutletArea):
            areas[e.tank - 1] = e.area_m2
        elif e.at_s <= t_s and isinstance(e, Leak):
            leaks[e.tank - 1] += e.area_m2
    return tanks.with_changes(outlet_areas_m2=tuple(areas)), leaks


def setpoint_reachable(h2_m: float, h4_m: float, scenario, config, t_s: float) -> bool | None:
    """Whether (h2, h4) is a steady state of the true plant at ``t_s`` within the flow and level limits.

    As `qtsd check` judges the model (qtsd.plant.physics.setpoint_feasible), on the true split, holes and
    leaks. A leak from T2 or T4 drains at the same level as the outlet, so it adds to its area; a leak
    from T1 or T3 needs the balance of eq. (1) solved for the upper level. None: not judged (a wall removed).
    """
    from qtsd.plant.physics import level_rates, setpoint_feasible

    if scenario.plant.wall_removed_t1_t2 or scenario.plant.wall_removed_t3_t4:
        return None
    tanks, leaks = true_plant_at(scenario, config, t_s)
    a = list(tanks.outlet_areas_m2)
    a[1] += leaks[1]
    a[3] += leaks[3]
    merged = tanks.with_changes(outlet_areas_m2=tuple(a))
    if not (leaks[0] or leaks[2]):
        return setpoint_feasible(h2_m, h4_m, merged, config) is None
    from scipy.optimize import fsolve

    lim = config.limits
    if not (lim.level_min_m <= h2_m <= lim.level_max_m and lim.level_min_m <= h4_m <= lim.level_max_m):
        return False

    def balance(x):
        q1, q2, h1, h3 = x
        r = level_rates((q1, q2), tanks, leaks)(h1, h2_m, h3, h4_m)
        return np.array(r) * 1e3

    guess = [8e-6, 8e-6, h2_m + 0.02, h4_m + 0.02]
    x, _info, ok, _msg = fsolve(balance, guess, full_output=True)
    if ok != 1 or np.max(np.abs(balance(x))) > 1e-9:
        return False
    q, h = x[:2], np.array([x[2], h2_m, x[3], h4_m])
    return bool(np.all((q >= lim.flow_min_m3s) & (q <= lim.flow_max_m3s))
                and np.all((h >= lim.level_min_m) & (h <= lim.level_max_m)))


def summary_row(summary, scenario, config) -> dict:
    row = {}
    unreachable = 0
    worst = 0.0
    for k, g in enumerate(summary.segments, start=1):
        reach = setpoint_reachable(g.setpoint_m[0], g.setpoint_m[1], scenario, config, g.end_s)
        unreachable += reach is False
        values = (g.setpoint_m[0], g.setpoint_m[1], g.offset_h2_m, g.offset_h4_m, g.ripple_h2_m, g.ripple_h4_m,
                  g.iae_h2_m_s, g.iae_h4_m_s, reach, *(getattr(g, f) for f in SAFETY_FIELDS))
        row.update({f"seg{k}_{name}": v for name, v in zip(SEGMENT_FIELDS, values)})
        offsets = [abs(g.offset_h2_m), abs(g.offset_h4_m)]
        worst = math.nan if any(math.isnan(o) for o in offsets) or math.isnan(worst) else max(worst, *offsets)
    truth, model = scenario.plant, config.model
    row.update(worst_offset_m=worst, worst_level_violation_m=summary.worst_level_violation_m,
               worst_flow_violation_m3s=summary.worst_flow_violation_m3s, failed_solves=summary.failed_solves,
               clipped_targets=summary.clipped_targets, faulty_cycles=summary.faults, cycles=summary.cycles,
               unreachable_setpoints=unreachable,
               gain_sign_differs=gain_sign(truth.gamma_a, truth.gamma_b) != gain_sign(model.gamma_a, model.gamma_b),
               **{f: sum(getattr(g, f) for g in summary.segments) for f in SAFETY_FIELDS})
    return row


class Designs:
    """The MPC designs of the configurations a worker's thread ran, the most recent last (at most KEPT).

    A campaign's runs mostly share their configuration (a grid over the plant and the noise), and the
    controller's design (the linear model, two Riccati equations, the QP's matrices and solvers, the
    target's maps) was 4.4 ms of CPU in every run (about 3 % of a Table II run; 2026-12-21). A run on a
    kept design takes it as built (qtsd.control.build_controller's ``design``): its row is the row of a
    fresh design to the bit (tests/campaign/test_design_reuse.py). Keyed by the configuration's document:
    two equal documents are the same configuration."""

    KEPT = 4

    def __init__(self):
        self._by_key: dict[str, tuple] = {}

    @staticmethod
    def _key(config_doc: dict) -> str:
        return json.dumps(config_doc, sort_keys=True, default=repr)

    def design_of(self, config_doc: dict) -> tuple | None:
        """The design kept for ``config_doc``, if any."""
        return self._by_key.get(self._key(config_doc))

    def maker(self, config_doc: dict):
        """qtsd.sim.dry_run.run_scenario's ``make_controller`` for a run of ``config_doc``."""
        key = self._key(config_doc)

        def make(config, kind):
            from qtsd.control import build_controller

            if kind != "mpc":  # the LQR's design is two small matrices
                return build_controller(config, kind)
            controller = build_controller(config, kind, self._by_key.pop(key, None))
            self._by_key[key] = controller.design  # kept only once it is built: a design that fails is not
            while len(self._by_key) > self.KEPT:
                del self._by_key[next(iter(self._by_key))]
            return controller

        return make


# Per thread: a design serves one run at a time (a worker of the embedded cluster has one thread; a remote
# worker may have more).
_designs = threading.local()


def designs() -> Designs:
    """This thread's kept designs."""
    if not hasattr(_designs, "kept"):
        _designs.kept = Designs()
    return _designs.kept


def execute_run(run_id: str, scenario_doc: dict, config_doc: dict, logs: bool = False) -> dict:
    """Run one dry run on this worker; never raises for the run's own failure (the row says it)."""
    from qtsd.config import parse_config
    from qtsd.sim.dry_run import run_scenario
    from qtsd.scenario import parse_scenario

    started = time.perf_counter()
    row = {"run_id": run_id, "status": "ok", "error": None}
    log_path = None
    try:
        config = parse_config(config_doc, "configuration")
        scenario = parse_scenario(scenario_doc, "scenario")
        alarms = AlarmCounter()
        if logs:
            fd, log_path = tempfile.mkstemp(prefix=f"qtsd-{run_id}-", suffix=".mcap")
            os.close(fd)
        # without a log the cycles assemble only the record's fields the summary and AlarmCounter read
        summary = run_scenario(scenario, config, log_path=log_path, observers=(alarms,), summary_only=not logs,
                               make_controller=designs().maker(config_doc))
        row.update(summary_row(summary, scenario, config), alarms_raised=alarms.raised)
        if log_path:
            with open(log_path, "rb") as f:
                row["_log"] = f.read()  # the client writes it: a remote worker shares no disk with it
    except Exception as e:  # a run that raises is a result of the campaign, not the end of it
        last = traceback.extract_tb(e.__traceback__)[-1] if e.__traceback__ else None
        where = f" ({os.path.basename(last.filename)}:{last.lineno})" if last else ""
        row.update(status="failed", error=f"{type(e).__name__}: {e}{where}")
    finally:
        if log_path:
            os.unlink(log_path)
    row["wall_s"] = time.perf_counter() - started
    return row


def execute_runs(batch: list[tuple[str, dict, dict]], logs: bool = False) -> list[dict]:
    """The rows of a Dask task's runs, (run_id, scenario_doc, config_doc) each, one after the other: the
    same rows as one run a task, with Dask's cost per task paid once (qtsd.campaign.engine.RUNS_PER_TASK)."""
    return [execute_run(run_id, scenario_doc, config_doc, logs) for run_id, scenario_doc, config_doc in batch]


def quiet_dask_log() -> None:
    """On a worker of the embedded cluster about to be closed: Dask's log says nothing more
    (qtsd.campaign.engine.close_cluster)."""
    import logging

    logging.getLogger("distributed").setLevel(logging.CRITICAL + 1)


def probe() -> str:
    """What every worker answers before the campaign starts: it imports what a run needs (then, not in
    the first run's time), and which qtsd it has."""
    import qtsd
    import qtsd.config  # noqa: F401
    import qtsd.sim.dry_run  # noqa: F401
    import qtsd.scenario  # noqa: F401

    return getattr(qtsd, "__version__", "unknown")
