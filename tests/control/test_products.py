"""The controller's cheaper calls give the very floats and results of the ones they replace (issue 21).

- ``mat_vec(M)``: ndarray.dot in place of ``@`` for a C-contiguous matrix. Both make the same BLAS
  call for a matrix and a vector, so they must agree to the bit on the matrices a step multiplies by,
  for every design kind, on vectors of every scale, with zeros of both signs, NaN and infinities. A
  matrix that is not C-contiguous keeps ``@``: for a strided matrix ndarray.dot makes another BLAS call,
  whose sums round otherwise (numpy 2.4: about nine in ten random products differ in their last bits).
- ``frozen_made``: a StepResult, QpSolution or Target made without the dataclass's __init__ is the one
  __init__ makes from the same values, and as frozen.
- ``scaled_deviation`` (LinearModel.measured_x, applied_u): the step's two conversions in floats are
  numpy's ``(np.asarray(v, dtype=float) - origin) * scale`` to the bit, on tuples, lists and arrays, with
  NaN, infinities, zeros of both signs, integers, float32 and None (a lost level: numpy's way), and say
  "finite" only when every entry is.
- ``between_cycles`` run by the runner after a step and not again by the next step: the records of a
  controller stepped so are those of one only stepped (as a replay steps), through re-linearisations.
- ``scipy_dare``: scipy's Riccati solution kept per exact arguments is scipy's, to the bit, a fresh copy
  each time, and another argument (one value, or only its layout) is solved again.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.control.controller import StepResult
from qtsd.control.model import frozen_made, mat_vec, plain_defaults
from qtsd.control.mpc import QpSolution
from qtsd.control import riccati
from qtsd.control.target import Target

DESIGNS = {
    "state": {},
    "input": {"observer": {"disturbance_model": "input"}},
    "output": {"observer": {"disturbance_model": "output"}},
    "poles": {"observer": {"design": "poles", "poles": [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85]}},
}


def _vectors(n: int, rng) -> list[np.ndarray]:
    """Random vectors over twelve decades, and the awkward ones: zeros of both signs, NaN, infinities."""
    out = [rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 6, n) for _ in range(300)]
    special = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1e308, -1e-308, 5e-324])
    out += [rng.choice(special, n) for _ in range(50)]
    out += [np.where(rng.random(n) < 0.3, rng.choice(special, n), rng.standard_normal(n)) for _ in range(50)]
    return out


def _step_matrices(config_data: dict) -> dict[str, np.ndarray]:
    ctl = build_controller(parse_config(config_data), "mpc")
    d, m, t, q = ctl.observer_design, ctl.model, ctl.targets, ctl.qp
    return {"Aa": d.Aa, "Ba": d.Ba, "Ca": d.Ca, "M": d.M, "Bd": m.Bd, "Cd": m.Cd, "from_d": t._from_d,
            "from_r": t._from_r, "plan_gap": q._plan_gap}


@pytest.mark.parametrize("design", DESIGNS)
def test_mat_vec_gives_the_bits_of_matmul_on_every_matrix_a_step_multiplies_by(design):
    rng = np.random.default_rng(21)
    differ = []
    for name, matrix in _step_matrices(DESIGNS[design]).items():
        times = mat_vec(matrix)
        for v in _vectors(matrix.shape[1], rng):
            with np.errstate(all="ignore"):
                if times(v).tobytes() != (matrix @ v).tobytes():
                    differ.append(name)
                    break
    assert not differ, f"{design}: mat_vec differs from @ for {differ}"


def test_mat_vec_keeps_matmul_for_a_strided_matrix():
    """The one layout whose ndarray.dot rounds otherwise (the module's docstring): mat_vec gives @'s bits there."""
    rng = np.random.default_rng(4)
    big = rng.standard_normal((24, 24)) * 10.0 ** rng.uniform(-5, 5, (24, 24))
    strided = big[:12, :12].T  # not C-contiguous
    vectors = _vectors(12, rng)
    with np.errstate(all="ignore"):
        dot_differs = sum(strided.dot(v).tobytes() != (strided @ v).tobytes() for v in vectors)
        kept = all(mat_vec(strided)(v).tobytes() == (strided @ v).tobytes() for v in vectors)
    assert dot_differs > 0, "ndarray.dot rounds as @ does here too: the fallback would not be needed"
    assert kept


def _values(cls) -> dict:
    """A value of the right kind for every field of ``cls``, none of them the default."""
    rng = np.random.default_rng(7)
    values = {}
    for f in dataclasses.fields(cls):
        if f.type in ("bool", "bool | None"):
            values[f.name] = True
        elif f.type in ("int",):
            values[f.name] = 3
        elif f.type in ("float",):
            values[f.name] = 0.25
        elif "str" in f.type and "tuple" not in f.type:
            values[f.name] = f"{f.name} given"
        elif "tuple" in f.type:
            values[f.name] = ("h2",)
        else:
            values[f.name] = rng.standard_normal(3)
    return values


@pytest.mark.parametrize("cls", [StepResult, QpSolution, Target], ids=lambda c: c.__name__)
def test_frozen_made_is_what_the_constructor_makes(cls):
    values = _values(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    # every field given; and only those without a plain default (the rest from frozen_made's defaults)
    minimal = {k: v for k, v in values.items() if fields[k].default is dataclasses.MISSING}
    for given in (values, minimal):
        made, built = frozen_made(cls, plain_defaults(cls), given), cls(**given)
        for f in dataclasses.fields(cls):
            a, b = getattr(made, f.name), getattr(built, f.name)
            assert type(a) is type(b) and repr(a) == repr(b), f"{cls.__name__}.{f.name}: {a!r} against {b!r}"
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(made, dataclasses.fields(cls)[0].name, None)


def test_scipy_dare_keeps_scipys_solution_per_exact_arguments(monkeypatch):
    from scipy.linalg import solve_discrete_are

    calls = []
    monkeypatch.setattr(riccati, "_kept", {})
    monkeypatch.setattr(riccati, "solve_discrete_are", lambda *a: calls.append(a) or solve_discrete_are(*a))
    ctl = build_controller(parse_config({}), "mpc")
    m, w = ctl.model, ctl.weights
    riccati._kept.clear()  # the design's own two
    calls.clear()
    first = riccati.scipy_dare(m.A, m.B, w.Q, w.R)
    again = riccati.scipy_dare(m.A, m.B, w.Q, w.R)
    assert len(calls) == 1 and again is not first and again.tobytes() == first.tobytes()
    assert first.tobytes() == solve_discrete_are(m.A, m.B, w.Q, w.R).tobytes()
    again[0, 0] = 1e9  # a caller's copy: the kept one stays
    assert riccati.scipy_dare(m.A, m.B, w.Q, w.R).tobytes() == first.tobytes()
    R = w.R.copy()
    R[0, 0] *= 1.0 + 1e-15
    riccati.scipy_dare(m.A, m.B, w.Q, R)
    riccati.scipy_dare(np.asfortranarray(m.A), m.B, w.Q, w.R)  # the same values in another layout
    assert len(calls) == 3


def test_a_setpoint_passed_again_as_the_same_tuple_steps_as_a_fresh_one():
    """The step keeps the setpoint's array and r of (17) while it is given the very same tuple (the
    operator's, most cycles): its flows and record are those of a step given a new tuple each time,
    through a setpoint step, a NaN setpoint (held), a reset and a list (a replay's record)."""
    from qtsd.plant.physics import integrate

    config = parse_config({})
    kept, fresh = build_controller(config, "mpc"), build_controller(config, "mpc")
    truth = config.model.tanks().with_changes(gamma_a=0.40, gamma_b=0.35)
    first, second, odd = (0.0935, 0.0675), (0.11, 0.05), (float("nan"), 0.06)
    script = [first] * 40 + [second] * 40 + [odd] * 5 + [second] * 20 + ["reset"] + [first] * 20 + [[0.1, 0.07]] * 5
    h, held = (0.06, 0.05, 0.05, 0.04), first
    for k, sp in enumerate(script):
        if sp == "reset":
            kept.reset()
            fresh.reset()
            continue
        a = kept.step(np.array(h), sp)
        fresh._r_of, fresh._setpoint._given = (None, None, None), None  # the reference keeps nothing
        b = fresh.step(np.array(h), (sp[0], sp[1]) if isinstance(sp, tuple) else list(sp))  # a new object each step
        assert repr(a.record()) == repr(b.record()), f"step {k} (setpoint {sp}) differs"
        if all(np.isfinite(sp)):
            held = sp
        if not a.target_clipped:  # (17)'s target is the setpoint in force (a NaN one: the last finite one)
            assert np.allclose(a.target_levels_m[[1, 3]], held, rtol=0, atol=1e-12), f"step {k}: {a.target_levels_m}"
        h = integrate(h, a.flows_m3s, truth, config.controller.period_s)


def test_scaled_deviation_is_numpys_conversion_to_the_bit():
    model = build_controller(parse_config({}), "mpc").model
    rng = np.random.default_rng(7)
    for convert, ours, n in ((model.x_from_levels, model.measured_x, 4), (model.u_from_flows, model.applied_u, 2)):
        cases = []
        for v in _vectors(n, rng):
            cases += [tuple(v.tolist()), v.tolist(), v, [np.float64(x) for x in v], v.astype(np.float32)]
        cases += [(1, 0, 2, -3)[:n], (True, 0.1, 0.1, 0.1)[:n], [None, 0.1, 0.1, 0.1][:n], ("0.1", 0.1, 0.1, 0.1)[:n]]
        for values in cases:
            with np.errstate(all="ignore"):
                expected = convert(values)  # (np.asarray(values, dtype=float) - origin) * scale
                got, finite = ours(values)
            assert got.dtype == np.float64 and got.tobytes() == expected.tobytes(), values
            assert not finite or np.isfinite(expected).all(), values
            if np.isfinite(expected).all() and np.abs(expected).max() < 1e300:
                assert finite, values
        for other in ([0.1] * (n - 1), [0.1] * (n + 1), np.ones((2, n + 1)), np.ones((3, n))):  # numpy's way
            try:
                expected = convert(other)
            except ValueError:
                with pytest.raises(ValueError):
                    ours(other)
            else:
                assert ours(other)[0].tobytes() == expected.tobytes()
    # a lost level (None) is numpy's NaN, and not finite
    got, finite = model.measured_x([None, 0.1, 0.1, 0.1])
    assert np.isnan(got[0]) and not finite


def test_a_step_after_the_runners_between_cycles_is_a_step_that_runs_them_itself():
    """The runner calls between_cycles after each cycle; the next step then does not run it again. Its flows
    and records are those of a controller only stepped (a replay's, a bench's), which runs it in each step:
    through setpoint steps that re-linearise the model, a reset and a failed channel."""
    from qtsd.plant.physics import integrate

    config = parse_config({"model": {"linearisation": "target"}})
    runner_like, stepped = build_controller(config, "mpc"), build_controller(config, "mpc")
    truth = config.model.tanks().with_changes(gamma_a=0.40, gamma_b=0.35)
    h, switched = (0.06, 0.05, 0.05, 0.04), 0
    for k in range(160):
        sp = (0.0935, 0.0675) if k < 50 else (0.13, 0.05) if k < 100 else (0.07, 0.09)
        if k == 120:
            runner_like.reset()
            stepped.reset()
        levels = [h[0], h[1], float("nan") if 130 <= k < 134 else h[2], h[3]]
        a, b = runner_like.step(levels, sp), stepped.step(levels, sp)
        assert repr(a.record()) == repr(b.record()), f"step {k} differs"
        switched += runner_like.between_cycles()
        h = integrate(h, a.flows_m3s, truth, config.controller.period_s)
    assert switched >= 2  # the setpoint steps re-linearised the model between cycles
