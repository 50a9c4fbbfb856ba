"""The paper's Section II.B: identification experiments, their dry runs and their fits.

experiments.py  the set-ups and manual pump schedules of each experiment
rehearse.py     a dry run of one experiment in manual mode, logged like a real run
fits.py         least squares with confidence intervals (Student's t)
analyse.py      the physics of each fit, and the checks that refuse a bad log
report.py       `qtsd identify LOG...`: all fits in order, and the TOML snippet
"""

from qtsd.identify.experiments import EXPERIMENTS, plan
from qtsd.identify.rehearse import rehearse
from qtsd.identify.report import identify, toml_snippet

__all__ = ["EXPERIMENTS", "plan", "rehearse", "identify", "toml_snippet"]
