"""`qtsd identify LOG...`: which experiment each log holds, the fits in order, the TOML snippet.

Order matters: the drain and wall tests give a1..a4 from levels alone, the
pump calibration gives the flows from levels alone, and the steady states
need both to turn levels into flows through each hole. A number that is not
identified by the logs given is taken from the configuration recorded in the
first log, and the snippet says so.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qtsd.config import Config
from qtsd.errors import QtsdError
from qtsd.runtime.events import payload
from qtsd.recording.reader import read_run
from qtsd.identify.analyse import Result, fit_drain, fit_gammas, fit_pumps, fit_wall, series_of
from qtsd.identify.experiments import EXPERIMENTS
from qtsd.identify.fits import CONFIDENCE


@dataclass
class Identification:
    """The fits of a set of experiment logs, and the configuration and logs they come from."""

    results: dict[str, Result]
    base: Config  # the configuration recorded in the first log: where the rest comes from
    base_source: str
    logs: list[tuple[str, str]]  # (path, experiment kind)

    @property
    def notes(self) -> list[str]:
        """What the fits' residuals show that their physics leaves out, one line each, in fit order."""
        return list(dict.fromkeys(r.note for r in self.results.values() if r.note))


def experiments_of(run, where: str, given: str | None) -> list[tuple[str, float | None, float | None]]:
    """(kind, from_s, to_s) of each experiment a log holds; None: the whole log.

    In order: the kind given on the command line; the kind a rehearsal
    records in its metadata; else each `qtsd ctl experiment NAME` of a
    daemon's log whose NAME is a kind, from its experiment_start event to its
    experiment_end (so one day's log can hold several experiments).
    """
    recorded = None
    if "experiment" in run.metadata:
        try:
            recorded = json.loads(run.metadata["experiment"])["kind"]
        except (ValueError, KeyError, TypeError):
            raise QtsdError(f"{where}: the metadata `experiment` is not a JSON object with a `kind`") from None
    if given and recorded and given != recorded:
        raise QtsdError(f"{where}: the log holds the experiment {recorded!r}, not {given!r}")
    if given or recorded:
        kind = given or recorded
        if kind not in EXPERIMENTS:
            raise QtsdError(f"{where}: unknown experiment {kind!r}; one of: {', '.join(EXPERIMENTS)}")
        return [(kind, None, None)]
    windows, open_name, open_at = [], None, None
    for e in run.events:
        if e.get("kind") not in ("experiment_start", "experiment_end"):
            continue
        name = (payload(e) or {}).get("name")  # data, or (older logs) JSON in detail
        if not isinstance(name, str):
            raise QtsdError(f"{where}: an {e['kind']} event at t = {e['t_s']:g} s has no experiment name")
        if open_name is not None:  # an end, or a start that replaces the running experiment
            windows.append((open_name, open_at, float(e["t_s"])))
            open_name = None
        if e["kind"] == "experiment_start":
            open_name, open_at = name, float(e["t_s"])
    if open_name is not None:
        windows.append((open_name, open_at, None))
    known = [w for w in windows if w[0] in EXPERIMENTS]
    if not known:
        names = f" (it holds {', '.join(sorted({w[0] for w in windows}))})" if windows else ""
        raise QtsdError(f"{where}: the log does not say which experiment it holds{names}; give --experiment "
                        f"({'|'.join(EXPERIMENTS)}), or name the experiment after its kind: "
                        "qtsd ctl experiment drain-a2 --step 0 0 300")
    return known


def identify(paths, experiment: str | list[str] | None = None) -> Identification:
    """Fit every experiment the logs hold. ``experiment``: one kind for all logs, or one per log."""
    if not paths:
        raise QtsdError("give at least one log")
    kinds = experiment if isinstance(experiment, list) else [experiment] * len(paths)
    if len(kinds) == 1:
        kinds = kinds * len(paths)
    if len(kinds) != len(paths):
        raise QtsdError(f"{len(kinds)} --experiment for {len(paths)} logs: give one for all, or one per log in order")
    by_kind: dict[str, list] = {}
    logs, base, base_source = [], None, None
    for path, given in zip(paths, kinds):
        where = str(path)
        run = read_run(path)
        for kind, from_s, to_s in experiments_of(run, where, given):
            part = where if from_s is None else f"{where} [{from_s:.0f} s-{'end' if to_s is None else f'{to_s:.0f} s'}]"
            by_kind.setdefault(kind, []).append(series_of(run, part, from_s, to_s))
            logs.append((part, kind))
        if base is None:
            base, base_source = run.config, where
    results: dict[str, Result] = {}
    for name, kind, fit in (("a2", "drain-a2", fit_drain), ("a4", "drain-a4", fit_drain),
                            ("a1", "wall-a1", fit_wall), ("a3", "wall-a3", fit_wall)):
        if kind in by_kind:
            results[name] = fit(by_kind[kind], name)
    for kind, pump in (("pump-a", "A"), ("pump-b", "B")):
        if kind in by_kind:
            results.update((r.name, r) for r in fit_pumps(by_kind[kind], pump))
    if "steady-states" in by_kind:
        areas = outlet_areas(results, base)
        k, v0 = pump_law(results, base)
        results.update((r.name, r) for r in fit_gammas(by_kind["steady-states"], areas, k, v0,
                                                       flow_covariance(results)))
    return Identification(results, base, base_source, logs)


FLOW_NUMBERS = ("a1", "a2", "a3", "a4", "flow_per_volt_A", "flow_per_volt_B", "zero_flow_voltage_A",
                "zero_flow_voltage_B")  # what the steady states' flows are made of, in fit_gammas' order


def flow_covariance(results) -> np.ndarray:
    """The covariance of FLOW_NUMBERS as identified (0 for a number kept from the configuration)."""
    cov = np.zeros((len(FLOW_NUMBERS), len(FLOW_NUMBERS)))
    for i, name in enumerate(FLOW_NUMBERS):
        if name in results:
            cov[i, i] = results[name].estimate.std_error ** 2
            for other, c in results[name].covariances:
                j = FLOW_NUMBERS.index(other)
                cov[i, j] = cov[j, i] = c
    return cov


def outlet_areas(results, base: Config) -> list[float]:
    return [results[f"a{i + 1}"].estimate.value if f"a{i + 1}" in results else base.model.outlet_areas_m2[i]
            for i in range(4)]


def pump_law(results, base: Config) -> tuple[list[float], list[float]]:
    k = [results[f"flow_per_volt_{p}"].estimate.value if f"flow_per_volt_{p}" in results
         else base.pumps.flow_per_volt_m3s[j] for j, p in enumerate("AB")]
    v0 = [results[f"zero_flow_voltage_{p}"].estimate.value if f"zero_flow_voltage_{p}" in results
          else base.pumps.zero_flow_voltage_v[j] for j, p in enumerate("AB")]
    return k, v0


def describe(r: Result) -> str:
    lo, hi = r.estimate.interval
    unit = f" {r.unit}" if r.unit else ""
    resid = f"{r.residual_rms * 1e3:.2f} mm" if r.residual_unit == "m" else f"{r.residual_rms:.3g} {r.residual_unit}"
    return (f"{r.name} = {r.estimate.value:.5g}{unit}, {CONFIDENCE:.0%} CI [{lo:.5g}, {hi:.5g}], "
            f"residual RMS {resid}, {r.readings} readings, from {r.source}")


def toml_snippet(ident: Identification) -> str:
    r, base = ident.results, ident.base
    lines = ["# Identified by `qtsd identify` (the paper's Section II.B) from:"]
    lines += [f"#   {path} ({kind})" for path, kind in ident.logs]
    lines.append(f"# Intervals: {CONFIDENCE:.0%} confidence, Student's t on the fit's residual.")
    lines += [f"# note: {note}" for note in ident.notes]
    kept = f"not identified, kept from the configuration recorded in {ident.base_source}"
    model, pumps = [], []
    areas = outlet_areas(r, base)
    if any(f"a{i}" in r for i in range(1, 5)):
        for i in range(1, 5):
            model.append(f"# {describe(r[f'a{i}'])}" if f"a{i}" in r else f"# a{i} = {areas[i - 1]:.5g} m^2, {kept}")
        model.append(f"outlet_areas_m2 = [{', '.join(f'{a:.5g}' for a in areas)}]")
    for name in ("gamma_a", "gamma_b"):
        if name in r:
            model += [f"# {describe(r[name])}", f"{name} = {r[name].estimate.value:.4f}"]
    if any(n.startswith("flow_per_volt") for n in r):
        k, v0 = pump_law(r, base)
        for key, values, unit in (("flow_per_volt", k, "m^3/s per V"), ("zero_flow_voltage", v0, "V")):
            for p, value in zip("AB", values):
                name = f"{key}_{p}"
                pumps.append(f"# {describe(r[name])}" if name in r else f"# {name} = {value:.5g} {unit}, {kept}")
        pumps.append(f"flow_per_volt_m3s = [{', '.join(f'{x:.5g}' for x in k)}]")
        pumps.append(f"zero_flow_voltage_v = [{', '.join(f'{x:.4f}' for x in v0)}]")
    out = lines
    if model:
        out += ["", "[model]"] + model
    if pumps:
        out += ["", "[pumps]"] + pumps
    return "\n".join(out) + "\n"


def write_snippet(ident: Identification, path) -> None:
    Path(path).write_text(toml_snippet(ident))
