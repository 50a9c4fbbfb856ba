"""The output modes: who decides what reaches the pumps.

A ``str`` enum, so a mode compares, prints and serialises as its name: the
log, the status and the control protocol hold the same strings as before. At the ground of the layers:
the safety layer decides the mode, the runtime and `qtsd ctl` name it.
"""

from __future__ import annotations

from enum import StrEnum


class Mode(StrEnum):
    """Who decides what reaches the pumps; the value is the name the log and the protocol use."""

    AUTO = "auto"  # the controller
    MANUAL = "manual"  # the operator's flows
    SAFE = "safe"  # the safe flows, acknowledged by the driver
    SAFE_UNCONFIRMED = "safe_unconfirmed"  # the safe state was asked for and the driver did not acknowledge it
    HOLD = "hold"  # auto, but the safety layer holds the flows of a measured steady state (model_gain_mismatch)


OPERATOR_MODES = (Mode.AUTO, Mode.MANUAL, Mode.SAFE)  # what `qtsd ctl mode` may ask for
