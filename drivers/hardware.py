"""What every hardware driver's `[driver]` table shares: oversampling of the four inputs, distinct channels."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from qtsd.section import BaseDriverSection

Channel = Annotated[int, Field(ge=0, le=255)]
FourChannels = Annotated[list[Channel], Field(min_length=4, max_length=4)]
TwoChannels = Annotated[list[Channel], Field(min_length=2, max_length=2)]


class HardwareDriverSection(BaseDriverSection):
    """What every hardware driver shares: oversampling of the four inputs."""

    # Reads per channel per cycle, combined by ``oversampling_filter``; 1 = no oversampling.
    oversampling: Annotated[int, Field(ge=1, le=1000)] = 1
    oversampling_filter: Literal["mean", "median"] = "median"

    @model_validator(mode="after")
    def _distinct_channels(self):
        for name in ("input_channels", "output_channels"):
            chans = getattr(self, name, None)
            if chans is not None and len(set(chans)) != len(chans):
                raise ValueError(f"{name} must be distinct, got {chans}")
        return self
