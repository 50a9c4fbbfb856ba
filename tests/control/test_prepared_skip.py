"""The step's skip of between_cycles (OffsetFreeMpc._prepared, issue 21) against the step that always runs it.

The runner calls between_cycles after each cycle; since 2ca0134 the next step does not run it again unless
something it reads changed in between (a reset, another QP, a log to follow). Before, every step ran it
first, whoever had run it already. Two controllers are driven by the same calls in the runner's order
(step, between_cycles, then whatever an operator or a replay does between cycles); one has the skip forced
off (_catch_up always runs between_cycles: the general path). Both must give the same records, the same
switches between cycles and the same answers to the operator, through what between_cycles does: automatic
adoptions of model.adaptation = "adopt", re-linearisations of model.linearisation = "target", and what
comes between a between_cycles and the next step: the operator's adopt, revert and freeze (qtsd ctl model),
a reset, a coast (no measurement), resume_from and follow_log (a replay from a record).
"""

from __future__ import annotations

import math

import numpy as np

from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.plant.physics import integrate

TRUTH = {"gamma_a": 0.40, "gamma_b": 0.35}  # the plant of Table II's mismatch (config/scenarios/paper-table2.toml)


def _general(controller):
    """The controller whose every step and coast runs between_cycles first, as before the skip."""
    def catch_up():
        controller.between_cycles()
        controller._prepared = False

    controller._catch_up = catch_up
    return controller


def _operator(controller, action: str):
    """An operator's command between cycles: its answer, or its refusal's sentence."""
    try:
        if action == "adopt":
            return repr(controller.adopt_now())
        if action == "revert":
            return repr(controller.revert_model())
        if action == "freeze":
            return controller.freeze_adaptation(True)
        return controller.freeze_adaptation(False)
    except ValueError as e:
        return f"refused: {e}"


def test_a_step_that_skips_between_cycles_gives_what_a_step_that_runs_it_gives():
    config = parse_config({"model": {"linearisation": "target", "adaptation": "adopt", "adaptation_period_s": 60.0}})
    fast, full = build_controller(config, "mpc"), _general(build_controller(config, "mpc"))
    truth = config.model.tanks().with_changes(**TRUTH)
    period = config.controller.period_s
    rng = np.random.default_rng(5)
    h, pumped = (0.06, 0.05, 0.05, 0.04), None
    switched = adopted = 0
    saw = set()
    records, switches = {}, []
    for k in range(900):
        sp = ((0.0935, 0.0675), (0.12, 0.055), (0.07, 0.09), (0.10, 0.08))[(k // 75) % 4]
        noisy = [x + rng.normal(0, 5e-4) for x in h]
        if 300 <= k < 303:  # no measurement: the estimate coasts
            for c in (fast, full):
                c.coast(pumped)
            h = integrate(h, pumped, truth, period)
            saw.add("coast")
            continue
        if 400 <= k < 404:
            noisy[2] = math.nan  # a lost channel
        restart = (False, False, k == 404, False)
        a, b = (c.step(noisy, sp, None, restart) for c in (fast, full))
        ra, rb = a.record(), b.record()
        records[k] = ra
        assert repr(ra) == repr(rb), f"step {k} differs"
        adopted += bool(ra["adaptation_changed"])
        moved = [c.between_cycles() for c in (fast, full)]
        assert moved[0] == moved[1], f"between cycles after step {k}"
        switched += moved[0]
        if moved[0]:
            switches.append(k)
        # between this between_cycles and the next step: what an operator or a replay does
        if k in (150, 450, 700):
            for c in (fast, full):
                c.reset()
            saw.add("reset")
        elif k % 97 == 0 and k:
            action = ("adopt", "revert", "freeze", "resume")[(k // 97) % 4]
            answers = [_operator(c, action) for c in (fast, full)]
            assert answers[0] == answers[1], (k, action, answers)
            saw.add(action if not answers[0].startswith("refused") else "refused")
        elif k in (520, 800) and switches:
            # a replay resumes from a record of its log after which the daemon re-linearised (its target is
            # beyond the threshold of its operating point: the switch is owed between cycles); at 520 a log
            # without the operating point nor the model's split (a daemon without adaptation: resume_from
            # takes the configured point and keeps the model); at 800 it follows that log too
            then = records[switches[-1]]
            for c in (fast, full):
                c.resume_from(then["estimate_m"], then["disturbance_m"], then["controller_flows_m3s"], sp,
                              operating_flows_m3s=None if k == 520 else then["operating_flows_m3s"],
                              output_disturbance_m=then["output_disturbance_m"],
                              target_levels_m=then["target_levels_m"],
                              model_gamma=None if k == 520 else then["model_gamma"],
                              model_outlets_m2=then["model_outlets_m2"], adaptation_frozen=then["adaptation_frozen"])
                if k == 800:
                    c.follow_log(then["model_gamma"], then["model_outlets_m2"])
            saw.add("resume")
        elif k == 860:  # a log to follow whose daemon had adopted another split: its adoption is owed
            for c in (fast, full):
                c.follow_log([0.38, 0.33], None)
            saw.add("follow")
        pumped = a.flows_m3s
        h = integrate(h, pumped, truth, period)
    assert switched >= 3 and adopted >= 1, (switched, adopted)  # re-linearisations and an adoption between cycles
    assert {"coast", "reset", "resume", "follow", "freeze", "revert"} <= saw, saw


def test_the_lqr_steps_as_before_after_between_cycles():
    # the LQR has nothing between cycles (between_cycles: False) and no skip: its steps with and without
    # the runner's call are the same
    config = parse_config({})
    ran, stepped = build_controller(config, "lqr"), build_controller(config, "lqr")
    truth = config.model.tanks().with_changes(**TRUTH)
    h = (0.06, 0.05, 0.05, 0.04)
    for k in range(60):
        sp = (0.0935, 0.0675) if k < 30 else (0.12, 0.055)
        a, b = ran.step(list(h), sp), stepped.step(list(h), sp)
        assert repr(a.record()) == repr(b.record()), k
        assert ran.between_cycles() is False
        h = integrate(h, a.flows_m3s, truth, config.controller.period_s)
