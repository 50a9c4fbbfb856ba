"""The target's nine flow-bound KKT maps, solved at the design by one np.linalg.solve per size (active-cycles,
b7972db), against each set's map solved alone (TargetCalculator._kkt_map, the general path a cycle takes for
any other active set): the same sets, in the same order, and the same arrays to the bit, for every
disturbance model, at operating points across the flow range (a re-linearisation builds a calculator at each)
and with the adopted split of Table II's mismatch (an adoption builds one too)."""

from __future__ import annotations

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.control.model import linear_model_at
from qtsd.control.target import TargetCalculator

MIXED = {"disturbance_model": "mixed",
         "disturbance_matrix": [[1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]],
         "output_disturbance_matrix": [[0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]]}


@pytest.mark.parametrize("observer", [{}, {"disturbance_model": "input"}, {"disturbance_model": "output"}, MIXED])
def test_the_flow_bound_maps_solved_together_are_each_solved_alone(observer):
    config = parse_config({"observer": observer})
    ctl = build_controller(config, "mpc")
    lim = config.limits
    tanks = config.model.tanks()
    models = [ctl.model]
    for flows in ((3e-6, 4e-6), (1.2e-5, 6e-6), (lim.flow_max_m3s, lim.flow_min_m3s + 1e-7)):
        models.append(linear_model_at(ctl.model, tanks, lim, np.array(flows)))
    models.append(linear_model_at(ctl.model, tanks.with_changes(gamma_a=0.40, gamma_b=0.35), lim,
                                  ctl.model.operating_flows_m3s))
    tracking = np.diag(ctl.weights.Q)[[1, 3]]
    for model in models:
        calc = TargetCalculator(model, tracking)
        sets = [np.array(lower_or_upper_0 + lower_or_upper_1 + (12, 13, 14, 15))  # one flow on a limit, or both
                for lower_or_upper_0 in ((), (8,), (10,)) for lower_or_upper_1 in ((), (9,), (11,))]
        assert list(calc._kkt_maps) == [w.tobytes() for w in sets]
        for key, (per_q1, k) in calc._kkt_maps.items():
            alone = calc._kkt_map(np.frombuffer(key, dtype=np.int64))
            assert alone is not None and alone[1] == k
            assert alone[0].tobytes() == per_q1.tobytes() and alone[0].shape == per_q1.shape, key
