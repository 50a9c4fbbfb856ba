"""`qtsd compare`: MPC and LQR on one scenario, a Markdown table and a figure like Figs. 5-8."""

from __future__ import annotations

from pathlib import Path

from qtsd.config import load_config
from qtsd.tools.plot import draw_flow_limits, pyplot
from qtsd.sim.scenario import load_scenario
from qtsd.sim.dry_run import RunSummary, run_scenario


def markdown_table(runs: list[RunSummary]) -> str:
    lines = [
        "| controller | segment [s] | setpoint h2/h4 [mm] | offset h2 [mm] | offset h4 [mm] | IAE h2 [mm s] "
        "| IAE h4 [mm s] | worst level violation [mm] | worst flow violation [ml/s] | failed solves |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        for g in r.segments:
            lines.append(
                f"| {r.controller} | {g.start_s:.0f}-{g.end_s:.0f} | {g.setpoint_m[0]*1e3:.1f} / {g.setpoint_m[1]*1e3:.1f} "
                f"| {g.offset_h2_m*1e3:.3f} | {g.offset_h4_m*1e3:.3f} | {g.iae_h2_m_s*1e3:.0f} | {g.iae_h4_m_s*1e3:.0f} "
                f"| {r.worst_level_violation_m*1e3:.3f} | {r.worst_flow_violation_m3s*1e6:.4f} | {r.failed_solves} |"
            )
    lines.append("")
    lines.append("Offsets are the mean |h - r| of the true level over the last 100 s of each segment.")
    return "\n".join(lines) + "\n"


def plot_runs(runs: list[RunSummary], path: Path, limits) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(3, len(runs), figsize=(6 * len(runs), 9), sharex=True, squeeze=False)
    for col, r in enumerate(runs):
        t = r.times_s
        for row, (tank, idx) in enumerate([("T2", 1), ("T4", 3)]):
            ax = axes[row][col]
            ax.plot(t, r.true_levels_m[:, idx] * 1e3, label=f"h{idx + 1}")
            ax.plot(t, r.setpoints_m[:, row] * 1e3, "--", label="reference")
            ax.set_ylabel(f"{tank} level [mm]")
            ax.set_title(f"{r.controller.upper()}: tank {tank}")
            ax.legend(loc="lower right")
            ax.grid(True, alpha=0.3)
        ax = axes[2][col]
        ax.plot(t, r.flows_m3s[:, 0] * 1e6, label="pump A q1")
        ax.plot(t, r.flows_m3s[:, 1] * 1e6, label="pump B q2")
        draw_flow_limits(ax, limits)
        ax.set_ylabel("flow [ml/s]")
        ax.set_xlabel("time [s]")
        ax.set_title(f"{r.controller.upper()}: pump commands and limits")
        ax.legend(loc="lower right")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def compare(scenario_path, config_path, out_dir) -> list[RunSummary]:
    config = load_config(config_path)
    scenario = load_scenario(scenario_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [run_scenario(scenario, config, kind) for kind in ("mpc", "lqr")]
    table = markdown_table(runs)
    (out / "comparison.md").write_text(table)
    print(table, end="")
    plot_runs(runs, out / "comparison.png", config.limits)
    print(f"wrote {out / 'comparison.md'} and {out / 'comparison.png'}")
    return runs
