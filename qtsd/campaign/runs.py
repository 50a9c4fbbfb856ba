"""Each run of a campaign: its parameters, its seed, its scenario and configuration, checked before anything runs.

Run i is grid point i // samples, sample i % samples. Its numbers come from
``SeedSequence(seed, spawn_key=(i,))`` alone: one child draws the [random]
values (in the spec's order), the other gives the scenario's seed (the sensor
noise). So a run is the same on any worker, in any order, on any machine.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass

import numpy as np

from qtsd.campaign.spec import CampaignSpec, Distribution, Target
from qtsd.errors import ConfigError


@dataclass
class RunPlan:
    """One run of a campaign: its id, seed and parameters, and the scenario and configuration they make."""

    run_id: str
    index: int
    seed: int  # the scenario's seed
    params: dict  # campaign key -> value
    scenario_doc: dict
    config_doc: dict


def run_id(spec: CampaignSpec, index: int) -> str:
    return f"r{index:0{max(6, len(str(spec.total_runs - 1)))}d}"


def _draw(d: Distribution, rng: np.random.Generator):
    if d.kind == "uniform":
        return float(rng.uniform(*d.args))
    if d.kind == "loguniform":
        lo, hi = d.args
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    if d.kind == "choice":
        return copy.deepcopy(d.args[int(rng.integers(len(d.args)))])
    from scipy.special import ndtr, ndtri

    mean, std = d.args
    if not (math.isfinite(d.low) or math.isfinite(d.high)):
        return float(rng.normal(mean, std))
    # Truncated normal by the inverse CDF: one uniform per draw, so the stream does not depend on rejections.
    lo, hi = ndtr((d.low - mean) / std), ndtr((d.high - mean) / std)
    x = mean + std * float(ndtri(lo + (hi - lo) * rng.uniform()))
    return min(max(x, d.low), d.high)


def run_params(spec: CampaignSpec, index: int) -> tuple[dict, int]:
    """The parameters and the scenario seed of run ``index``."""
    point, _sample = divmod(index, spec.samples)
    params = {}
    sizes = [len(v) for v in spec.grid.values()]
    for (key, values), j in zip(spec.grid.items(), np.unravel_index(point, sizes) if sizes else ()):
        params[key] = copy.deepcopy(values[int(j)])
    draws, noise = np.random.SeedSequence(spec.seed, spawn_key=(index,)).spawn(2)
    rng = np.random.default_rng(draws)
    for key, d in spec.random.items():
        params[key] = _draw(d, rng)
    seed = int(noise.generate_state(1, np.uint64)[0] >> np.uint64(1))  # numpy seeds are below 2**63
    return params, seed


def apply(spec: CampaignSpec, params: dict, seed: int | None) -> tuple[dict, dict]:
    """The base documents with ``params`` set (copies; the base is untouched)."""
    scenario, config = copy.deepcopy(spec.scenario_doc), copy.deepcopy(spec.config_doc)
    for key, value in params.items():
        t: Target = spec.targets[key]
        doc = scenario if t.document == "scenario" else config
        *parents, last = t.path
        for p in parents:
            doc = doc[p] if isinstance(p, int) else doc.setdefault(p, {})
            if not isinstance(doc, (dict, list)):
                raise ConfigError(f"{spec.path}: \"{key}\": `{p}` of the base {t.document} is not a table")
        if not isinstance(doc, dict):
            raise ConfigError(f"{spec.path}: \"{key}\": its place in the base {t.document} is not a table")
        doc[last] = copy.deepcopy(value)
    if seed is not None:
        scenario["seed"] = seed
    return scenario, config


def plan(spec: CampaignSpec, index: int) -> RunPlan:
    params, seed = run_params(spec, index)
    scenario, config = apply(spec, params, seed)
    return RunPlan(run_id(spec, index), index, seed, params, scenario, config)


def shown(value) -> str:
    return json.dumps(value) if isinstance(value, (list, dict, str)) else repr(value)


def _validate_config(config_doc: dict, where: str):
    from qtsd.config import parse_config
    from qtsd.control.model import build_linear_model

    config = parse_config(config_doc, f"{where}configuration")
    build_linear_model(config)  # a design that cannot be offset-free, as `qtsd sim` refuses it
    return config


def _validate_scenario(scenario_doc: dict, config, where: str):
    from qtsd.scenario import parse_scenario

    scenario = parse_scenario(scenario_doc, f"{where}scenario")
    scenario.check_fits(config, f"{where}scenario")
    scenario.dry_run_cycles(config.controller.period_s, f"{where}scenario")
    return scenario


def check_all(spec: CampaignSpec) -> None:
    """Raise one ConfigError for the first invalid value of any run; nothing has run yet.

    Each grid value and each end of a distribution's support is first checked alone on the base
    documents, so that the message names the key; then every run's whole documents (a combination,
    or a draw, that breaks a rule across keys), each configuration once.
    """
    try:
        _validate_scenario(spec.scenario_doc, _validate_config(spec.config_doc, ""), "")
    except ConfigError as e:
        raise ConfigError(f"{spec.path}: the base scenario and configuration: {e}") from None
    alone = [(f'[grid] "{k}" = {shown(v)}', k, v) for k, vs in spec.grid.items() for v in vs]
    alone += [(f'[random] "{k}" = {d.kind} {shown(list(d.args))}, at {shown(v)}', k, v)
              for k, d in spec.random.items() for v in d.support_ends()]
    for what, key, value in alone:
        scenario, config = apply(spec, {key: value}, None)
        try:
            _validate_scenario(scenario, _validate_config(config, ""), "")
        except ConfigError as e:
            raise ConfigError(f"{spec.path}: {what}: {e}") from None
    config_keys = [k for k, t in spec.targets.items() if t.document == "config"]
    configs: dict[str, object] = {}
    # Without [random], the samples of a grid point differ only in their seed: one of them is checked.
    step = 1 if spec.random else spec.samples
    for index in range(0, spec.total_runs, step):
        params, _ = run_params(spec, index)
        config_key = json.dumps([params[k] for k in config_keys], default=repr)
        scenario, config = apply(spec, params, None)
        try:
            if config_key not in configs:
                configs[config_key] = _validate_config(config, "")
            _validate_scenario(scenario, configs[config_key], "")
        except ConfigError as e:
            given = ", ".join(f'"{k}" = {shown(v)}' for k, v in params.items())
            raise ConfigError(f"{spec.path}: run {run_id(spec, index)} ({given}): {e}") from None


# -- the run's files ------------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # the shortest text that reads back as the same double; TOML accepts 1e-05
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML for {type(v).__name__}")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "a").replace("-", "a").isalnum() and k.isascii() else json.dumps(k)


def to_toml(doc: dict, header: str = "") -> str:
    """TOML text that tomllib reads back to exactly ``doc`` (checked: a run file must be exact)."""
    import tomllib

    lines = [f"# {line}" for line in header.splitlines()]
    scalars = {k: v for k, v in doc.items() if not isinstance(v, dict) and not _tables(v)}
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items()]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += ["", f"[{_toml_key(k)}]"] + [f"{_toml_key(a)} = {_toml_value(b)}" for a, b in v.items()]
        elif _tables(v):
            for item in v:
                lines += ["", f"[[{_toml_key(k)}]]"] + [f"{_toml_key(a)} = {_toml_value(b)}" for a, b in item.items()]
    text = "\n".join(lines) + "\n"
    if tomllib.loads(text) != doc:
        raise ValueError("the TOML writer did not reproduce the document")
    return text


def _tables(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)
