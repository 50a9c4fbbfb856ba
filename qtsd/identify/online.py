"""`qtsd identify --online LOG`: the online split estimator (qtsd/control/adaptation.py) over a log.

It is fed what the controller was fed, cycle by cycle: the levels the safety layer trusted
(``estimator_levels_m``) and the flows the pumps had in the period before (``previous_flows_m3s``),
on the model of the log's own configuration; a controller reset starts a new window, as it does in
the controller. The samples' times are the records' ``t_s``, so a skipped deadline breaks the window
here where the controller, which has no clock, cannot see it.
"""

from __future__ import annotations

import math

from qtsd.control.adaptation import EXCITATION_MIN_M, OUTLET_EXCITATION_MIN_M, SplitEstimate, SplitEstimator, advise
from qtsd.recording.reader import read_run


def trace(path) -> tuple[list[SplitEstimate], object]:
    """Every window's fit over the log at ``path``, and the run."""
    run = read_run(path)
    estimator = SplitEstimator(run.config.model.tanks(), run.config.controller.period_s, outlets=True)
    fits = []
    for c in run.cycles:
        levels = c.get("estimator_levels_m") or [math.nan] * 4
        fit = estimator.add(float(c["t_s"]), levels, c.get("previous_flows_m3s"))
        if fit is not None:
            fits.append(fit)
        if c.get("controller_reset"):
            estimator.restart()
    return fits, run


def describe_fit(fit: SplitEstimate) -> str:
    """One line of the trace: time, the ratios (and, when the estimator had them, the outlets a2 and a4) with
    their intervals, the excitation."""
    ex = "/".join(f"{v * 1e3:.1f}" for v in fit.excitation_m)
    outflow = "" if fit.outlet_excitation_m is None else "/".join(f"{v * 1e3:.1f}" for v in fit.outlet_excitation_m)
    if not fit.excited:
        # each figure against its own floor: the pumps' 2 mm, the outflows' 1 mm (adaptation.py)
        outflow = outflow and f", outflow {outflow} mm (a2/a4, floor {OUTLET_EXCITATION_MIN_M * 1e3:g} mm)"
        return (f"{fit.t_s:8.0f} s  not informative: excitation {ex} mm (pump A/B, floor "
                f"{EXCITATION_MIN_M * 1e3:g} mm){outflow}")
    mark = "confident" if fit.confident else "wide"
    outlets = ""
    if fit.outlet_areas_m2 is not None:
        (a2, a4), (w2, w4) = fit.outlet_areas_m2, fit.outlet_half_widths_m2 or (math.inf, math.inf)
        outlets = f"  a2 {a2 * 1e6:.3f} +- {w2 * 1e6:.3f}  a4 {a4 * 1e6:.3f} +- {w4 * 1e6:.3f} mm^2"
        outflow = outflow and f"  outflow {outflow} mm"
    return (f"{fit.t_s:8.0f} s  gamma_a {fit.gamma_a:.3f} +- {fit.half_width_a:.3f}  gamma_b {fit.gamma_b:.3f} +- "
            f"{fit.half_width_b:.3f}{outlets}  excitation {ex} mm{outflow}  {mark}")


def online_report(paths) -> list[str]:
    """The trace of each log, and what adopting its last informative window would change."""
    lines = []
    for path in paths:
        fits, run = trace(path)
        model = run.config.model
        lines.append(f"{path}: {len(run.cycles)} cycles; the model's gamma_a {model.gamma_a:.3f}, "
                     f"gamma_b {model.gamma_b:.3f}; windows of the last "
                     f"{SplitEstimator(model.tanks(), run.config.controller.period_s).window} cycles, 95 % intervals")
        if not fits:
            lines.append("  no window: the log holds no run of trusted levels and known flows long enough to fill one")
            continue
        lines.extend("  " + describe_fit(f) for f in fits)
        standing = next((f for f in reversed(fits) if f.excited), None)
        lines.append("  " + advise(model.gamma_a, model.gamma_b, standing, model.outlet_areas_m2).sentence)
    return lines
