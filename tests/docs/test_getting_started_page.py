"""What docs/getting-started.md shows a new user of the dry run holds: the summary block it prints is what
`qtsd sim` prints (the dry run is seeded, so its figures are the code's, not the machine's), its offsets are a
few tenths of a millimetre, and the one figure that depends on the machine says where and when it was measured.

Issue 24: the first rows of a page that a user compares with their own terminal must be the ones they get."""

from __future__ import annotations

import re
from pathlib import Path

from qtsd.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
PAGE = (ROOT / "docs" / "getting-started.md").read_text()
NUMBER = re.compile(r"[+-]?\d[\d,]*\.?\d*")


def _shown_block() -> list[str]:
    """The indented block after "A dry run"'s measured sentence: the lines the page says `qtsd sim` prints."""
    part = PAGE.split("## A dry run", 1)[1]
    block = re.split(r"\(load average [\d.]+\):\n\n", part, maxsplit=1)[1].split("\n\n", 1)[0]
    return [ln[4:] for ln in block.splitlines()]


def _numbers(row: str) -> list[float]:
    """A segment row's figures, after its segment (0-500): setpoints, offsets, measured, ripple, IAE."""
    return [float(n.replace(",", "")) for n in NUMBER.findall(row.split(maxsplit=1)[1])]


def test_the_dry_run_the_page_shows_is_what_qtsd_sim_prints(capsys):
    """"It prints, per setpoint segment, the offset (the signed mean of the true h − r over the segment's last
    100 s), the measured offset, the ripple and the IAE of h2 and h4" - and the rows the page shows are the ones
    `qtsd sim` prints, digit for digit (the run is seeded; the wall time is the only figure of the machine)."""
    assert main(["sim"]) == 0
    printed = capsys.readouterr().out.splitlines()
    shown = _shown_block()
    assert len(shown) == 4
    timing, header, *rows = shown
    assert re.fullmatch(r"controller mpc: 375 cycles, 1500 s simulated in [\d.]+ s \([\d,]+x real time\)", timing)
    assert re.fullmatch(r"controller mpc: 375 cycles, 1500 s simulated in [\d.]+ s \([\d,]+x real time\)",
                        printed[0])
    assert header in printed
    for words in ("offset h2/h4 [mm]", "measured h2/h4 [mm]", "ripple h2/h4 [mm]", "IAE h2/h4 [mm*s]"):
        assert words in header
    for row in rows:
        segment = row.split()[0]
        got = next(ln for ln in printed if ln.split() and ln.split()[0] == segment)  # the summary's, not the safety table's
        assert row.split() == got.split(), f"the page shows {row!r}, qtsd sim prints {got!r}"


def test_the_offsets_are_a_few_tenths_of_a_millimetre_under_the_sensor_noise():
    """"The offsets are a few tenths of a millimetre, under the scenario's 0.5 mm of sensor noise" """
    from qtsd.scenario import DEFAULT_SCENARIO

    assert DEFAULT_SCENARIO.plant.sensor_noise_std_m == 0.0005
    for row in _shown_block()[2:]:
        offsets = _numbers(row)[2:4]
        assert all(abs(o) < 0.5 for o in offsets), row


def test_the_speed_figure_says_where_and_when_it_was_measured():
    """"On the 2-core sandbox on 2026-12-21 (load average 7)": the machine-dependent speed of the dry run
    (`1,729x real time`) is given with its machine, date and load, and said to depend on them."""
    assert re.search(r"On the 2-core sandbox on \d{4}-\d\d-\d\d \(load average [\d.]+\):", PAGE)
    assert "depends on the machine and its load" in re.sub(r"\s+", " ", PAGE)
