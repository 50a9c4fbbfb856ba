"""The paper's Section II.B: identification experiments, their dry runs and their fits.

experiments.py  the set-ups and manual pump schedules of each experiment
rehearse.py     a dry run of one experiment in manual mode, logged like a real run
fits.py         least squares with confidence intervals (Student's t)
analyse.py      the physics of each fit, and the checks that refuse a bad log
report.py       `qtsd identify LOG...`: all fits in order, and the TOML snippet
online.py       `qtsd identify --online LOG`: the online split estimator's trace over a log
"""

import sys
import types

# Loaded on first use (PEP 562): `qtsd --help` reads the experiments' names from experiments.py, and
# must not pay for the fits' scipy.stats (about a second) to do so.
_HOME = {"EXPERIMENTS": "experiments", "plan": "experiments", "identify": "report", "toml_snippet": "report"}

__all__ = ["EXPERIMENTS", "plan", "rehearse", "identify", "toml_snippet"]


def __getattr__(name: str):
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)


class _Package(types.ModuleType):
    """``qtsd.identify.rehearse`` is the function, as it was when this package imported it eagerly: the
    import system's binding of the submodule of that name, on its first load, is ignored."""

    @property
    def rehearse(self):
        from qtsd.identify.rehearse import rehearse

        return rehearse

    @rehearse.setter
    def rehearse(self, value) -> None:
        pass


sys.modules[__name__].__class__ = _Package
