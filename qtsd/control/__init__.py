"""The control math: pure functions and small objects, no I/O and no clock."""

from .controller import OffsetFreeMpc, SaturatedLqr, StepResult, build_controller
from .model import LinearModel, build_linear_model

__all__ = ["OffsetFreeMpc", "SaturatedLqr", "StepResult", "build_controller", "LinearModel", "build_linear_model"]
