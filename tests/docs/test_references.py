"""The generated references list every configuration key and every log field of the code, each with its
unit and its default (issue 24: "they cannot drift from the code").

The keys and fields are walked here from the code itself (qtsd.config.Config, each driver's section,
the recorder's TOPICS and the event payload schema); the pages are the hook's output, the same text
`mkdocs build` puts on the site. A default is read back from its cell as TOML and compared with
pydantic's default, and a unit is the one the project's naming rule gives (GUIDE.md: `_m`, `_m3s`, `_s`).
"""

from __future__ import annotations

import importlib.util
import logging
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# The naming rule, as the guide states it and the configuration keys use it: suffix -> unit.
SUFFIX_UNITS = [("_m_s2", "m/s²"), ("_m3s", "m³/s"), ("_m2", "m²"), ("_per_m", "1/m"), ("_ohm", "Ω"),
                ("_bytes", "bytes"), ("_m", "m"), ("_s", "s"), ("_v", "V")]


def _hook():
    spec = importlib.util.spec_from_file_location("qtsd_docs_references", ROOT / "docs" / "hooks" / "references.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _table(markdown: str) -> dict[tuple[str, str], list[str]]:
    """(section title, first cell) -> the row's cells, from the generated Markdown."""
    rows, title = {}, None
    for line in markdown.splitlines():
        if line.startswith("### "):
            title = line[4:]
        elif line.startswith("| `"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
            rows[(title, cells[0].strip("`"))] = cells
    return rows


def _expected_unit(name: str) -> str | None:
    for suffix, unit in SUFFIX_UNITS:
        if name.endswith(suffix) and not name.endswith("_ma_to_m"):
            return unit
    return None


def _config_keys():
    from drivers import driver_kinds, driver_section
    from qtsd.config import Config

    for section, field in Config.model_fields.items():
        if section != "driver":
            for name, f in field.annotation.model_fields.items():
                yield f"`[{section}]`", f"{section}.{name}", name, f
    for kind in driver_kinds():
        for name, f in driver_section(kind).model_fields.items():
            yield f'`[driver]` with `kind = "{kind}"`', f"driver.{name}", name, f


def test_every_configuration_key_is_listed_with_its_unit_and_default():
    rows = _table(_hook().config_reference())
    keys = list(_config_keys())
    assert len(keys) >= 100
    for title, key, name, field in keys:
        assert (title, key) in rows, f"{key} is not in the configuration reference ({title})"
        _, unit, default, allowed, meaning = rows[(title, key)]
        if _expected_unit(name):
            assert unit == _expected_unit(name), (key, unit)
        else:
            assert unit and unit != "?", (key, unit)
        assert meaning, f"{key} has no description"
        cell = default.strip("`")
        if field.is_required():
            assert cell == "required", key
        elif field.get_default(call_default_factory=True) is None:
            assert cell == "none", key
        else:
            assert tomllib.loads(f"v = {cell}")["v"] == field.get_default(call_default_factory=True), (key, cell)


def test_the_bounds_are_the_models():
    rows = _table(_hook().config_reference())
    assert rows[("`[controller]`", "controller.period_s")][3] == "0.1 to 3600"
    assert rows[("`[model]`", "model.tank_height_m")][3] == "above 0 to 10"
    assert rows[("`[model]`", "model.tank_areas_m2")][3] == "4 values, each 1e-05 to 1"
    assert '"kalman" or "poles"' in rows[("`[observer]`", "observer.design")][3]


def _log_fields():
    from qtsd.recording.writer import TOPICS
    from qtsd.runtime.events import DATA_SCHEMA
    from qtsd.record import CYCLE_FIELDS

    # the record table, in the cycle's channel and its detail one (qtsd.record, Field.detail)
    assert set(TOPICS["/qtsd/cycle"]["properties"]) | set(TOPICS["/qtsd/cycle/detail"]["properties"]) == \
        {f.name for f in CYCLE_FIELDS}
    for topic, schema in [*TOPICS.items(), ("/qtsd/event data", DATA_SCHEMA)]:
        for name in schema["properties"]:
            yield topic, name, name in schema.get("required", ())


def test_every_log_field_is_listed_with_its_unit_and_whether_it_is_always_there():
    rows = _table(_hook().log_fields())
    fields = list(_log_fields())
    assert len(fields) >= 60
    for topic, name, required in fields:
        assert (f"`{topic}`", name) in rows, f"{topic} {name} is not in the log reference"
        _, unit, when, kind, meaning = rows[(f"`{topic}`", name)]
        if _expected_unit(name):
            assert unit == _expected_unit(name), (topic, name, unit)
        else:
            assert unit and unit != "?", (topic, name, unit)
        assert when == ("always" if required else "optional"), (topic, name, when)
        assert meaning, f"{topic} {name} has no description"


def test_a_name_with_no_unit_rule_fails_loudly():
    hook = _hook()
    with pytest.raises(hook.NoUnitRule, match="'flow_rate' has no unit rule"):
        hook.unit_of("flow_rate")
    assert hook.unit_of("levels_m") == "m" and hook.unit_of("target_flows_m3s") == "m³/s"


def test_a_key_without_a_description_is_a_warning_which_strict_turns_into_a_failed_build(caplog, monkeypatch):
    hook = _hook()
    monkeypatch.setitem(hook.DESCRIPTIONS, "config", {k: v for k, v in hook.DESCRIPTIONS["config"].items()
                                                      if k != "controller.horizon"})
    with caplog.at_level(logging.WARNING, logger="mkdocs.plugins.qtsd"):
        hook.config_reference()
    assert any("'controller.horizon'" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_the_site_builds_strict_and_its_pages_hold_the_references(tmp_path):
    """What .ci/run does: mkdocs build --strict; the built pages carry every key and field."""
    pytest.importorskip("mkdocs")
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={"PATH": "/usr/bin:/bin", "NO_MKDOCS_2_WARNING": "1"})
    assert done.returncode == 0, done.stderr
    config_page = (tmp_path / "configuration" / "index.html").read_text()
    log_page = (tmp_path / "log" / "index.html").read_text()
    for _, key, _, _ in _config_keys():
        assert f"<code>{key}</code>" in config_page, key
    for _, name, _ in _log_fields():
        assert f"<code>{name}</code>" in log_page, name


def test_every_scenario_key_is_listed_with_its_unit_and_default():
    import typing as t

    from qtsd.scenario import PlantTruth, Scenario, Setpoint

    rows = {key: cells for (_, key), cells in _table(_hook().scenario_reference()).items()}
    events = t.get_args(t.get_args(t.get_args(Scenario.model_fields["event"].annotation)[0])[0])
    keys = [(name, f) for name, f in Scenario.model_fields.items() if name not in ("plant", "setpoint", "event")]
    keys += [(f"plant.{name}", f) for name, f in PlantTruth.model_fields.items()]
    keys += [(f"setpoint.{name}", f) for name, f in Setpoint.model_fields.items()]
    keys += [(f"event.{name}", f) for model in events for name, f in model.model_fields.items() if name != "kind"]
    assert len(events) == 7 and len(keys) >= 25
    for key, field in keys:
        assert key in rows, f"{key} is not in the scenario reference"
        _, unit, default, _, meaning = rows[key]
        name = key.rsplit(".", 1)[-1]
        assert unit == (_expected_unit(name) or unit) and unit != "?", (key, unit)
        assert meaning, key
        cell = default.strip("`")
        if field.is_required():
            assert cell == "required", key
        elif field.get_default() is None:
            assert cell == "none", key
        else:
            assert tomllib.loads(f"v = {cell}")["v"] == field.get_default(), (key, cell)
