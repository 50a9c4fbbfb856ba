"""A worker's run on a kept design gives the row of a fresh design, to the bit (qtsd.campaign.worker.Designs).

The design a worker keeps has served whole runs before (PIQP's solvers, the QP's buffers and kept maps, the
target's working sets, a re-linearising run's switches, an adopted model): MpcQp.as_built and
TargetCalculator.reset must leave none of it for the next run. Compared here as the row's JSON text, so a
difference in the last bit of any figure fails, and NaN is NaN.
"""

from __future__ import annotations

import json
import tomllib

import pytest

from qtsd.campaign.worker import Designs, designs, execute_run

from conftest import ROOT, SHORT_SCENARIO  # at collection: later, `conftest` is the last folder's

SCENARIOS = ROOT / "config" / "scenarios"


def _scenario(name: str) -> dict:
    return tomllib.loads((SCENARIOS / name).read_text())


def _text(row: dict) -> str:
    return json.dumps({k: v for k, v in row.items() if k != "wall_s"}, sort_keys=True)


def _fresh_then_reused(scenario: dict, config: dict, between: dict) -> tuple[str, str, bool]:
    """The row of ``scenario`` on a fresh design; then, with a run of ``between`` on that design in
    between, its row again; and whether the second run really took the kept design."""
    designs().__init__()  # nothing kept: the first run designs anew
    fresh = execute_run("r000000", scenario, config)
    kept = designs().design_of(config)
    assert fresh["status"] == "ok", fresh["error"]
    assert execute_run("r000001", between, config)["status"] == "ok"
    again = execute_run("r000000", scenario, config)
    reused = kept is not None and designs().design_of(config) is kept
    return _text(fresh), _text(again), reused


# The campaign tests' runs: Table II, the sensor faults with both linearisations, adaptation and the
# disturbance models, the fault drill, the leak and valve, the wrong gain sign, the blind T2/T4 case; and
# the lexicographic target (its maps are built in the run, not at the design).
CASES = [
    ("table-ii", "paper-table2.toml", {}),
    ("sensor-faults", "sensor-faults.toml", {}),
    ("sensor-faults-relinearised", "sensor-faults.toml", {"model": {"linearisation": "target"}}),
    ("adaptation-advise", "gamma-mismatch.toml", {"model": {"adaptation": "advise"}}),
    ("adaptation-adopt", "gamma-mismatch.toml", {"model": {"adaptation": "adopt"}}),
    ("input-disturbance", "paper-table2.toml", {"observer": {"disturbance_model": "input"}}),
    ("output-disturbance", "paper-table2.toml", {"observer": {"disturbance_model": "output"}}),
    ("fault-drill", "fault-drill.toml", {}),
    ("leak-and-valve", "leak-and-valve.toml", {"model": {"linearisation": "target"}}),
    ("wrong-gain-sign", "wrong-gain-sign.toml", {}),
    ("blind-t2-t4", "blind-t2-t4.toml", {}),
    ("priority-h2", "priority-h2.toml", {"controller": {"target_priority": ["h2", "h4"]}}),
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "scenario", "config"), CASES, ids=[c[0] for c in CASES])
def test_a_run_on_a_kept_design_is_a_fresh_designs_run_to_the_bit(name, scenario, config):
    # in between: a run whose targets are clipped and whose QP meets its limits (PIQP, the dual method)
    fresh, again, reused = _fresh_then_reused(_scenario(scenario), config, _scenario("unreachable-setpoint.toml"))
    assert reused
    assert again == fresh


def test_a_short_run_on_a_kept_design_is_a_fresh_designs_run_to_the_bit():
    """The fast lane's look: the short campaign scenario, with a run of the other gain sign in between."""
    base = tomllib.loads(SHORT_SCENARIO)
    flipped = {**base, "seed": 3, "plant": {**base["plant"], "gamma_a": 0.7}}
    for config in ({}, {"controller": {"horizon": 20}, "model": {"linearisation": "target"}}):
        fresh, again, reused = _fresh_then_reused(base, config, flipped)
        assert reused and again == fresh


def test_a_worker_keeps_the_designs_of_its_last_configurations_only():
    kept = Designs()
    configs = [{"controller": {"horizon": 10 + k}} for k in range(Designs.KEPT + 1)]
    from qtsd.config import parse_config

    for doc in configs:
        kept.maker(doc)(parse_config(doc, "configuration"), "mpc")
    assert kept.design_of(configs[0]) is None  # the oldest went
    assert all(kept.design_of(doc) is not None for doc in configs[1:])
    assert kept.maker({})(parse_config({"controller": {"kind": "lqr"}}, "configuration"), "lqr").kind == "lqr"
    assert kept.design_of({}) is None  # the LQR keeps nothing


def _answers(qp, states, piqp_every: int) -> list[tuple]:
    """Each state's plan and how it was found, as the controller asks it (prepare between two cycles);
    every ``piqp_every``-th cycle on PIQP alone (reduced, then whole), as the bench compares it."""
    out = []
    for k, (dx0, x_t, u_t, u_prev) in enumerate(states):
        qp.certify_guesses = k % piqp_every != 0
        s = qp.solve(dx0, x_t, u_t, u_prev)
        qp.prepare()
        out.append((s.status, s.solved, s.iterations, s.piqp_solves, s.guesses, s.dual_steps, s.kept_map,
                    None if s.du is None else s.du.tobytes(), None if s.slack is None else s.slack.tobytes()))
    return out


def test_a_used_qp_as_built_answers_as_a_fresh_one_to_the_bit():
    """MpcQp.as_built, QP by QP: after 300 QPs with limits met (its guesses, the dual method, PIQP's reduced
    and whole QPs, kept maps, another iteration limit), the same 300 answers as a QP just built."""
    from helpers.qp_states import constrained_states
    from qtsd.config import Config
    from qtsd.control import build_controller

    fresh, used = build_controller(Config()).qp, build_controller(Config()).qp
    states = list(constrained_states(fresh.model, 300, seed=21))
    expected = _answers(fresh, states, piqp_every=3)
    assert {a[0] for a in expected} >= {"UNCONSTRAINED", "ACTIVE_SET", "PIQP_SOLVED"}  # every path was taken
    _answers(used, list(constrained_states(used.model, 300, seed=22)), piqp_every=2)
    used.max_iter = 7
    used.as_built()
    assert _answers(used, states, piqp_every=3) == expected
