"""What docs/identification.md states of the fits' rules are the fits' constants, and every `qtsd ctl` line the
operator is told to type - on this page, the operating page and the safety page - is one the command line takes
and the daemon's request check accepts with the default configuration (a page's command that the daemon refuses
would stop an experiment before it starts)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from qtsd.config import Config, parse_config

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
PAGE = re.sub(r"\s+", " ", (DOCS / "identification.md").read_text())


def test_the_fit_rules_the_page_gives_are_the_fits():
    """"The fit judges each hold over its last 200 s. It refuses a hold in which a level still moves by more than
    1 mm in that time."; "The fit uses the time after each stop, until h1 − h2 falls below 5 mm."; "Fill the merged
    tank to about 180 mm"; "four flow pairs, each held 25 min"; "its 95 % confidence interval"; "When the data show
    one beyond 99.9 %" """
    from qtsd.identify.analyse import SETTLE_WINDOW_S, SETTLED_DRIFT_M, WALL_MIN_DIFF_M
    from qtsd.identify.experiments import FILLED_LEVEL_M, STEADY_HOLD_S
    from qtsd.identify.fits import CONFIDENCE, NOTE_CONFIDENCE

    assert f"each hold over its last {SETTLE_WINDOW_S:g} s" in PAGE
    assert f"a level still moves by more than {SETTLED_DRIFT_M * 1e3:g} mm in that time" in PAGE
    assert f"until h1 − h2 falls below {WALL_MIN_DIFF_M * 1e3:g} mm" in PAGE
    assert f"Fill the merged tank to about {FILLED_LEVEL_M * 1e3:g} mm" in PAGE
    assert f"four flow pairs, each held {STEADY_HOLD_S / 60:g} min" in PAGE
    assert f"its {CONFIDENCE * 100:g} % confidence interval" in PAGE
    assert f"When the data show one beyond {NOTE_CONFIDENCE * 100:g} %" in PAGE


def _typed_lines() -> list[tuple[str, str]]:
    """Each whole `qtsd ctl ...` line of the pages (in code spans and blocks), without placeholders."""
    found = []
    for page in ("identification.md", "operating.md", "safety.md"):
        text = (DOCS / page).read_text()
        for m in re.finditer(r"(?:`|^ {4})(qtsd ctl [^`\n#]*)", text, re.M):
            line = m.group(1).strip()
            if "..." in line or "--help" in line or '""' in line or re.search(r"\b[A-Z][A-Z_]*\b(?!\d)", line
                                                                              .replace("T2", "")):
                continue  # a placeholder (NAME, A B, HOLD_S), a shortened line, or a refusal the page shows
            found.append((page, line))
    return found


def test_the_pages_show_enough_commands_to_check():
    lines = {line for _, line in _typed_lines()}
    assert len(lines) >= 15
    assert any(line.startswith("qtsd ctl experiment pump-a") for line in lines)


@pytest.mark.parametrize("page, line", _typed_lines(), ids=lambda v: v[:60])
def test_every_command_the_pages_tell_the_operator_to_type_is_accepted(page, line):
    from qtsd.cli.ctl import build_request
    from qtsd.cli.main import build_parser
    from qtsd.runtime.commands import parse

    words = shlex.split(line)[1:]
    if words[1:2] == ["--socket"]:
        del words[1:3]
    args = build_parser().parse_args(words)
    request = build_request(args)
    # a model command is for a daemon whose model adapts (docs/adaptation.md); with adaptation off it is refused
    config = parse_config({"model": {"adaptation": "adopt"}}) if request["cmd"] == "model" else Config()
    parse(request, config)  # raises ValueError with the daemon's reason if it would refuse it
