"""The campaign spec: a TOML file naming a base scenario and configuration, a grid and distributions.

    scenario = "../scenarios/paper-table2.toml"   # paths relative to the spec file
    config = "../sim.toml"                        # optional
    samples = 20                                  # draws per grid point (default 1)
    seed = 1                                      # the campaign's seed (default 0)
    [grid]
    "plant.gamma_a" = [0.2, 0.3, 0.4]
    [random]
    "plant.sensor_noise_std_m" = { normal = [5e-4, 1e-4], min = 0.0 }

What a key sets (``target``) is checked here; whether its value is valid is the loaders' word
(qtsd.campaign.runs applies every value to the base documents and validates them).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from qtsd.config import SimDriverSection, load_toml
from qtsd.errors import ConfigError, did_you_mean

MAX_RUNS = 1_000_000  # a spec that asks for more is a mistake (a million runs is days on a cluster)
SPEC_KEYS = ("scenario", "config", "samples", "seed", "grid", "random")
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice")
# Configuration keys no campaign run reads: every run is a dry run (qtsd.sim.dry_run) on the simulated
# DAQ, on plant time, with no socket, no log directory and no reconnect. A key here (or below a section
# here) is refused by name with the reason, instead of a table whose rows all say `ok` for one run.
NOT_IN_A_DRY_RUN = {
    "driver.kind": "every run of a campaign is a dry run on the simulated DAQ, whatever driver.kind names",
    "service": "the daemon's control socket, scheduling and start-up setpoint; a dry run has none "
               "(its setpoints are the scenario's)",
    "recorder": "the daemon's log directory, rotation and retention; a dry run writes no log directory",
    "safety.stall_s": "the daemon's watchdog on a stalled cycle; a dry run runs on plant time and cannot stall",
    "safety.reopen_backoff_s": "the daemon's reopening of a lost DAQ; a dry run never reopens its simulated DAQ",
}
SIM_DRIVER_KEYS = tuple(k for k in SimDriverSection.model_fields if k != "kind")  # the simulated ADC


@dataclass(frozen=True)
class Target:
    """Where a campaign key writes: the scenario or the configuration, and the path inside it."""

    document: str  # "scenario" or "config"
    path: tuple  # keys (str) and list indices (int) from the document's top
    event_kind: str | None = None  # event.KIND...: path[1] is the index among the events of this kind


@dataclass(frozen=True)
class Distribution:
    """A ``[random]`` key's distribution: uniform, loguniform, normal (perhaps truncated) or choice."""

    kind: str  # one of DISTRIBUTIONS
    args: tuple  # uniform/loguniform: (low, high); normal: (mean, std); choice: the values
    low: float = -math.inf  # normal only: truncated to [low, high]
    high: float = math.inf

    def support_ends(self) -> list:
        """The values at the edges of the support (every value, for a choice): each must be valid."""
        if self.kind == "choice":
            return list(self.args)
        if self.kind == "normal":
            return [v for v in (self.low, self.high) if math.isfinite(v)]
        return list(self.args)


@dataclass
class CampaignSpec:
    """A campaign spec as read: its base documents, grid, distributions and where each key writes."""

    path: Path
    scenario_path: Path | None
    config_path: Path | None
    scenario_doc: dict  # the base documents as read (the built-in default scenario as a dict)
    config_doc: dict
    samples: int
    seed: int
    grid: dict[str, list] = field(default_factory=dict)  # in the file's order: the last key varies fastest
    random: dict[str, Distribution] = field(default_factory=dict)
    targets: dict[str, Target] = field(default_factory=dict)

    @property
    def grid_points(self) -> int:
        return math.prod(len(v) for v in self.grid.values())

    @property
    def total_runs(self) -> int:
        return self.grid_points * self.samples

    def fingerprint(self) -> str:
        """What the results depend on: the base documents' contents, the grid, the draws and the seed."""
        doc = {"scenario": self.scenario_doc, "config": self.config_doc, "samples": self.samples,
               "seed": self.seed, "grid": self.grid,
               "random": {k: [d.kind, list(d.args), repr(d.low), repr(d.high)] for k, d in self.random.items()}}
        return hashlib.sha256(json.dumps(doc, sort_keys=True, default=repr).encode()).hexdigest()


def _fail(where, message: str):
    raise ConfigError(f"{where}: {message}")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _not_in_a_dry_run(key: str, config_doc: dict) -> str | None:
    """Why a dry run cannot vary this configuration key; None if it can."""
    for name, why in NOT_IN_A_DRY_RUN.items():
        if key == name or key.startswith(name + "."):
            return why
    if key.startswith("driver."):
        table = config_doc.get("driver")
        kind = table.get("kind", "sim") if isinstance(table, dict) else "sim"
        if kind != "sim":
            return (f"the base configuration's driver is {kind!r}, which a dry run replaces by the simulated DAQ "
                    "with its default ADC")
        if key.split(".")[1] in SIM_DRIVER_KEYS:
            return None
        return f"the simulated DAQ has only {', '.join('driver.' + k for k in SIM_DRIVER_KEYS)}"
    return None


def target_of(key: str, scenario_doc: dict, where, config_doc: dict | None = None) -> Target:
    """The place a campaign key sets, or ConfigError naming the key (and why, for one a dry run never reads)."""
    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        _fail(where, f'"{key}": a key is `plant.NAME`, `setpoint.N.NAME`, `event.KIND.NAME`, '
                     f"`event.KIND.N.NAME` or `SECTION.NAME` of the configuration")
    head = parts[0]
    if head == "plant":
        return Target("scenario", ("plant", *parts[1:]))
    if head == "setpoint":
        setpoints = scenario_doc.get("setpoint", [])
        if len(parts) != 3 or not re.fullmatch(r"[1-9][0-9]*", parts[1]):
            _fail(where, f'"{key}": a setpoint key is `setpoint.N.NAME`, N from 1 (the first entry)')
        n = int(parts[1])
        if n > len(setpoints):
            _fail(where, f'"{key}": the base scenario has {len(setpoints)} setpoint entries')
        return Target("scenario", ("setpoint", n - 1, parts[2]))
    if head == "event":
        kind = parts[1]
        n, rest = (int(parts[2]), parts[3:]) if len(parts) >= 4 and re.fullmatch(r"[1-9][0-9]*", parts[2]) \
            else (1, parts[2:])
        if len(rest) != 1:
            _fail(where, f'"{key}": an event key is `event.KIND.NAME` (the first event of KIND) or `event.KIND.N.NAME`')
        of_kind = [i for i, e in enumerate(scenario_doc.get("event", [])) if isinstance(e, dict) and e.get("kind") == kind]
        if n > len(of_kind):
            kinds = {e.get("kind") for e in scenario_doc.get("event", []) if isinstance(e, dict)}
            _fail(where, f'"{key}": the base scenario has {len(of_kind)} event(s) of kind {kind!r}'
                         + (did_you_mean(kind, sorted(map(str, kinds)), "event.") if not of_kind else ""))
        if rest[0] == "kind":
            _fail(where, f'"{key}": an event\'s kind is not a parameter')
        return Target("scenario", ("event", of_kind[n - 1], rest[0]), event_kind=kind)
    if head in ("seed", "duration_s") and len(parts) == 1:
        _fail(where, f'"{key}": not a parameter')
    from qtsd.config import Config

    if head not in Config.model_fields:
        _fail(where, f'"{key}": `{head}` is neither `plant`, `setpoint`, `event` of the scenario nor a section of '
                     "the configuration" + did_you_mean(head, ("plant", "setpoint", "event", *Config.model_fields)))
    why = _not_in_a_dry_run(key, config_doc or {})
    if why:
        _fail(where, f'"{key}": a campaign cannot vary it: {why}')
    return Target("config", tuple(parts))


def _distribution(key: str, value, where) -> Distribution:
    name = f'[random] "{key}"'
    if not isinstance(value, dict):
        _fail(where, f"{name}: a distribution is an inline table, e.g. {{ uniform = [0.2, 0.4] }}")
    kinds = [k for k in value if k in DISTRIBUTIONS]
    unknown = [k for k in value if k not in DISTRIBUTIONS + ("min", "max")]
    if unknown:
        _fail(where, f"{name}: unknown field `{unknown[0]}`; a distribution is one of {', '.join(DISTRIBUTIONS)} "
                     f"(normal may have min and max){did_you_mean(unknown[0], DISTRIBUTIONS + ('min', 'max'))}")
    if len(kinds) != 1:
        _fail(where, f"{name}: give exactly one of {', '.join(DISTRIBUTIONS)}")
    kind = kinds[0]
    args = value[kind]
    if kind == "choice":
        if not isinstance(args, list) or not args:
            _fail(where, f"{name}: choice needs a non-empty list of values")
        if "min" in value or "max" in value:
            _fail(where, f"{name}: min and max apply to normal only")
        return Distribution(kind, tuple(args))
    if not (isinstance(args, list) and len(args) == 2 and all(_number(a) for a in args)):
        _fail(where, f"{name}: {kind} needs two finite numbers, got {args!r}")
    a, b = (float(x) for x in args)
    if kind in ("uniform", "loguniform"):
        if "min" in value or "max" in value:
            _fail(where, f"{name}: min and max apply to normal only (the bounds of {kind} are its two numbers)")
        if not a < b:
            _fail(where, f"{name}: {kind} = [{a:g}, {b:g}] is empty: the first number must be below the second")
        if kind == "loguniform" and a <= 0:
            _fail(where, f"{name}: loguniform needs bounds above 0, got {a:g}")
        return Distribution(kind, (a, b))
    if not b > 0:
        _fail(where, f"{name}: normal = [{a:g}, {b:g}]: the standard deviation must be above 0")
    bounds = [value.get("min", -math.inf), value.get("max", math.inf)]
    for label, v in zip(("min", "max"), bounds):
        if label in value and not _number(v):
            _fail(where, f"{name}: {label} must be a finite number, got {v!r}")
    low, high = (float(v) for v in bounds)
    if not low < high:
        _fail(where, f"{name}: min ({low:g}) must be below max ({high:g})")
    from scipy.special import ndtr

    if ndtr((high - a) / b) - ndtr((low - a) / b) < 1e-9:
        _fail(where, f"{name}: normal = [{a:g}, {b:g}] has no probability left within [{low:g}, {high:g}]")
    return Distribution(kind, (a, b), low, high)


def _path(spec_path: Path, value, key: str) -> Path:
    if not isinstance(value, str) or not value:
        _fail(spec_path, f"`{key}` must be a path (text), got {value!r}")
    return (spec_path.parent / value).resolve()


def _refuse_swapped(path: Path, doc: dict, scenario_doc: dict, config_doc: dict) -> None:
    """A configuration named as the base scenario, or the reverse, is refused as what it is."""
    from qtsd.config import Config
    from qtsd.scenario import Scenario

    scenario, config = set(Scenario.model_fields), set(Config.model_fields)
    for key, base, kind, keys, other, others in (("scenario", scenario_doc, "scenario", scenario, "config", config),
                                                 ("config", config_doc, "configuration", config, "scenario", scenario)):
        if base and set(base) <= others and not set(base) <= keys:
            _fail(path, f"`{key}` = {doc[key]!r} is a {'configuration' if other == 'config' else 'scenario'}, not a "
                        f"{kind}; did you mean `{other} = {doc[key]!r}`?")


def load_spec(path: str | Path) -> CampaignSpec:
    """The spec of ``path`` with its base documents read, or one ConfigError naming the key."""
    from qtsd.scenario import DEFAULT_SCENARIO

    path = Path(path)
    doc = load_toml(path)
    for key in doc:
        if key not in SPEC_KEYS:
            _fail(path, f"unknown key `{key}`; a spec has {', '.join(SPEC_KEYS)}{did_you_mean(key, SPEC_KEYS)}")
    scenario_path = _path(path, doc["scenario"], "scenario") if "scenario" in doc else None
    config_path = _path(path, doc["config"], "config") if "config" in doc else None
    scenario_doc = load_toml(scenario_path) if scenario_path else DEFAULT_SCENARIO.model_dump(exclude_none=True)
    config_doc = load_toml(config_path) if config_path else {}
    _refuse_swapped(path, doc, scenario_doc, config_doc)
    samples, seed = doc.get("samples", 1), doc.get("seed", 0)
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 1):
        _fail(path, f"`samples` = {samples!r}: must be a whole number of at least 1")
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        _fail(path, f"`seed` = {seed!r}: must be a whole number of at least 0")
    grid, random = doc.get("grid", {}), doc.get("random", {})
    for name, table in (("grid", grid), ("random", random)):
        if not isinstance(table, dict):
            _fail(path, f"`{name}` must be a table ([{name}])")
    spec = CampaignSpec(path, scenario_path, config_path, scenario_doc, config_doc, samples, seed)
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            _fail(path, f'[grid] "{key}": needs a non-empty list of values, got {values!r}')
        spec.targets[key] = target_of(key, scenario_doc, path, config_doc)
        spec.grid[key] = values
    for key, value in random.items():
        if key in grid:
            _fail(path, f'"{key}" is in both [grid] and [random]')
        spec.targets[key] = target_of(key, scenario_doc, path, config_doc)
        spec.random[key] = _distribution(key, value, path)
    seen: dict[tuple, str] = {}
    for key, t in spec.targets.items():
        if (t.document, t.path) in seen:
            _fail(path, f'"{key}" sets the same value as "{seen[(t.document, t.path)]}"')
        seen[(t.document, t.path)] = key
    if spec.total_runs > MAX_RUNS:
        _fail(path, f"{spec.grid_points} grid points x {samples} samples = {spec.total_runs} runs, more than "
                    f"the {MAX_RUNS} a campaign may have")
    return spec
