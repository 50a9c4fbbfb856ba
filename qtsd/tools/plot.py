"""`qtsd plot LOG -o FILE.png`: a log drawn like the paper's figures, readable at a glance.

Four panels on one time axis: h2 and h4 against their setpoints (the
controlled outputs), h1 and h3 against the level limits, the pump commands
against the flow limits (12), and the observer's disturbance estimates.
Faults, trips and alarms are shaded bands across all panels, from the cycle
records (``fault``, ``trips``, ``alarms``) and from /qtsd/event.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qtsd.errors import QtsdError
from qtsd.mode import Mode
from qtsd.recording.reader import field_array, read_run

BAND_COLOURS = {"fault": "tab:red", "trip": "tab:orange", "alarm": "gold"}
# The events that end each kind's band: the safety layer's own (qtsd.safety.layer: trip_reset after an
# operator's reset; qtsd.safety.alarms: alarm_cleared) and the cycle's fault_cleared.
ENDS = {"fault": ("fault_cleared",), "trip": ("trip_reset", "trip_cleared"), "alarm": ("alarm_cleared",)}



def _merge(intervals):
    merged = []
    for start, end in sorted(intervals):
        if merged and start <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    return [tuple(m) for m in merged]


def bands(run) -> dict[str, list[tuple[float, float]]]:
    """Time intervals (s) of faults, trips and alarms, from the cycles and the events.

    An event's band ends where the cycle records say it ended (the first cycle from its time on whose
    field is empty: a trip reset, an alarm cleared), or at an event that ends it; only a log whose
    cycles carry no such field lets it run to the end of the log."""
    cycles = run.cycles
    t = np.array([c["t_s"] for c in cycles], float)
    period = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    end_of_log = float(t[-1]) + period if len(t) else 0.0
    out: dict[str, list] = {kind: [] for kind in BAND_COLOURS}
    on_by_kind = {}
    for kind, key in (("fault", "fault"), ("trip", "trips"), ("alarm", "alarms")):
        on = np.array([bool(c.get(key)) for c in cycles])  # a string, or a non-empty list
        on_by_kind[kind] = on if any(key in c for c in cycles) else None
        i = 0
        while i < len(on):
            if on[i]:
                j = i
                while j + 1 < len(on) and on[j + 1]:
                    j += 1
                out[kind].append((float(t[i]), float(t[j]) + period))
                i = j + 1
            else:
                i += 1
    for n, e in enumerate(run.events):
        kind = e.get("kind")
        if kind in out:
            start = float(e["t_s"])
            ends = [f["t_s"] for f in run.events[n + 1:] if f.get("kind") in ENDS[kind]]
            on = on_by_kind[kind]
            if on is not None:
                off = np.flatnonzero((t >= start) & ~on)
                ends += [float(t[off[0]])] if off.size else []
            out[kind].append((start, float(min(ends)) if ends else end_of_log))
    return {kind: _merge(v) for kind, v in out.items()}


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend, or a QtsdError that says how to install it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise QtsdError("plots need matplotlib: pip install '.[plot]' in the qtsd clone") from None
    return plt


def legend_beside(ax, handles=None, **kwargs):
    """The axes' legend outside it, to the right of its top: it hides no trace, whatever the data do (a
    legend inside, even matplotlib's "best", covers points when the traces fill the panel). The figure
    must be made with layout="constrained", which leaves the legend its room."""
    if handles is None:
        handles = ax.get_legend_handles_labels()[0]
    return ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                     fontsize="small", **kwargs)


def draw_flow_limits(ax, limits) -> None:
    """The flow limits (12) as dotted lines on an axes in ml/s, with one legend entry."""
    for value in (limits.flow_min_m3s, limits.flow_max_m3s):
        ax.axhline(value * 1e6, color="k", linestyle=":", linewidth=1)
    ax.plot([], [], "k:", linewidth=1, label="flow limits (12)")


def _levels_panel(ax, t, levels_mm, setpoint_mm) -> None:
    for idx, col, colour in ((1, 0, "tab:blue"), (3, 1, "tab:green")):
        ax.plot(t, levels_mm[:, idx], color=colour, linewidth=1, label=f"h{idx + 1} measured")
        if np.isfinite(setpoint_mm[:, col]).any():
            ax.plot(t, setpoint_mm[:, col], "--", color=colour, linewidth=1.5, label=f"h{idx + 1} setpoint")
    ax.set_title("Controlled levels: T2 and T4 against their setpoints")
    ax.set_ylabel("level [mm]")


def _upper_tanks_panel(ax, t, levels_mm, lim) -> None:
    for idx, colour in ((0, "tab:purple"), (2, "tab:brown")):
        ax.plot(t, levels_mm[:, idx], color=colour, linewidth=1, label=f"h{idx + 1} measured")
    for value in (lim.level_min_m, lim.level_max_m):
        ax.axhline(value * 1e3, color="k", linestyle=":", linewidth=1)
    ax.plot([], [], "k:", linewidth=1, label="level limits")
    ax.set_title("Upper tanks: T1 and T3 against the level limits")
    ax.set_ylabel("level [mm]")


def _pumps_panel(ax, t, flows_mls, lim) -> None:
    ax.step(t, flows_mls[:, 0], where="post", color="tab:blue", label="pump A q1")
    ax.step(t, flows_mls[:, 1], where="post", color="tab:green", label="pump B q2")
    draw_flow_limits(ax, lim)
    ax.set_title("Pump commands against the flow limits")
    ax.set_ylabel("flow [ml/s]")


def _disturbance_panel(ax, t, disturbance_mm, output_mm) -> None:
    if np.isfinite(disturbance_mm).any():
        for i in range(4):
            line, = ax.plot(t, disturbance_mm[:, i], linewidth=1, label=f"d{i + 1}")
            if np.nan_to_num(output_mm[:, i]).any():
                ax.plot(t, output_mm[:, i], "--", color=line.get_color(), linewidth=1, label=f"on h{i + 1}")
    else:
        ax.text(0.5, 0.5, "no disturbance estimate in this log (the controller did not run)",
                transform=ax.transAxes, ha="center", va="center", color="0.4")
    ax.set_title("Disturbance estimates of the observer (13)-(15): d on each tank (B_d d), dashed on each level (C_d d)"
                 if np.nan_to_num(output_mm).any() else "Disturbance estimates of the observer (13)-(15)")
    ax.set_ylabel("disturbance [mm]")
    ax.set_xlabel("time since start [s]")


def _bands_and_legends(axes, run) -> None:
    """The fault and mode bands on every panel, and the legends (the bands' in the first panel's)."""
    from matplotlib.patches import Patch

    proxies = []
    for kind, intervals in bands(run).items():
        for a in axes:
            for start, end in intervals:
                a.axvspan(start, end, color=BAND_COLOURS[kind], alpha=0.25, linewidth=0)
        if intervals:
            proxies.append(Patch(color=BAND_COLOURS[kind], alpha=0.25, label=f"{kind} ({len(intervals)})"))
    for a in axes:
        a.grid(True, alpha=0.3)
        handles = a.get_legend_handles_labels()[0] + (proxies if a is axes[0] else [])
        if handles:
            legend_beside(a, handles)


def figure_of_run(run, title: str = ""):
    """The matplotlib Figure of one run (the caller saves or inspects it)."""
    plt = pyplot()
    cycles = run.cycles
    if not cycles:
        raise QtsdError(f"{title or 'the log'}: no cycles to plot")
    lim = run.config.limits
    t = np.array([c["t_s"] for c in cycles], float)
    levels_mm = field_array(cycles, "levels_m", 4) * 1e3
    setpoint_mm = field_array(cycles, "setpoint_m", 2) * 1e3
    auto = np.array([c.get("mode") == Mode.AUTO for c in cycles])
    setpoint_mm[~auto] = np.nan  # a setpoint is tracked only in auto mode
    # C_d d: zero but for the output and mixed disturbance models (observer.disturbance_model), whose
    # estimate sits on the measured levels; older logs have no such field
    output_mm = field_array(cycles, "output_disturbance_m", 4) * 1e3

    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True, layout="constrained")
    _levels_panel(axes[0], t, levels_mm, setpoint_mm)
    _upper_tanks_panel(axes[1], t, levels_mm, lim)
    _pumps_panel(axes[2], t, field_array(cycles, "pump_flow_m3s", 2) * 1e6, lim)
    _disturbance_panel(axes[3], t, field_array(cycles, "disturbance_m", 4) * 1e3, output_mm)
    _bands_and_legends(axes, run)
    duration = t[-1] - t[0] if len(t) > 1 else 0.0
    fig.suptitle(f"{title}  ({len(cycles)} cycles, {duration:.0f} s, controller {run.metadata.get('controller', '?')})")
    return fig


def output_format(output) -> str:
    """The image format named by the output's extension, or a QtsdError listing the ones matplotlib writes."""
    pyplot()
    from matplotlib.backend_bases import FigureCanvasBase

    supported = sorted(FigureCanvasBase.get_supported_filetypes())
    suffix = Path(output).suffix.lower().lstrip(".")
    if suffix not in supported:
        what = f"the extension .{suffix} is no image format" if suffix else "it has no extension to name the format"
        raise QtsdError(f"{output}: {what}; give one of .{', .'.join(supported)}")
    return suffix


def plot_log(path, output):
    """Read ``path`` and write its figure to ``output`` (PNG, or the format its extension names); returns it."""
    fmt = output_format(output)  # before the log is read: a wrong name is found at once
    run = read_run(path)
    fig = figure_of_run(run, str(path))
    plt = pyplot()
    try:
        fig.savefig(output, dpi=100, format=fmt)
    except (ValueError, RuntimeError) as e:  # e.g. pgf without LaTeX
        raise QtsdError(f"{output}: matplotlib cannot write it: {e}") from None
    finally:
        plt.close(fig)
    return fig
