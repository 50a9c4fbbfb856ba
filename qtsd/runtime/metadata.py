"""The run's metadata (the MCAP's "qtsd" record): built here for every kind of run."""

from __future__ import annotations

import json

from qtsd import __version__
from qtsd.config import Config


def run_metadata(config: Config, controller: str, *, mode: str | None = None, scenario=None,
                 experiment: dict | None = None) -> dict[str, str]:
    """``controller``: the kind that ran (`qtsd replay` rebuilds it), or what stands in for it (the plant side);
    ``mode``: "daemon" for `qtsd run`; ``scenario``: the simulated plant's; ``experiment``: a rehearsal's plan."""
    metadata = {"version": __version__, "controller": controller, "config": config.model_dump_json()}
    if mode is not None:
        metadata["mode"] = mode
    if scenario is not None:
        metadata["scenario"] = scenario.model_dump_json()
    if experiment is not None:
        metadata["experiment"] = json.dumps(experiment)
    return metadata
