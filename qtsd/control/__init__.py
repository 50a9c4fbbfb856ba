"""The control math: pure functions and small objects, no I/O and no clock.

model.py       the operating point, the scaled discrete model, the offset-free checks, re-linearisation
observer.py    the augmented-model observer (Kalman or pole placement, filter form)
target.py      the steady-state target (17), and a constrained (lexicographic) least-squares target at a limit
mpc.py         the condensed QP, set up once in PIQP and updated each cycle
active_set.py  a QP's exact solution from a guessed active set, and its KKT certificate
riccati.py     the discrete Riccati equation by doubling, for a rebuild between two cycles
adaptation.py  the online estimate of gamma_a and gamma_b (intervals, excitation) and what adopting it would change
controller.py  OffsetFreeMpc and SaturatedLqr: step(levels, setpoint) -> flows and all it computed; between_cycles()
"""

from qtsd.control.controller import OffsetFreeMpc, SaturatedLqr, StepResult, build_controller
from qtsd.control.model import LinearModel, build_linear_model

__all__ = ["OffsetFreeMpc", "SaturatedLqr", "StepResult", "build_controller", "LinearModel", "build_linear_model"]
