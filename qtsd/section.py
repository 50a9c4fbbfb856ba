"""The base of every configuration section, and the voltage bounds the driver sections share.

It imports nothing of qtsd, so that each driver module can keep its own
section beside it (drivers/) while qtsd.config builds the `[driver]` union
from the driver registry, without an import cycle.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

OUTPUT_MIN_V, OUTPUT_MAX_V = -10.0, 10.0  # the widest analog output of the supported DAQs (+-10 V)

Volts = Annotated[float, Field(ge=OUTPUT_MIN_V, le=OUTPUT_MAX_V)]


class Section(BaseModel):
    """The strict base of every configuration section: unknown keys and wrong types are refused by name."""

    # inf and nan are valid TOML floats but never a valid plant number. Strict: a string or a
    # boolean is never taken for a number ("4", true), nor a number for a boolean; an integer
    # is still a valid float (TOML writes `period_s = 4`).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class BaseDriverSection(Section):
    """A `[driver]` table: ``kind`` names the driver (a Literal in each driver's own section)."""

    kind: str

    def check_with(self, config) -> None:
        """A rule between this table and the rest of ``config`` (raise ValueError); none unless a driver has one."""
