"""What docs/scenarios.md says of the shipped scenarios: it names every file of config/scenarios/ (a scenario
that ships without a word on the page is one a user cannot find), and each one it names exists."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAGE = (ROOT / "docs" / "scenarios.md").read_text()


def test_the_page_names_every_shipped_scenario():
    """"The scenarios that ship are `paper-table2.toml` (the Done-when experiment), `leak-and-valve.toml`, [...]" """
    paragraph = PAGE.split("The scenarios that ship are", 1)[1].split("`qtsd run --scenario`", 1)[0]
    named = set(re.findall(r"`([\w-]+\.toml)`", paragraph))
    shipped = {p.name for p in (ROOT / "config" / "scenarios").glob("*.toml")}
    assert len(shipped) >= 12
    assert shipped - named == set(), f"shipped but not on the page: {sorted(shipped - named)}"
    assert named - shipped == set(), f"on the page but not shipped: {sorted(named - shipped)}"


def test_the_one_scenario_said_to_raise_the_gain_alarm_names_its_sign():
    """"`wrong-gain-sign.toml` (a plant with γa = γb = 0.6 under the default model [...])" - the file's plant is
    that, and the default model's split is the other sign."""
    from qtsd.config import Config
    from qtsd.scenario import load_scenario

    plant = load_scenario(ROOT / "config" / "scenarios" / "wrong-gain-sign.toml").plant
    model = Config().model
    assert plant.gamma_a == plant.gamma_b == 0.6 and "γa = γb = 0.6" in PAGE
    assert (1 - plant.gamma_a - plant.gamma_b) * (1 - model.gamma_a - model.gamma_b) < 0
