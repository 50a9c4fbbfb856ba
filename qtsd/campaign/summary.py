"""DIR/summary.md and its figures, from results.parquet.

The metric is a run's worst offset: the largest |signed mean offset| of the true h2 or h4 over
the last 100 s of any setpoint segment. The summary gives the share of runs within 0.1 mm,
the typical and the worst cases, a figure of the metric against each parameter that varies
(offsets.png, each axis in the unit a lab reads: parameter_axis) and, for a grid of two axes or more, a heat map over the first two
(heatmap.png). Runs whose setpoint the true plant cannot hold within the limits, and runs
whose plant's steady-state gain (sign of 1 - gamma_a - gamma_b) differs from the model's,
are marked apart: their offset is the physics, not the tuning.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from qtsd.campaign.spec import CampaignSpec

WITHIN_M = 1e-4  # "within 0.1 mm"
WORST_SHOWN = 10
FLOOR_MM = 1e-4  # a log axis needs a floor: an offset of 0 is drawn here
PANEL_IN, LEGEND_IN = 4.6, 2.0  # offsets.png: a panel's width and the legend's strip beside the last one, inches
# A parameter's axis in the unit a lab reads (a noise of 0.5 mm, not 5e-4 m), by the unit its key ends in
# (the configuration's and scenario's names are SI with the unit in the name): suffix, unit shown, factor.
AXIS_UNITS = (("_per_m", "1/m", 1.0), ("_m3s", "ml/s", 1e6), ("_m2", "mm²", 1e6), ("_m", "mm", 1e3), ("_s", "s", 1.0), ("_v", "V", 1.0))


def parameter_axis(key: str) -> tuple[str, float]:
    """The axis label of a campaign key, with its unit, and the factor from the key's SI value to it:
    ``plant.sensor_noise_std_m`` -> ("plant.sensor_noise_std [mm]", 1e3); a key without a unit as it is."""
    for suffix, unit, factor in AXIS_UNITS:
        if key.endswith(suffix):
            return f"{key.removesuffix(suffix)} [{unit}]", factor
    return key, 1.0


def _load(out: Path) -> dict:
    import pyarrow.parquet as pq

    return pq.read_table(out / "results.parquet").to_pydict()


def _numeric(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def varying(spec: CampaignSpec, table: dict) -> list[str]:
    """The parameters that take more than one value, numeric ones only (those can be an axis)."""
    keys = [k for k, v in spec.grid.items() if len(v) > 1] + list(spec.random)
    return [k for k in keys if _numeric(table[k]) and len(set(table[k])) > 1]


def write_summary(spec: CampaignSpec, out: Path) -> Path:
    t = _load(out)
    n = len(t["run_id"])
    worst, ok, unreach, flipped = _classes(t)
    fair = ok & ~unreach & ~flipped
    safety = _safety_decided(t, n) & ok
    lines = [f"# Campaign {spec.path.name}", "",
             f"{n} runs: {spec.grid_points} grid point(s) x {spec.samples} sample(s); "
             f"{int(ok.sum())} ok, {t['status'].count('failed')} failed, {t['status'].count('lost')} lost "
             "(a lost run's worker died; the next run of the same command runs it again).", "",
             "Metric: the worst offset, the largest |signed mean offset| of the true h2 or h4 over the last 100 s "
             "of any setpoint segment.", ""]

    def share(mask) -> str:
        m = mask & np.isfinite(worst)
        if not m.any():
            return "no runs"
        return f"{100 * np.mean(worst[m] <= WITHIN_M):.1f} % of {int(m.sum())}"

    lines += [f"- within 0.1 mm: {share(ok)} runs; {share(fair)} runs with every setpoint reachable and the "
              "model's gain sign",
              f"- setpoint unreachable for the true plant (steady state outside the limits): {int(unreach.sum())} runs",
              f"- plant's steady-state gain sign differs from the model's (1 - gamma_a - gamma_b): "
              f"{int(flipped.sum())} runs",
              f"- the safety layer, not the controller, decided a segment (cycles not in auto, trips, blind stops "
              f"or gain alarms): {int(safety.sum())} runs", ""]
    finite = ok & np.isfinite(worst)
    if finite.any():
        w = worst[finite]
        p50, p90, p99 = (np.percentile(w, q) * 1e3 for q in (50, 90, 99))
        typical = np.flatnonzero(finite)[np.argsort(w)[len(w) // 2]]
        lines += ["## Typical case", "",
                  f"worst offset median {p50:.4f} mm, 90th percentile {p90:.4f} mm, 99th {p99:.4f} mm; "
                  f"the median run: {_describe(spec, t, typical)}", ""]
        if 0 < (fair & finite).sum() < finite.sum():  # some runs are marked: the typical case without them too
            wf = worst[fair & finite]
            lines += [f"Of the runs with every setpoint reachable and the model's gain sign: median "
                      f"{np.percentile(wf, 50) * 1e3:.4f} mm, 90th percentile {np.percentile(wf, 90) * 1e3:.4f} mm.", ""]
        lines += ["## Worst cases", "",
                  "| run | " + " | ".join(spec.targets) + " | worst offset [mm] | failed solves | marks |",
                  "|---|" + "---|" * len(spec.targets) + "---|---|---|"]
        order = np.flatnonzero(finite)[np.argsort(-w, kind="stable")][:WORST_SHOWN]
        for i in order:
            lines.append(f"| {t['run_id'][i]} | " + " | ".join(str(t[k][i]) for k in spec.targets)
                         + f" | {worst[i] * 1e3:.4f} | {t['failed_solves'][i]} | {_marks(unreach[i], flipped[i], safety[i])} |")
        lines += ["", f"Reproduce a run: `qtsd sim {out}/runs/RUN.toml` (add `--config {out}/runs/RUN.config.toml` "
                  "where that file exists).", ""]
    failed = [i for i in range(n) if t["status"][i] != "ok"]
    if failed:
        lines += ["## Failed runs", ""] + [f"- {t['run_id'][i]} ({t['status'][i]}): {t['error'][i]}"
                                           for i in failed[:WORST_SHOWN]] + [""]
    lines += _figures(spec, t, out, worst, ok, unreach, flipped)
    path = out / "summary.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _classes(t: dict):
    """Per run: its worst offset (m, NaN if none), finished ok, a setpoint unreachable, the gain sign differs."""
    ok = np.array([s == "ok" for s in t["status"]])
    worst = np.array([math.nan if v is None else v for v in t["worst_offset_m"]], float)
    unreach = np.array([bool(u) for u in t["unreachable_setpoints"]]) & ok
    flipped = np.array([bool(g) for g in t["gain_sign_differs"]]) & ok
    return worst, ok, unreach, flipped


def _marks(unreachable: bool, flipped: bool, safety: bool = False) -> str:
    return ", ".join(m for m, on in (("unreachable", unreachable), ("gain sign", flipped), ("safety layer", safety))
                     if on) or ""


def _safety_decided(t: dict, n: int) -> np.ndarray:
    """Per run, whether the safety layer intervened (qtsd.campaign.worker.SAFETY_FIELDS, over the run); False
    for results written before those columns."""
    from qtsd.campaign.worker import SAFETY_FIELDS

    out = np.zeros(n, bool)
    for f in SAFETY_FIELDS:
        out |= np.array([bool(v) for v in t.get(f) or [0] * n])
    return out


def _describe(spec, t, i) -> str:
    given = ", ".join(f"{k} = {t[k][i]}" for k in spec.targets)
    return f"{t['run_id'][i]} ({given}), {t['worst_offset_m'][i] * 1e3:.4f} mm"


def _figures(spec, t, out: Path, worst, ok, unreach, flipped) -> list[str]:
    import warnings

    with warnings.catch_warnings():  # a cell or a value with no run that finished: an empty median, drawn as none
        warnings.simplefilter("ignore", RuntimeWarning)
        return _draw(spec, t, out, worst, ok, unreach, flipped)


def _draw(spec, t, out: Path, worst, ok, unreach, flipped) -> list[str]:
    axes = varying(spec, t)
    if not axes:
        return []
    try:
        from qtsd.tools.plot import pyplot

        plt = pyplot()
    except Exception as e:
        return [f"(no figures: {e})"]
    shown = np.maximum(worst * 1e3, FLOOR_MM)
    fig = offsets_figure(plt, spec, t)
    fig.savefig(out / "offsets.png", dpi=110)
    plt.close(fig)
    lines = ["## Figures", "", "![worst offset against each parameter](offsets.png)", ""]
    grid_axes = [k for k in axes if k in spec.grid]
    if len(grid_axes) >= 2:
        lines += _heatmap(plt, spec, t, out, grid_axes[:2], shown, ok, unreach, flipped)
    return lines


def offsets_figure(plt, spec, t: dict):
    """offsets.png's figure of the results ``t``: the worst offset (mm, log) against each varying parameter
    (the first four), each in its unit, and the legend beside the last."""
    from qtsd.tools.plot import legend_beside

    axes = varying(spec, t)
    worst, ok, unreach, flipped = _classes(t)
    shown = np.maximum(worst * 1e3, FLOOR_MM)
    normal = ok & ~unreach & ~flipped
    # fixed margins rather than tight_layout: measuring every label's extent costs seconds on a busy machine;
    # the legend stands in a strip of its own right of the panels, where no point can be under it
    n = len(axes[:4])
    width_in = PANEL_IN * n + LEGEND_IN
    fig, panels = plt.subplots(1, n, figsize=(width_in, 3.8), squeeze=False,
                               gridspec_kw=dict(left=0.75 / width_in, right=(width_in - LEGEND_IN) / width_in,
                                                bottom=0.15, top=0.95, wspace=0.3))
    for ax, key in zip(panels[0], axes[:4]):
        label, factor = parameter_axis(key)
        x = np.array(t[key], float) * factor
        ax.scatter(x[normal], shown[normal], s=12, color="tab:blue", label="run")
        ax.scatter(x[unreach], shown[unreach], s=30, marker="x", color="tab:red", label="setpoint unreachable")
        ax.scatter(x[flipped & ~unreach], shown[flipped & ~unreach], s=26, marker="^", color="tab:orange",
                   label="gain sign differs")
        if key in spec.grid:
            values = sorted(set(x[ok]))
            medians = [np.nanmedian(shown[ok & (x == v)]) for v in values]
            ax.plot(values, medians, color="black", lw=1, label="median")
        ax.axhline(WITHIN_M * 1e3, color="grey", ls="--", lw=0.8, label="0.1 mm")
        ax.set_yscale("log")
        ax.ticklabel_format(axis="x", style="plain", useOffset=False)  # the numbers themselves, no 1e-4 aside
        ax.set_xlabel(label)
        ax.set_ylabel("worst offset [mm]")
    handles = {}
    for ax in panels[0]:  # every kind of mark once, whichever panel drew it
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    legend_beside(panels[0][-1], list(handles.values()))
    return fig


def _heatmap(plt, spec, t, out, keys, shown, ok, unreach, flipped) -> list[str]:
    kx, ky = keys
    xs, ys = sorted(set(t[kx])), sorted(set(t[ky]))
    x, y = np.array(t[kx], float), np.array(t[ky], float)
    cells = np.full((len(ys), len(xs)), np.nan)
    fig, ax = plt.subplots(figsize=(1.1 * len(xs) + 3, 0.7 * len(ys) + 2.2),
                           gridspec_kw=dict(left=0.15, right=0.98, bottom=0.15, top=0.9))
    for r, vy in enumerate(ys):
        for c, vx in enumerate(xs):
            m = ok & (x == vx) & (y == vy)
            if m.any():
                cells[r, c] = np.nanmedian(shown[m])
    logs = np.log10(cells)
    image = ax.imshow(logs, origin="lower", cmap="viridis", aspect="auto")
    low, high = np.nanmin(logs), np.nanmax(logs)
    for r, vy in enumerate(ys):
        for c, vx in enumerate(xs):
            m = ok & (x == vx) & (y == vy)
            mark = ("U" if unreach[m].any() else "") + ("±" if flipped[m].any() else "")
            if math.isfinite(cells[r, c]):
                bright = high > low and (logs[r, c] - low) / (high - low) > 0.6  # viridis is light at its top
                ax.text(c, r, f"{cells[r, c]:.3g}{chr(10) + mark if mark else ''}", ha="center", va="center",
                        fontsize=7, color="black" if bright else "white")
    (xlabel, fx), (ylabel, fy) = parameter_axis(kx), parameter_axis(ky)
    ax.set_xticks(range(len(xs)), [f"{v * fx:g}" for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v * fy:g}" for v in ys])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title("median worst offset [mm]; U: a setpoint unreachable, ±: gain sign differs", fontsize=8)
    fig.colorbar(image, ax=ax, label="log10 worst offset [mm]")
    fig.savefig(out / "heatmap.png", dpi=110)
    plt.close(fig)
    rest = [k for k in spec.grid if k not in keys and len(spec.grid[k]) > 1]
    note = f" (the median over {', '.join(rest)} and the samples)" if rest else " (the median over the samples)"
    return [f"![heat map of {kx} and {ky}](heatmap.png){note}", ""]
