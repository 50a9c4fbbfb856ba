"""What the runner takes, as typing.Protocol: the controller, the recorder and the clock.

The runner and the cycle depend on these shapes, not on classes: the MPC and
the saturated LQR are controllers, the MCAP writer, the daemon's guarded file
and NoRecorder are recorders, the virtual and the monotonic clocks are clocks.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, Sequence, runtime_checkable

if TYPE_CHECKING:
    from qtsd.runtime.clock import Start


@runtime_checkable
class Controller(Protocol):
    """Levels in, pump flows out (qtsd.control): pure, no I/O, no clock."""

    def step(self, levels_m: Sequence[float], setpoint_m: Sequence[float], applied_flows_m3s=None,
             restart=None) -> Any:
        """One period: the estimate, the target and the move (a StepResult with ``record()``)."""

    def coast(self, applied_flows_m3s=None) -> None:
        """A period without a measurement: the estimate runs on the model alone."""

    def reset(self) -> None:
        """Start the estimate afresh from the next measurement."""

    def between_cycles(self) -> None:
        """Work that can wait until the outputs are written (a re-linearisation's rebuild)."""


@runtime_checkable
class Recorder(Protocol):
    """Where the run goes: one message per topic and time, events, commits (the daemon's also says its
    ``fault``, which its observer reads; closing is the caller's, after the loop)."""

    def write(self, topic: str, t_s: float, message: dict) -> None:
        """One message on ``topic`` at plant time ``t_s``."""

    def event(self, t_s: float, kind: str, detail: str, data: dict | None = None) -> None:
        """One /qtsd/event."""

    def commit(self) -> None:
        """Make what was written so far survive a crash."""


@runtime_checkable
class Clock(Protocol):
    """Where the k-th cycle starts, in plant seconds (qtsd.runtime.clock)."""

    realtime: bool  # the monotonic clock: cycles take wall time, and the loop can be late
    paced: bool  # the simulated plant waits for the loop
    period_s: float

    def plant_time_s(self) -> float:
        """Plant seconds since the start."""

    def begin(self, k: int) -> Start:
        """Get to cycle k's start and say when it is."""

    def timing(self, k: int, started: Start) -> dict | None:
        """The record's timing fields of cycle k; None on a virtual clock."""

    def missed_after(self, k: int, now: float | None = None) -> int:
        """Deadlines after cycle k that have passed by ``now`` (monotonic; default: now), skipped."""

    def plant_held_s(self, now: float | None = None) -> float:
        """Plant seconds a paced plant has waited for the loop."""
