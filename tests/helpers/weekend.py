"""One dry run of config/scenarios/weekend.toml (three days, 64,800 cycles, ~20-45 s), made once a test
session and shared by the tests that read it: tests/sim/test_weekend.py, tests/docs/test_safety_page.py and
tests/safety/test_gain_quiet.py. The run is seeded, so every reader sees what its own run would print."""

from __future__ import annotations

import contextlib
import functools
import io
import tempfile
from pathlib import Path

WEEKEND = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "weekend.toml"


@functools.cache
def weekend_run():
    """(what `qtsd sim weekend.toml --log L` printed, the run read back from L) - the MPC, the scenario's noise."""
    from helpers.drills import shipped_drills
    from qtsd.cli.main import main
    from qtsd.recording.reader import read_run

    # the drills' daemons wait on the wall clock for about as long as this computes: they run meanwhile
    # (tests/helpers/drills.py), and their tests later find them done
    shipped_drills()
    log = Path(tempfile.mkdtemp(prefix="qtsd-weekend-")) / "weekend.mcap"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["sim", str(WEEKEND), "--log", str(log)]) == 0
    return out.getvalue(), read_run(log)
