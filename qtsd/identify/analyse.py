"""Section II.B from logs: the outlet areas, the split ratios and the pump calibration.

Each fit works on the stretches of a log where the pumps held one manual
command, reads the levels in SI and returns estimates with a confidence
interval and the fit's residual. A log that cannot hold the experiment (the
pumps were running, the wall was in, the outlet open, too few readings, no
working sensor) is refused with one QtsdError that says what was wrong.

Physics (ERRATA.md):
- drain test, wall removed: sqrt(h) = sqrt(h0) - a2 sqrt(2g) t / (2 (A1 + A2)), eq. (2);
- wall test, pump A off: dh1/dt = -(a1/A1) sqrt(2g (h1 - h2)), eq. (3), fitted
  in its integral form (see fit_wall for why the outlet of T2 stays open);
- pump calibration, both outlets shut: the water in the rig, sum A_i h_i,
  rises at exactly the pump flow whatever the splits and holes are;
- steady state (5): the flow through each hole follows from the levels, and
  the mass balance of each tank gives (1 - ga) q1 = f1, ga q1 = f4 - f3,
  (1 - gb) q2 = f3, gb q2 = f2 - f1: two equations per state for each gamma.

A stopped pump is driven at 0 V (qtsd.plant.signals.volts_for_flow), so it
delivers nothing whatever its dead zone: the fits need no term for a
"stopped" pump's flow, and so keep the intervals that such a term would
widen for every rig. What they do instead is look for that flow: the drain
and pump fits each test the term an unmodelled constant flow would add
(fit_drain, fit_pumps; fit_wall says why it does not) and, when the data show it, say so in the
Result's note (a log written while pumps were stopped at their zero-flow
voltage, a DAQ whose range starts above 0 V, water coming in by a valve).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qtsd.config import Config
from qtsd.errors import QtsdError
from qtsd.recording.reader import field_array
from qtsd.mode import Mode
from qtsd.identify.fits import (NOTE_CONFIDENCE, Estimate, least_squares, line_fit, proportional_fit, ratio_of,
                                shared_fit, shared_slope_fit, significant)
from qtsd.plant.signals import STOP_V

DRAIN_MIN_LEVEL_M = 0.010  # below 10 mm the noise of sqrt(h) and the outlet's entry losses dominate
WALL_MIN_DIFF_M = 0.005  # h1 - h2 below 5 mm is within a few sensor noise levels of zero
MERGED_GAP_M = 0.003  # with the wall out, both sensors see one surface: 0.7 mm noise on the gap, ~1 mm offsets
MIN_READINGS = 10  # fewer readings than this give no trustworthy interval
SETTLE_WINDOW_S = 200.0  # a steady state is judged, and averaged, over the last 200 s of a hold
SETTLED_DRIFT_M = 0.001  # a level that still moves 1 mm over that window has not settled
STILL_DRIFT_M = 0.002  # the water of the rig may move this little with both pumps stopped
OVERFLOW_MARGIN_M = 0.002
# Below this an unmodelled flow is not worth a note even when the data are sure of it: 1e-8 m^3/s
# is 0.25 % of the lower flow limit (4.15e-6 m^3/s), and moves a tank by 0.2 mm in a minute.
UNMODELLED_FLOW_MIN_M3S = 1e-8


@dataclass(frozen=True)
class Result:
    """One identified number, ready for the report and the TOML snippet."""

    name: str  # a1..a4, gamma_a, gamma_b, flow_per_volt_A/B, zero_flow_voltage_A/B
    estimate: Estimate
    unit: str
    residual_rms: float  # RMS of the fit's residual, in residual_unit
    residual_unit: str
    readings: int
    source: str  # the log(s) and the experiment
    note: str | None = None  # what the residuals show that the fit's physics leaves out (one line)
    covariances: tuple[tuple[str, float], ...] = ()  # with the other numbers of the same fit, by name


@dataclass
class Series:
    """The manual-mode cycles of one log as arrays (SI)."""

    where: str
    config: Config
    t_s: np.ndarray
    levels_m: np.ndarray  # n x 4, NaN where a sensor failed
    output_v: np.ndarray  # n x 2, what the outputs were told
    flows_m3s: np.ndarray  # n x 2, the commanded flows under the log's pump calibration
    manual: np.ndarray  # n, bool


@dataclass(frozen=True)
class Stretch:
    """Readings that one constant manual command governed (its cycles and the next reading)."""

    rows: np.ndarray
    output_v: tuple[float, float]
    flows_m3s: tuple[float, float]



def series_of(run, where: str, from_s: float | None = None, to_s: float | None = None) -> Series:
    """The cycles of a log, or of the part from_s..to_s (inclusive) that one experiment took."""
    cycles = [c for c in run.cycles
              if (from_s is None or c["t_s"] >= from_s) and (to_s is None or c["t_s"] <= to_s)]
    if not cycles:
        raise QtsdError(f"{where}: the log has no cycles" + ("" if from_s is None else " in that experiment"))
    manual = np.array([c.get("mode") == Mode.MANUAL for c in cycles])
    if not manual.any():
        seen = ", ".join(sorted({str(c.get("mode")) for c in cycles}))
        raise QtsdError(f"{where}: no cycle in manual mode (the log's modes: {seen}); the identification "
                        "experiments run with the pumps set by the operator (qtsd ctl mode manual --flows A B)")
    return Series(where, run.config, np.array([c["t_s"] for c in cycles], float), field_array(cycles, "levels_m", 4),
                  field_array(cycles, "output_v", 2), field_array(cycles, "pump_flow_m3s", 2), manual)


def stretches(s: Series) -> list[Stretch]:
    """Runs of manual cycles with one output command. The reading of the cycle after the
    last one is included: it was taken before the next command reached the pumps."""
    out, i, n = [], 0, len(s.t_s)
    while i < n:
        if not s.manual[i] or not np.all(np.isfinite(s.output_v[i])):
            i += 1
            continue
        j = i
        while j + 1 < n and s.manual[j + 1] and np.array_equal(s.output_v[j + 1], s.output_v[i]):
            j += 1
        rows = np.arange(i, min(j + 2, n))
        out.append(Stretch(rows, tuple(s.output_v[i]), tuple(s.flows_m3s[i])))
        i = j + 1
    return out


def _pumps_off(s: Series, what: str) -> list[Stretch]:
    off = [st for st in stretches(s) if st.flows_m3s == (0.0, 0.0)]
    if not off:
        raise QtsdError(f"{s.where}: no stretch with both pumps stopped in manual mode; {what} runs with the pumps off")
    return off


def _check_no_overflow(s: Series, rows, tanks):
    top = s.config.model.tank_height_m
    for i in tanks:
        h = s.levels_m[rows, i]
        if np.any(h >= top - OVERFLOW_MARGIN_M):
            t = s.t_s[rows][np.argmax(h >= top - OVERFLOW_MARGIN_M)]
            raise QtsdError(f"{s.where}: T{i + 1} reached the top ({top * 1e3:.0f} mm) at t = {t:.0f} s; water was "
                            "lost over the rim, so the test is void: fill less")


def _sqrt_fit_result(name, segments, factor, unit, source):
    """Shared-slope fit of sqrt(y) in t; the estimate is factor * slope; residual in metres."""
    fit = shared_slope_fit(segments)
    level_residual = np.concatenate([
        y**2 - np.maximum(b + fit.slope.value * t, 0.0) ** 2  # back from sqrt(h) to h
        for (t, y, _), b in zip(segments, fit.intercepts)
    ])
    return fit, Result(name, fit.slope.scaled(factor), unit, float(np.sqrt(np.mean(level_residual**2))), "m",
                       fit.samples, source)


def _stopped_at_v(s: Series, used: list[Stretch]) -> dict[str, float]:
    """The highest drive, per pump, of the stretches used in which that pump was stopped."""
    out = {}
    for st in used:
        for j, pump in enumerate("AB"):
            if st.flows_m3s[j] == 0.0 and math.isfinite(st.output_v[j]):
                out[pump] = max(out.get(pump, -math.inf), st.output_v[j])
    return out


def _unmodelled_note(kind: str, where: str, flow: Estimate, moves: float, stopped_v: dict[str, float],
                     biased: str) -> str | None:
    """One line when ``flow`` (an unmodelled constant flow the fit estimated beside its physics) is
    there beyond doubt and large enough to matter; None otherwise. ``moves``: how far taking the
    flow in would move the number the fit gives, in half-widths of its interval; below 1 the
    number stands whatever the flow is, and a note would only alarm."""
    if not (significant(flow) and abs(flow.value) > UNMODELLED_FLOW_MIN_M3S and moves > 1.0):
        return None
    driven = {p: v for p, v in sorted(stopped_v.items()) if v > STOP_V + 1e-9}
    if flow.value > 0 and driven:
        at = ", ".join(f"{v:.3g} V ({p})" for p, v in driven.items())
        why = (f"the stopped pumps were driven at {at}, not 0 V, and a pump whose dead zone ends lower still "
               "delivers there: repeat it with the pumps stopped at 0 V (pumps.output_min_v = 0)")
    elif flow.value > 0:
        why = "with the pumps at 0 V: look for a valve or hose feeding the rig, or a level sensor drifting up"
    else:
        why = "water left by a way the fit does not model: a leak, or a level sensor drifting down"
    way = "inflow" if flow.value > 0 else "outflow"
    return (f"{where} ({kind}): the residuals show an unmodelled {way} of {abs(flow.value):.2g} m^3/s "
            f"({NOTE_CONFIDENCE:.1%} sure), so {biased} is biased; {why}.")


def fit_drain(series: list[Series], name: str) -> Result:
    """a2 (tanks 1+2) or a4 (tanks 3+4) from a drain of the merged tank, eq. (2)."""
    up, low = (0, 1) if name == "a2" else (2, 3)
    kind = f"drain-{name}"
    segments = []
    A, g = series[0].config.model.tank_areas_m2, series[0].config.model.gravity_m_s2  # one rig
    area = A[up] + A[low]
    stopped_v: dict[str, float] = {}
    for s in series:
        usable, gaps = 0, []
        off = _pumps_off(s, f"a drain test ({kind})")
        for p, v in _stopped_at_v(s, off).items():
            stopped_v[p] = max(stopped_v.get(p, -math.inf), v)
        for st in off:
            h = s.levels_m[st.rows][:, [up, low]]
            t = s.t_s[st.rows]
            counts = np.sum(np.isfinite(h), axis=1)
            keep = counts > 0
            level = np.full(len(t), np.nan)
            level[keep] = np.nanmean(h[keep], axis=1)  # one water surface: average the sensors that work
            usable += int(keep.sum())
            t, level, counts, h = t[keep], level[keep], counts[keep], h[keep]
            below = np.nonzero(level < DRAIN_MIN_LEVEL_M)[0]
            end = int(below[0]) if below.size else len(level)
            both = counts[:end] == 2
            gaps.extend((h[:end][both, 0] - h[:end][both, 1]).tolist())
            if end >= 3:
                # var(sqrt(h)) = var(h) / (4 h): weight by h, and by the number of sensors averaged
                segments.append((t[:end], np.sqrt(level[:end]), level[:end] * counts[:end]))
        if usable == 0:
            raise QtsdError(f"{s.where}: no usable reading of T{up + 1} or T{low + 1} with the pumps off "
                            "(every sensor reading failed)")
        # One water surface: the two sensors differ by noise and offset only. With the wall in,
        # they differ most right after the fill, so look at the large gaps, not the typical one.
        if gaps and float(np.percentile(np.abs(gaps), 90)) > MERGED_GAP_M:
            raise QtsdError(f"{s.where}: T{up + 1} and T{low + 1} differ by up to "
                            f"{np.percentile(np.abs(gaps), 90) * 1e3:.1f} mm (90th percentile) during the drain; with "
                            f"the common wall removed they are one tank. Take out the wall for {kind}, or this log "
                            "is not a drain test")
    n = sum(len(seg[0]) for seg in segments)
    if n < MIN_READINGS:
        raise QtsdError(f"{series[0].where}: only {n} readings of T{up + 1}/T{low + 1} above "
                        f"{DRAIN_MIN_LEVEL_M * 1e3:.0f} mm with the pumps off; a drain test needs {MIN_READINGS} "
                        "or more: fill the merged tank higher, log longer or sample faster")
    fit, result = _sqrt_fit_result(name, segments, -2.0 * area / math.sqrt(2.0 * g), "m^2",
                                   ", ".join(s.where for s in series) + f" ({kind})")
    if fit.slope.value >= 0:
        raise QtsdError(f"{series[0].where}: the level of T{up + 1}/T{low + 1} does not fall with the pumps off; "
                        "is the outlet open?")
    # A constant inflow q into the merged tank adds q / (2 area sqrt(h)) to d sqrt(h)/dt: a term in
    # the integral of 1/sqrt(h) dt beside eq. (2)'s straight line.
    extra = [(np.column_stack([t, _integral(t, 1.0 / y)]), y, w) for t, y, w in segments]
    inflow = _extra_term(extra, 2.0 * area, main=fit.slope)
    note = None if inflow is None else _unmodelled_note(kind, ", ".join(s.where for s in series), *inflow,
                                                        stopped_v, name)
    return Result(**{**result.__dict__, "note": note})


def _integral(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The running integral of y dt from the first reading (trapezoids)."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])


def _extra_term(segments, factor: float, noise_maps=None, main: Estimate | None = None):
    """(the last shared coefficient of a segment fit times ``factor``, how far the first one lies from
    ``main`` in half-widths of main's interval); None when the data cannot fit it."""
    try:
        fit = shared_fit(segments, noise_maps)
    except (ValueError, np.linalg.LinAlgError):
        return None
    moves = math.inf if main is None else abs(fit.shared[0].value - main.value) / main.half_width
    return fit.shared[-1].scaled(factor), moves


def fit_wall(series: list[Series], name: str) -> Result:
    """a1 (T1 -> T2) or a3 (T3 -> T4) from the upper tank emptying into the lower one, eq. (3).

    With its pump stopped, T1 has one way in or out, the hole in the wall:
    dh1/dt = -(a1 / A1) sqrt(2 g (h1 - h2)), whatever the outlet of T2 does.
    Integrated, h1(t) - h1(t0) = -(a1 / A1) * integral of sqrt(2 g (h1 - h2)) dt,
    a straight line through the measured integral (trapezoids over the
    readings) with a slope -a1 / A1: no derivative of noisy data is taken.
    """
    up, low = (0, 1) if name == "a1" else (2, 3)
    kind, pump = f"wall-{name}", "A" if name == "a1" else "B"
    j = 0 if name == "a1" else 1
    segments, times, speeds = [], [], []
    A, g = series[0].config.model.tank_areas_m2, series[0].config.model.gravity_m_s2  # one rig
    for s in series:
        stopped = [st for st in stretches(s) if st.flows_m3s[j] == 0.0]
        if not stopped:
            raise QtsdError(f"{s.where}: pump {pump} never stops in manual mode; for {kind} fill T{up + 1} with "
                            f"pump {pump}, then stop it and log until h{up + 1} meets h{low + 1}")
        usable = 0
        for st in stopped:
            rows = st.rows[np.all(np.isfinite(s.levels_m[st.rows][:, [up, low]]), axis=1)]
            usable += len(rows)
            if len(rows) < 3:
                continue
            _check_no_overflow(s, rows, (up, low))
            t, h_up, h_low = s.t_s[rows], s.levels_m[rows, up], s.levels_m[rows, low]
            diff = h_up - h_low
            below = np.nonzero(diff < WALL_MIN_DIFF_M)[0]
            end = int(below[0]) if below.size else len(diff)
            if end < 3:
                continue
            t, diff, h_up = t[:end], diff[:end], h_up[:end]
            speed = np.sqrt(2.0 * g * diff)
            segments.append((_integral(t, speed), h_up, np.ones_like(h_up)))
            times.append(t)
            speeds.append(speed)
        if usable == 0:
            raise QtsdError(f"{s.where}: no usable reading of both T{up + 1} and T{low + 1} with pump {pump} "
                            "stopped (the sensor readings failed)")
    if not segments:
        raise QtsdError(f"{series[0].where}: h{up + 1} - h{low + 1} never starts above {WALL_MIN_DIFF_M * 1e3:.0f} mm "
                        f"with pump {pump} stopped; for {kind}, fill T{up + 1} with pump {pump} (wall in place), "
                        "then stop the pump")
    n = sum(len(seg[0]) for seg in segments)
    if n < MIN_READINGS:
        raise QtsdError(f"{series[0].where}: only {n} readings while h{up + 1} - h{low + 1} evens out; {kind} needs "
                        f"{MIN_READINGS} or more: repeat the fill and stop, or sample faster (period_s = 1)")
    fit = shared_slope_fit(segments)
    if fit.slope.value >= 0:
        raise QtsdError(f"{series[0].where}: T{up + 1} does not empty into T{low + 1} with pump {pump} stopped")
    # The integral is made of the same noisy readings as h_up: its noise adds up along a segment and
    # is not in the residual's spread alone, so the interval counts it (least_squares' noise_map).
    fit = shared_fit(segments, [_wall_noise_map(t, v, fit.slope.value, g) for t, v in zip(times, speeds)])
    # No note of an unmodelled inflow here: the term it would add (q / A_up per second) lies close to
    # the integral, and tried on 32 rehearsals it was biased by half a standard error and told pump
    # A's 1.5e-7 m^3/s at 0.5 V (dead zone 0.45 V) from nothing no better than t = 2.7-3.4 against
    # 3.5 once without it. The drain tests of the same day see that flow (fit_drain).
    return Result(name, fit.slope.scaled(-A[up]), "m^2", float(np.sqrt(np.mean(fit.residuals**2))), "m",
                  fit.samples, ", ".join(s.where for s in series) + f" ({kind})")


def _wall_noise_map(t: np.ndarray, speed: np.ndarray, slope: float, g: float) -> np.ndarray:
    """How each reading's noise (h_up's, then h_low's; one common variance) reaches the wall fit's
    residual h_up - slope * integral: directly through h_up, and through the two trapezoids of the
    integral that hold the reading, from then on, by d sqrt(2 g d) / dd = g / sqrt(2 g d)."""
    n = len(t)
    dt = np.diff(t)
    trapezoid = np.zeros((n, n))  # d integral_i / d speed_j
    for i in range(1, n):
        trapezoid[i] = trapezoid[i - 1]
        trapezoid[i, i - 1] += 0.5 * dt[i - 1]
        trapezoid[i, i] += 0.5 * dt[i - 1]
    through_speed = slope * trapezoid * (g / speed)[None, :]
    return np.hstack([np.eye(n) - through_speed, through_speed])


def _pump_stretches(series: list[Series], pump: str, areas_m2: np.ndarray):
    """The stretches of a pump test: (steps of pump ``pump`` alone, stretches with both stopped, the highest
    drive of each stopped pump), each checked for an overflow, and a still rig for standing water."""
    j = "AB".index(pump)
    kind = f"pump-{pump.lower()}"
    steps, still = [], []
    stopped_v: dict[str, float] = {}
    for s in series:
        volume = s.levels_m @ areas_m2  # NaN where any sensor failed
        usable = 0
        for st in stretches(s):
            rows = st.rows[np.isfinite(volume[st.rows])]
            usable += len(rows)
            if len(rows) < 3:
                continue
            _check_no_overflow(s, rows, range(4))
            t = s.t_s[rows]
            if st.flows_m3s == (0.0, 0.0):
                trend = line_fit(t, volume[rows]).slope
                fall = -trend.value * np.ptp(t) / areas_m2.sum()
                if fall > max(STILL_DRIFT_M, 4 * trend.std_error * np.ptp(t) / areas_m2.sum()):
                    raise QtsdError(f"{s.where}: the water in the rig fell by {fall * 1e3:.1f} mm in {np.ptp(t):.0f} s "
                                    f"with both pumps stopped; shut the outlets of T2 and T4 for {kind}")
                still.append((t - t[0], volume[rows], np.ones(len(rows))))
                for p, v in _stopped_at_v(s, [st]).items():
                    stopped_v[p] = max(stopped_v.get(p, -math.inf), v)
            elif st.flows_m3s[j] > 0.0 and st.flows_m3s[1 - j] == 0.0:
                steps.append((t - t[0], volume[rows], st.output_v[j]))
        if usable == 0:
            raise QtsdError(f"{s.where}: no cycle with all four levels readable; {kind} needs all four sensors")
    return steps, still, stopped_v


def _pump_law_fit(steps: list, where: str, kind: str):
    """volume = b_s + (k V_s + c) (t - t_s) over the steps: (beta, cov, residuals, dof, rows), k and c last."""
    n = sum(len(x[0]) for x in steps)
    X = np.zeros((n, len(steps) + 2))
    r = 0
    for k, (dt, _, v) in enumerate(steps):
        X[r:r + len(dt), k] = 1.0
        X[r:r + len(dt), -2] = dt * v
        X[r:r + len(dt), -1] = dt
        r += len(dt)
    try:
        beta, cov, residuals, dof = least_squares(X, np.concatenate([x[1] for x in steps]))
    except ValueError as e:
        raise QtsdError(f"{where}: {kind}: {e}") from None
    return beta, cov, residuals, dof, n


def fit_pumps(series: list[Series], pump: str) -> list[Result]:
    """The flow per volt and zero-flow voltage of pump A or B from the rise of the rig's water.

    With both outlets shut no water leaves the rig, so sum(A_i h_i) rises at
    exactly the pump's flow, whatever the splits and the wall holes do. Over
    the steps at drive voltages V_s: volume = b_s + (k V_s + c) (t - t_s),
    one intercept per step and one line q(V) = k V + c for all of them:
    k is the flow per volt, V0 = -c / k the zero-flow voltage.
    """
    kind = f"pump-{pump.lower()}"
    A = np.array(series[0].config.model.tank_areas_m2)  # one rig
    steps, still, stopped_v = _pump_stretches(series, pump, A)
    volts = {round(step[2], 9) for step in steps}
    if len(volts) < 2:
        raise QtsdError(f"{series[0].where}: pump {pump} ran alone at {len(volts)} drive voltage(s); {kind} needs "
                        f"pump {pump} alone (the other stopped) at two or more flows, better four")
    beta, cov, residuals, dof, n = _pump_law_fit(steps, series[0].where, kind)
    k_est = Estimate(float(beta[-2]), math.sqrt(cov[-2, -2]), dof)
    if k_est.value <= 0:
        raise QtsdError(f"{series[0].where}: the rig's water does not rise faster at a higher drive voltage of "
                        f"pump {pump}; is this a {kind} log with the outlets shut?")
    minus_c = Estimate(-float(beta[-1]), math.sqrt(cov[-1, -1]), dof)
    v0 = ratio_of(minus_c, k_est, -float(cov[-2, -1]), dof)
    rms_m = float(np.sqrt(np.mean(residuals**2))) / A.sum()  # as a level of the whole rig
    where = ", ".join(s.where for s in series)
    source = f"{where} ({kind})"
    # With both pumps stopped and the outlets shut the rig's water must stand still: a rise is a flow
    # the pump law leaves out, and the same flow, there while pump P ran, went into every step.
    note = None
    if sum(len(x[0]) for x in still) > len(still) + 1:
        inflow = _extra_term(still, 1.0)
        if inflow is not None:  # the flow went into every step too: V0 = -c / k moves by flow / k
            flow = inflow[0]
            note = _unmodelled_note(kind, where, flow, abs(flow.value) / k_est.value / v0.half_width, stopped_v,
                                    f"the pump law of pump {pump} (V0 above all)")
    # V0 = -c / k: cov(k, V0) = var(k) c / k^2 - cov(k, c) / k, for the split ratios' interval
    c, k = float(beta[-1]), k_est.value
    k_v0 = float(cov[-2, -2]) * c / k**2 - float(cov[-2, -1]) / k
    return [Result(f"flow_per_volt_{pump}", k_est, "m^3/s per V", rms_m, "m", n, source, note),
            Result(f"zero_flow_voltage_{pump}", v0, "V", rms_m, "m", n, source, note,
                   ((f"flow_per_volt_{pump}", k_v0),))]


def pump_flows(volts, k_m3s_per_v, v0_v) -> np.ndarray:
    """The pump law of [pumps]: q = k (V - V0) above the dead zone."""
    v = np.asarray(volts, float)
    return np.where(v > v0_v, np.asarray(k_m3s_per_v) * (v - np.asarray(v0_v)), 0.0)


def _speed(dh_m: float, two_g: float) -> float:
    """Signed orifice velocity sign(dh) sqrt(2 g |dh|)."""
    return math.copysign(math.sqrt(two_g * abs(dh_m)), dh_m)


def fit_gammas(series: list[Series], outlet_areas_m2, k_m3s_per_v, v0_v, covariance=None) -> list[Result]:
    """gamma_a and gamma_b from settled levels at several pump flow pairs, eq. (5).

    The flows come from the outlet areas and the pump law that the other experiments identified:
    their errors are the same in every equation, so the residual cannot show them. ``covariance``
    (8 x 8 over a1..a4, k_A, k_B, V0_A, V0_B; None: taken as exact, as numbers of the configuration
    are) adds them to each gamma's variance, by the gamma's derivatives in them (delta method).
    That errs wide: the two balances of each gamma disagree when an area is off, so the scatter
    already shows part of it. Measured on 16 rehearsals (0.5 mm noise; gamma 0.33/0.38, dead zones
    0.45/0.55 V): the errors were 0.56 standard errors RMS with it, 1.3-1.5 without (the 95 %
    interval of gamma_a missed 2 of 16).
    """
    states, readings = _settled_states(series)
    if len(states) < 2:
        raise QtsdError(f"{series[0].where}: {len(states)} settled flow pair(s) with both pumps running; the split "
                        f"ratios need two or more, each held {2 * SETTLE_WINDOW_S:.0f} s or longer")
    theta = np.array([*outlet_areas_m2, *k_m3s_per_v, *v0_v], float)
    fits = _gamma_fits(states, theta)
    if covariance is not None:
        steps = np.maximum(np.abs(theta) * 1e-4, 1e-6 * (np.arange(8) >= 6))  # V0 may be 0: 1 uV at least
        jacobian = np.zeros((2, 8))
        for i, h in enumerate(steps):
            up, down = theta.copy(), theta.copy()
            up[i] += h
            down[i] -= h
            jacobian[:, i] = [(a[0].value - b[0].value) / (2 * h)
                              for a, b in zip(_gamma_fits(states, up), _gamma_fits(states, down))]
        added = np.einsum("gi,ij,gj->g", jacobian, np.asarray(covariance, float), jacobian)
        fits = [(Estimate(e.value, math.sqrt(e.std_error**2 + max(float(v), 0.0)), e.dof), r)
                for (e, r), v in zip(fits, added)]
    source = ", ".join(s.where for s in series) + " (steady-states)"
    return [Result(name, est, "", float(np.sqrt(np.mean(residuals**2))), "m^3/s", readings, source)
            for name, (est, residuals) in zip(("gamma_a", "gamma_b"), fits)]


def _settled_states(series: list[Series]):
    """(h1..h4 averaged over the end of the hold, drive volts, 2 g) of every settled flow pair."""
    states, readings = [], 0
    for s in series:
        g2 = 2.0 * s.config.model.gravity_m_s2
        for st in stretches(s):
            t = s.t_s[st.rows]
            if not (st.flows_m3s[0] > 0 and st.flows_m3s[1] > 0) or np.ptp(t) < 2 * SETTLE_WINDOW_S:
                continue  # a fill or a short hold: not a steady state
            rows = st.rows[t >= t[-1] - SETTLE_WINDOW_S]
            means = []
            for i in range(4):
                ok = rows[np.isfinite(s.levels_m[rows, i])]
                if len(ok) < MIN_READINGS:
                    raise QtsdError(f"{s.where}: T{i + 1} has only {len(ok)} usable readings at the end of the hold "
                                    f"from t = {t[0]:.0f} s; the steady state needs all four levels")
                trend = line_fit(s.t_s[ok], s.levels_m[ok, i]).slope
                drift = abs(trend.value) * SETTLE_WINDOW_S
                if drift > max(SETTLED_DRIFT_M, 4 * trend.std_error * SETTLE_WINDOW_S):
                    raise QtsdError(f"{s.where}: h{i + 1} still moved {drift * 1e3:.1f} mm over the last "
                                    f"{SETTLE_WINDOW_S:.0f} s of the hold from t = {t[0]:.0f} s; hold each flow pair "
                                    "until the levels settle (about 25 min)")
                means.append(float(np.mean(s.levels_m[ok, i])))
                readings += len(ok)
            states.append((means, st.output_v, g2))
    return states, readings


def _gamma_fits(states, theta):
    """The proportional fits of gamma_a and gamma_b under the areas and pump law ``theta``."""
    a1, a2, a3, a4 = theta[:4]
    xa, ya, xb, yb = [], [], [], []
    for (h1, h2, h3, h4), volts, g2 in states:
        q1, q2 = pump_flows(volts, theta[4:6], theta[6:8])
        # the flows through the holes, eq. (1) with the sign of ERRATA.md
        f1, f2 = a1 * _speed(h1 - h2, g2), a2 * _speed(h2, g2)
        f3, f4 = a3 * _speed(h3 - h4, g2), a4 * _speed(h4, g2)
        xa += [q1, q1]
        ya += [q1 - f1, f4 - f3]
        xb += [q2, q2]
        yb += [q2 - f3, f2 - f1]
    return [proportional_fit(np.array(x), np.array(y)) for x, y in ((xa, ya), (xb, yb))]
