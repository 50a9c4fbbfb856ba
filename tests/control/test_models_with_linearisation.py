"""The disturbance models and the successive linearisation together (two branches of issue 12 met here).

An input disturbance enters where the flows do (B_d = B), so a re-linearised model must carry the new
B as its B_d; the state and output models keep theirs. Each combination must stay offset-free.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.control.model import linear_model_at
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "gamma-mismatch.toml"


@pytest.mark.parametrize("model", ["state", "input", "output"])
def test_each_disturbance_model_stays_offset_free_when_the_model_is_re_linearised(model):
    config = parse_config({"observer": {"disturbance_model": model}, "model": {"linearisation": "target"}})
    run = run_scenario(load_scenario(SCENARIO), config, "mpc")
    for seg in run.segments:  # gamma 0.35/0.30 against the model's 0.40/0.35, noise-free: the 0.1 mm
        assert abs(seg.offset_h2_m) < 1e-4 and abs(seg.offset_h4_m) < 1e-4, (model, seg)
    assert run.worst_level_violation_m == 0.0 and run.failed_solves == 0


def test_a_re_linearised_input_model_takes_the_new_b_as_its_disturbance_matrix():
    config = parse_config({"observer": {"disturbance_model": "input"}})
    from qtsd.control.model import build_linear_model

    model = build_linear_model(config)
    moved = linear_model_at(model, config.model.tanks(), config.limits, [1.2e-5, 1.0e-5])
    assert not np.allclose(moved.B, model.B)  # a different operating point, a different B
    assert np.array_equal(moved.Bd, moved.B)
    state = build_linear_model(parse_config({}))
    assert np.array_equal(linear_model_at(state, config.model.tanks(), config.limits, [1.2e-5, 1.0e-5]).Bd, state.Bd)
