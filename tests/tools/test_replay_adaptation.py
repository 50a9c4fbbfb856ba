"""`qtsd replay` of an adapting run that is not whole: a later file of a rotated run, or a run with a file lost.

The run (tests/helpers/operator_loop.py, rotated_adapting_run) is the real runner, controller and recorder on
the simulated Table II plant with ``model.adaptation = "adopt"``, its files rotated every 200 s of plant time
by the daemon's own RotatingRecorder: an automatic adoption at 304 s, the operator's revert at 440 s (which
freezes adoption), resume at 700 s, a second automatic adoption at 744 s, a freeze at 1000 s. A replay that
begins at a later file, or crosses a gap, resumes from a record: the model in use (``model_gamma``,
``model_outlets_m2``) and the freeze (``adaptation_frozen``) come from it, and from then on the model is the
log's (docs/adaptation.md, "Replay"), so every command must come back within the replay's 1e-9 m^3/s.
"""

from __future__ import annotations

import shutil

import pytest

from helpers.operator_loop import rotated_adapting_run
from qtsd.cli.main import main
from qtsd.recording.reader import read_run
from qtsd.tools.replay import replay

CONFIGURED = [0.25, 0.25]


@pytest.fixture(scope="module")
def rotated(tmp_path_factory):
    return rotated_adapting_run(tmp_path_factory.mktemp("rotated") / "logs")


def _changes(cycles) -> list[tuple[float, list[float], bool]]:
    """(t_s, model_gamma, adaptation_frozen) of each record whose model or freeze differs from the one before."""
    out, before = [], None
    for c in cycles:
        now = (c["model_gamma"], c["adaptation_frozen"])
        if now != before:
            out.append((c["t_s"], *now))
        before = now
    return out


def test_the_records_carry_the_model_in_use_and_the_freeze_across_the_files(rotated):
    run = rotated.run
    (t0, g0, f0), (t1, g1, f1), (t2, g2, f2), (t3, g3, f3), (t4, g4, f4), (t5, g5, f5) = _changes(run.cycles)
    assert (t0, g0, f0) == (0.0, CONFIGURED, False)
    assert t1 == 304.0 and g1 != CONFIGURED and not f1  # the first fit's adoption
    assert (t2, g2, f2) == (444.0, CONFIGURED, True)  # reverted, which freezes with adopt
    assert (t3, g3, f3) == (704.0, CONFIGURED, False)  # resumed
    assert t4 == 744.0 and g4 not in (CONFIGURED, g1) and not f4  # the next fit adopts again
    assert (t5, g5, f5) == (1004.0, g4, True)  # frozen on the adopted model


@pytest.mark.parametrize("part", [2, 3, 4, 5, 6, 7])
def test_a_later_file_alone_replays_every_command_with_the_model_and_freeze_its_first_record_carries(rotated, part,
                                                                                                  capsys):
    path = rotated.files()[part - 1]
    run = read_run(path)
    assert run.cycles[0]["t_s"] == 200.0 * (part - 1) + 4.0
    report = replay(run)
    assert report.started_from_s == run.cycles[0]["t_s"]
    assert report.compared == len(run.cycles) - 1 and report.differing_cycles == 0 and report.reproduced, report
    # the replayed records carry the log's model and freeze: the adoption at 744 s (file 4) was the log's
    assert [(r["model_gamma"], r["model_outlets_m2"], r["adaptation_frozen"]) for r in report.replayed] == \
        [(c["model_gamma"], c["model_outlets_m2"], c["adaptation_frozen"]) for c in run.cycles]
    assert main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "replayed from the state recorded at" in out and "determinism check: reproduced" in out


def test_the_whole_run_replays_with_its_own_estimator_deciding_every_adoption(rotated):
    report = replay(rotated.run)
    assert report.started_from_s is None and report.gaps == [] and report.model_commands == 3
    assert report.compared == len(rotated.run.cycles) and report.reproduced, report
    # the replay's estimator adopted where the daemon's did, the same split to ~1e-8 (the levels as logged)
    assert [c["t_s"] for c in report.replayed if c["adaptation_changed"] and "adopted:" in c["adaptation_changed"]] \
        == [304.0, 744.0]


def test_a_run_with_its_first_file_and_the_resume_s_file_lost_replays_across_the_gap(rotated, tmp_path):
    """Retention deleted the first file; the file with the resume and the second adoption (604-800 s) is lost.
    After the gap the replay resumes from the record at 804 s: adopted at 744 s, not frozen, which no event it
    holds says (the last model command it has is the revert at 440 s, which froze adoption)."""
    logs = tmp_path / "logs"
    shutil.copytree(rotated.path, logs)
    files = sorted(logs.glob("run-*/qtsd-*.mcap"))
    files[0].unlink()
    files[3].unlink()
    run = read_run(logs)
    report = replay(run)
    assert report.started_from_s == 204.0
    assert [g[:2] for g in report.gaps] == [(600.0, 804.0)]
    assert report.compared == len(run.cycles) - 2 and report.differing_cycles == 0 and report.reproduced, report
    after = [r for r in report.replayed if r["t_s"] >= 804.0]
    assert after[0]["model_gamma"] not in (CONFIGURED, report.replayed[0]["model_gamma"])
    assert [(r["model_gamma"], r["adaptation_frozen"]) for r in after] == \
        [(c["model_gamma"], c["adaptation_frozen"]) for c in run.cycles if c["t_s"] >= 804.0]
