"""`qtsd compare`: MPC and LQR on one scenario, a Markdown table and a figure like Figs. 5-8.

The figures are those of `qtsd sim` (qtsd.sim.dry_run), printed apart: the
offset (signed mean of the true h - r over a segment's last 100 s, the
paper's Table II figure), the measured offset, the ripple (std of the true
level) and the IAE. The LQR is the paper's: its own demand before the clamp
to the flow limits is recorded and counted, as its Fig. 8(b) shows it, while
the pumps get the clamped flows. ``disturbance_models`` runs the MPC once
per disturbance model (observer.disturbance_model) beside the LQR, and ``adaptations`` once per
model.adaptation (off, advise, adopt: the adoptions are listed under the table and drawn as lines in the
figure). An offset over 100 s in which
the safety layer, not the controller, decided the pumps in some cycle (the record's mode not
``auto``: a trip, a hold, the safe state) is marked with a dagger: it is not the controller's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qtsd.config import Config, ModelSection, ObserverSection, load_config
from qtsd.errors import ConfigError
from qtsd.mode import Mode
from qtsd.sim.dry_run import SETTLED_WINDOW_S, RunSummary, run_scenario
from qtsd.scenario import load_scenario
from qtsd.tools.plot import draw_flow_limits, legend_beside, pyplot

MODELS = ("state", "input", "output")  # those that need no matrices: `mixed` is run from a configuration
ADAPTATIONS = ("off", "advise", "adopt")  # model.adaptation's values (qtsd.config.ModelSection)


@dataclass
class LabelledRun:
    """One controller's dry run in a comparison, under the label its table and figure give it."""

    label: str  # "mpc", "mpc (input)", "lqr"
    summary: RunSummary
    # per segment: the safety layer decided the pumps in some cycle of its last 100 s (not the controller)
    safety_decided: list[bool] = field(default_factory=list)
    adaptation: str = "off"  # model.adaptation of its configuration
    # (t_s, split after) of each cycle that ran on a newly adopted split (the adoption's record)
    adoptions: list[tuple[float, tuple[float, float]]] = field(default_factory=list)


def _run(label: str, scenario, config: Config, kind: str) -> LabelledRun:
    """One dry run, and per segment whether the controller alone decided the pumps over its last 100 s;
    with model.adaptation, where the model adopted a split."""
    not_auto, adoptions = [], []

    def watch(runner, t_s, record, truth):
        if record["mode"] != Mode.AUTO:
            not_auto.append(t_s)
        if (record.get("adaptation_changed") or "").startswith("adopted"):
            adoptions.append((t_s, tuple(record["model_gamma"])))

    summary = run_scenario(scenario, config, kind, observers=(watch,))
    decided = [any(max(g.start_s, g.end_s - SETTLED_WINDOW_S) <= t < g.end_s for t in not_auto)
               for g in summary.segments]
    adaptation = config.model.adaptation if kind == "mpc" else "off"
    return LabelledRun(label, summary, decided, adaptation, adoptions)


def parse_models(text: str | None) -> list[str] | None:
    """``state,input,output`` -> the list; one ConfigError line naming what is not a model."""
    return _distinct_choices(text, "--disturbance-models", MODELS, "models", "")


def parse_adaptations(text: str | None) -> list[str] | None:
    """``off,adopt`` -> the list; one ConfigError line naming what is not a model.adaptation."""
    return _distinct_choices(text, "--adaptation", ADAPTATIONS, "values", " (model.adaptation)")


def _distinct_choices(text: str | None, option: str, allowed, noun: str, of: str) -> list[str] | None:
    """A comma-separated list of distinct members of ``allowed`` (None when the option is not given)."""
    if text is None:
        return None
    chosen = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in chosen if m not in allowed]
    if bad or not chosen or len(set(chosen)) != len(chosen):
        raise ConfigError(f"{option} {text!r}: give distinct {noun} among {', '.join(allowed)}{of}, "
                          "separated by commas")
    return chosen


def with_adaptation(config: Config, adaptation: str) -> Config:
    """The configuration with model.adaptation replaced (validated again)."""
    model = ModelSection.model_validate({**config.model.model_dump(exclude_unset=True), "adaptation": adaptation})
    return config.model_copy(update={"model": model})


def _variants(config: Config, models: list[str] | None, adaptations: list[str] | None) -> list[tuple[str, Config]]:
    """(label, configuration) of each MPC run: per disturbance model, per model.adaptation."""
    variants = [("", config)] if models is None else [(m, with_disturbance_model(config, m)) for m in models]
    if adaptations is not None:
        variants = [((f"{name}, " if name else "") + f"adaptation {a}", with_adaptation(c, a))
                    for name, c in variants for a in adaptations]
    return [("mpc" if not name else f"mpc ({name})", c) for name, c in variants]


def with_disturbance_model(config: Config, model: str) -> Config:
    """The configuration with its observer's disturbance model replaced (validated again)."""
    observer = config.observer.model_dump(exclude_unset=True)
    if model != "state":
        observer.pop("disturbance_matrix", None)  # the configured B_d belongs to the state model
    observer.pop("output_disturbance_matrix", None)
    observer["disturbance_model"] = model
    try:
        section = ObserverSection.model_validate(observer)
    except ValueError as e:  # pydantic's ValidationError is a ValueError
        raise ConfigError(f"--disturbance-models {model}: the configuration's [observer] does not fit it ({e})"
                          ) from None
    return config.model_copy(update={"observer": section})


def markdown_table(runs: list[LabelledRun]) -> str:
    lines = [
        "| controller | segment [s] | setpoint h2/h4 [mm] | offset h2 [mm] | offset h4 [mm] "
        "| measured offset h2/h4 [mm] | ripple h2/h4 [mm] | IAE h2 [mm s] | IAE h4 [mm s] "
        "| worst level violation [mm] | worst flow violation [ml/s] | demand outside the flow limits [cycles] "
        "| worst demand [ml/s] | failed solves | safety layer: not auto [cycles] / trips / blind stops / gain alarms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        r = run.summary
        for k, g in enumerate(r.segments):
            mark = " †" if k < len(run.safety_decided) and run.safety_decided[k] else ""
            lines.append(
                f"| {run.label} | {g.start_s:.0f}-{g.end_s:.0f} | {g.setpoint_m[0]*1e3:.1f} / {g.setpoint_m[1]*1e3:.1f} "
                f"| {g.offset_h2_m*1e3:+.3f}{mark} | {g.offset_h4_m*1e3:+.3f}{mark} "
                f"| {g.measured_offset_h2_m*1e3:+.3f} / {g.measured_offset_h4_m*1e3:+.3f} "
                f"| {g.ripple_h2_m*1e3:.3f} / {g.ripple_h4_m*1e3:.3f} "
                f"| {g.iae_h2_m_s*1e3:.0f} | {g.iae_h4_m_s*1e3:.0f} "
                f"| {r.worst_level_violation_m*1e3:.3f} | {r.worst_flow_violation_m3s*1e6:.4f} "
                f"| {r.demand_violations} of {r.cycles} | {_flow(r.worst_demand_m3s)} | {r.failed_solves} "
                f"| {_safety(g)} |"
            )
    lines.append("")
    lines.append("Over the last 100 s of each segment: the offset is the signed mean of h - r of the true level "
                 "(the paper's steady-state offset, Table II), the measured offset the same of the measurement, "
                 "the ripple the standard deviation of the true level. The IAE is over the whole segment.")
    lines.append("The flow violation is of what the pumps got; the demand is the controller's own before the "
                 "clamp to the flow limits (the LQR's, as in the paper's Fig. 8(b)); the worst demand is the one "
                 "farthest outside them ('-': always within).")
    lines += _adoption_lines(runs)
    if any(any(run.safety_decided) for run in runs):
        lines.append("† In some cycle of these 100 s the safety layer, not the controller, decided the pumps (a trip, "
                     "a hold, the safe state): the offset is not the controller's.")
    decided = [f"{run.label} {g.start_s:.0f}-{g.end_s:.0f} s" for run in runs for g in run.summary.segments
               if g.safety_intervened]
    lines.append("The safety layer's column: cycles whose outputs were not the controller's (the safe state), "
                 "high-high trips, blind stops (trip_blind) and model_gain_mismatch alarms in the segment. "
                 + (f"**The safety layer, not the controller, decided these rows: {', '.join(decided)}.**" if decided
                    else "It did not intervene in any row."))
    return "\n".join(lines) + "\n"


def _adoption_lines(runs: list[LabelledRun]) -> list[str]:
    """Under the table: what each adapting run's model adopted, and when (model.adaptation)."""
    lines = []
    for run in runs:
        if run.adaptation == "off":
            continue
        if not run.adoptions:
            lines.append(f"{run.label}: nothing adopted (model.adaptation {run.adaptation}).")
            continue
        said = ", ".join(f"{t:.0f} s (gamma_a {g[0]:.3f}, gamma_b {g[1]:.3f})" for t, g in run.adoptions)
        lines.append(f"{run.label}: {len(run.adoptions)} adoption(s), the model ran on the new split from {said}.")
    return lines


def _safety(g) -> str:
    text = f"{g.cycles_not_auto} / {g.trips} / {g.blind_stops} / {g.gain_alarms}"
    return f"**{text}**" if g.safety_intervened else text


def _flow(value_m3s: float) -> str:
    return "-" if not np.isfinite(value_m3s) else f"{value_m3s * 1e6:.2f}"


def plot_runs(runs: list[LabelledRun], limits):
    """The comparison's figure (the caller saves it): levels and pump commands, a column per controller."""
    plt = pyplot()
    fig, axes = plt.subplots(3, len(runs), figsize=(6 * len(runs) + 2, 9), sharex=True, squeeze=False,
                             layout="constrained")
    for col, run in enumerate(runs):
        r, name = run.summary, run.label.upper()
        t = r.times_s
        for row, (tank, idx) in enumerate([("T2", 1), ("T4", 3)]):
            ax = axes[row][col]
            ax.plot(t, r.true_levels_m[:, idx] * 1e3, label=f"h{idx + 1}")
            ax.plot(t, r.setpoints_m[:, row] * 1e3, "--", label="reference")
            ax.set_ylabel(f"{tank} level [mm]")
            ax.set_title(f"{name}: tank {tank}")
            ax.grid(True, alpha=0.3)
        _draw_interventions(axes, col, r)
        for n, (when, _split) in enumerate(run.adoptions):  # where the model took an adopted split
            for a in range(3):
                axes[a][col].axvline(when, color="tab:green", linestyle=":", linewidth=1.2,
                                     label="model adopted a split" if n == 0 else None)
        ax = axes[2][col]
        lines = ax.plot(t, r.flows_m3s[:, 0] * 1e6, label="pump A q1")
        lines += ax.plot(t, r.flows_m3s[:, 1] * 1e6, label="pump B q2")
        if r.demand_violations:  # the demand the pumps did not get, in the colour of its pump
            for i, pump in enumerate("AB"):
                ax.plot(t, r.demand_flows_m3s[:, i] * 1e6, "--", color=lines[i].get_color(), linewidth=0.8,
                        label=f"pump {pump} demand before the clamp")
        draw_flow_limits(ax, limits)
        ax.set_ylabel("flow [ml/s]")
        ax.set_xlabel("time [s]")
        ax.set_title(f"{name}: pump commands and limits"
                     + (f" (demand outside: {r.demand_violations} cycles)" if r.demand_violations else ""))
        ax.grid(True, alpha=0.3)
    for row in axes:  # one legend per row, beside its last panel: the columns draw the same traces
        legend_beside(row[-1], _row_handles(row))
    return fig


def _row_handles(row) -> list:
    """The legend entries of a row of panels, each label once (the LQR's demand lines only it has)."""
    seen = {}
    for ax in row:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(label, handle)
    return list(seen.values())


def _draw_interventions(axes, col: int, r: RunSummary) -> None:
    """The safety layer's part in column ``col``: the cycles not in auto shaded, each trip or gain alarm a
    line at its time, named in the top panel's title, so no offset is read as the controller's alone."""
    t = r.times_s
    if r.not_auto is not None and r.not_auto.any():
        period = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        edges = np.flatnonzero(np.diff(np.r_[0, r.not_auto.astype(int), 0]))
        for a in range(3):
            for start, end in zip(edges[::2], edges[1::2]):
                axes[a][col].axvspan(t[start], t[end - 1] + period, color="tab:red", alpha=0.15, linewidth=0,
                                     label="not in auto (safety layer)" if start == edges[0] else None)
    for when, _name in r.interventions:
        for a in range(3):
            axes[a][col].axvline(when, color="tab:red", linestyle="-.", linewidth=1)
    if r.interventions or (r.not_auto is not None and r.not_auto.any()):
        names = sorted({name for _, name in r.interventions})
        axes[0][col].set_title(axes[0][col].get_title() + "\nsafety layer intervened: "
                               + (", ".join(names) or f"{int(r.not_auto.sum())} cycles not in auto"),
                               color="tab:red")


def compare(scenario_path, config_path, out_dir, disturbance_models: str | None = None,
            adaptations: str | None = None) -> list[LabelledRun]:
    config = load_config(config_path)
    scenario = load_scenario(scenario_path)
    configs = _variants(config, parse_models(disturbance_models), parse_adaptations(adaptations))
    from qtsd.control import build_controller

    for _label, c in configs:  # every design is checked before the first run starts
        build_controller(c, "mpc")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [_run(label, scenario, c, "mpc") for label, c in configs]
    runs.append(_run("lqr", scenario, config, "lqr"))
    table = markdown_table(runs)
    (out / "comparison.md").write_text(table)
    print(table, end="")
    fig = plot_runs(runs, config.limits)
    fig.savefig(out / "comparison.png", dpi=100)
    pyplot().close(fig)
    print(f"wrote {out / 'comparison.md'} and {out / 'comparison.png'}")
    return runs
