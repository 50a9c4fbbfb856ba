"""No CSV that `qtsd export` writes holds a cell that a spreadsheet would evaluate (CSV injection).

The rule and the hostile strings are OWASP's (tests/helpers/spreadsheet_rules.py), not qtsd's
own code. The red team's way in was an experiment named like a formula, through `qtsd ctl`,
then `qtsd export`: that is refused at the door now, and every text the export writes is
escaped besides, for logs written before the door was shut.
"""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import warm
from helpers.spreadsheet_rules import HOSTILE, OWASP_TRIGGERS, TRIGGERS, evaluated_cells, libreoffice_formulas
from qtsd.config import Config
from qtsd.recording.writer import Recorder
from qtsd.runtime.events import experiment_end, experiment_start, scenario_event
from qtsd.scenario import SensorBias
from qtsd.tools import spreadsheet

ROOT = Path(__file__).resolve().parents[2]
REPORTED = ['=HYPERLINK("http://127.0.0.1:1/x?"&A1,"open")', '@SUM(1+1)*cmd|"/C calc"!A0']


def _qtsd(*args) -> subprocess.CompletedProcess:
    return warm.run([sys.executable, "-m", "qtsd.cli", *map(str, args)], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_the_reported_experiment_names_are_refused_by_qtsd_ctl_and_the_export_holds_no_formula(daemon_factory,
                                                                                            tmp_path):
    """As found: `qtsd ctl experiment NAME --step ...` with a formula for a name, then `qtsd export`."""
    d = daemon_factory(speed=100)
    d.wait_ready()
    for name in REPORTED:
        done = _qtsd("ctl", "--socket", d.socket, "experiment", name, "--step", "6e-6", "5e-6", "8")
        lines = done.stderr.strip().splitlines()
        assert done.returncode != 0 and len(lines) == 1, done.stderr
        assert "experiment: name" in lines[0] and "refused" in lines[0] and "A-Z a-z 0-9" in lines[0], lines[0]
        assert "Traceback" not in done.stderr
    ok = _qtsd("ctl", "--socket", d.socket, "experiment", "drain-a2", "--step", "0", "0", "8")
    assert ok.returncode == 0, ok.stderr  # the names docs/commands.md allows still go
    started = d.ctl({"cmd": "status"})["t_s"]
    d.wait_plant_time(started + 12)
    d.stop()
    exported = _qtsd("export", d.log, "--csv", tmp_path / "csv")
    assert exported.returncode == 0, exported.stderr
    events = tmp_path / "csv" / "event.csv"
    assert evaluated_cells(events) == []
    names = {r["data.name"] for r in _rows(events)}
    assert "drain-a2" in names and not names & set(REPORTED)
    for f in (tmp_path / "csv").glob("*.csv"):
        assert evaluated_cells(f) == [], f


@pytest.mark.slow
def test_an_export_of_hostile_text_in_a_log_holds_no_cell_a_spreadsheet_evaluates(tmp_path):
    """A log that holds such text (written before the names were checked, or by another tool): every
    detail and data field is escaped, and the text is kept behind its single quote."""
    log = tmp_path / "hostile.mcap"
    with Recorder(log, 0, {"config": Config().model_dump_json()}) as rec:
        for k, text in enumerate(HOSTILE):
            rec.event(float(k), "experiment_start", *experiment_start(text, [((6e-6, 5e-6), 8.0)]))
            rec.event(float(k), "experiment_end", text, experiment_end(text, text)[1])
        bias = SensorBias(kind="sensor_bias", at_s=99.0, channel=1, bias_m=-0.0125)
        rec.event(99.0, bias.kind, *scenario_event(bias))
    done = _qtsd("export", log, "--csv", tmp_path / "csv")
    assert done.returncode == 0, done.stderr
    events = tmp_path / "csv" / "event.csv"
    assert evaluated_cells(events) == []
    rows = _rows(events)
    ends = [r for r in rows if r["kind"] == "experiment_end"]
    for text, row in zip(HOSTILE, ends):
        for cell in (row["detail"], row["data.name"], row["data.why"]):
            # nothing lost: the text, with a quote before it where a spreadsheet would start a formula
            assert cell.replace("'", "") == text.replace("'", ""), (text, cell)
            assert not cell.startswith(tuple(OWASP_TRIGGERS)) or spreadsheet.NUMBER.fullmatch(cell)
    (bias_row,) = [r for r in rows if r["kind"] == "sensor_bias"]
    assert float(bias_row["data.bias_m"]) == -0.0125  # a negative number stays a number
    assert ",-0.0125," in events.read_text() or events.read_text().rstrip().endswith(",-0.0125")


@pytest.mark.parametrize("trigger", TRIGGERS, ids=[repr(t) for t in TRIGGERS])
def test_every_trigger_of_owasp_gets_a_single_quote_before_it(trigger):
    assert spreadsheet.text(trigger + "1+1") == "'" + trigger + "1+1"
    assert spreadsheet.text("x;" + trigger + "1+1") == "x;'" + trigger + "1+1"


@pytest.mark.parametrize("value, written", [(-0.0125, -0.0125), (-3, -3), (-1e-05, -1e-05), (0.0, 0.0),
                                            (float("-inf"), "'-inf"), (float("inf"), "inf"), (None, None),
                                            (True, "true"), ("-5", "-5"), ("-5e", "'-5e"), ("- 5", "'- 5")])
def test_a_number_is_left_a_number_and_anything_else_that_starts_like_one_is_text(value, written):
    """A spreadsheet reads -0.0125 as a number; -inf or "- 5" it would parse as a formula."""
    assert spreadsheet.cell(value) == written


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("soffice") is None, reason="needs Debian's libreoffice-calc-nogui (.ci/run installs it)")
def test_libreoffice_calc_finds_no_formula_in_an_export_of_hostile_text(tmp_path):
    """The real spreadsheet: Calc opens event.csv with ',', ';' and a tab as the separator, and saves no
    formula cell; the same text written as a plain csv writer writes it (qtsd before) gives formulas."""
    log = tmp_path / "hostile.mcap"
    with Recorder(log, 0, {"config": Config().model_dump_json()}) as rec:
        for k, text in enumerate(HOSTILE):
            rec.event(float(k), "experiment_end", text, experiment_end(text, text)[1])
    assert _qtsd("export", log, "--csv", tmp_path / "csv").returncode == 0
    assert libreoffice_formulas(tmp_path / "csv" / "event.csv", tmp_path / "lo") == {",": [], ";": [], "\t": []}
    plain = tmp_path / "plain.csv"
    with open(plain, "w", newline="", encoding="utf-8") as f:
        csv.writer(f).writerows([[k, text] for k, text in enumerate(HOSTILE)])
    # the check can fail: Calc does evaluate these (asked with ',' alone, the separator this asserts on)
    assert libreoffice_formulas(plain, tmp_path / "lo", ",")[","]
