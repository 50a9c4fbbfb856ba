"""A dry run that logs nothing and is read only for its summary (a campaign's run): its cycles assemble
only the record's SUMMARY_FIELDS, each with the value the whole record gives it, so the summary and a
campaign's row are the same as those of a run that assembles every field.

On the shipped sensor-faults scenario: a channel open, one stuck, a pump failed, a DAQ read failed
(cycles without a controller step, the record's other branch) and a bias, with sensor noise.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from qtsd.config import Config
from qtsd.runtime.cycle import SUMMARY_FIELDS
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

ROOT = Path(__file__).resolve().parents[2]


def _run(summary_only: bool):
    records = []
    scenario = load_scenario(ROOT / "config" / "scenarios" / "sensor-faults.toml")
    summary = run_scenario(scenario, Config(), observers=(lambda r, t, record, truth: records.append(record),),
                           summary_only=summary_only)
    return summary, records


def _same(a, b) -> bool:
    """Equal, NaN equal to NaN (a failed read's levels), numpy arrays by their elements."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True)
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (a != a and b != b)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def test_a_summary_only_run_records_the_summarys_fields_as_the_whole_record_has_them_and_the_same_summary():
    whole_summary, whole = _run(False)
    lean_summary, lean = _run(True)
    assert len(whole) == len(lean) == whole_summary.cycles
    failed_reads = [r for r in whole if r["qp_status"] == "not_run"]
    assert failed_reads, "the scenario's DAQ error gives cycles without a step"
    for full, part in zip(whole, lean):
        assert set(part) <= set(SUMMARY_FIELDS)
        assert all(_same(part[k], full[k]) for k in part), {k: (part[k], full.get(k)) for k in part}
        # every summary field the whole record has is there (a step's fields only with a step)
        assert set(SUMMARY_FIELDS) & set(full) == set(part)
    for field in dataclasses.fields(whole_summary):
        if field.name != "wall_s":
            assert _same(getattr(lean_summary, field.name), getattr(whole_summary, field.name)), field.name


def test_a_logged_run_cannot_be_summary_only(tmp_path):
    scenario = load_scenario(ROOT / "config" / "scenarios" / "sensor-faults.toml")
    with pytest.raises(ValueError, match="whole record"):
        run_scenario(scenario, Config(), log_path=tmp_path / "run.mcap", summary_only=True)


def test_a_run_without_a_log_or_an_observer_assembles_the_summarys_fields_only_with_the_same_summary(monkeypatch):
    """Nothing but the summary reads such a run's records (``qtsd dry-run`` without --log, a bench): its cycles
    assemble the summary's fields only, and the summary is that of a run that assembles every field."""
    from qtsd.runtime import cycle

    scenario = load_scenario(ROOT / "config" / "scenarios" / "sensor-faults.toml")
    whole = run_scenario(scenario, Config(), summary_only=False)
    made = {"whole": 0, "summary": 0}
    for name, key in (("_summary_record", "summary"), ("_record", "whole")):
        real = getattr(cycle.ControlCycle, name)

        def counted(self, *args, real=real, key=key):
            made[key] += 1
            return real(self, *args)
        monkeypatch.setattr(cycle.ControlCycle, name, counted)
    lean = run_scenario(scenario, Config())
    assert made["summary"] == lean.cycles and made["whole"] == lean.cycles  # _record hands over to the summary's
    for field in dataclasses.fields(whole):
        if field.name != "wall_s":
            assert _same(getattr(lean, field.name), getattr(whole, field.name)), field.name
    made.update(whole=0, summary=0)
    run_scenario(scenario, Config(), observers=(lambda *a: None,))  # an observer may read any field: the whole record
    assert made["summary"] == 0 and made["whole"] == lean.cycles


@pytest.mark.parametrize("kind, model", [("lqr", {}), ("mpc", {"linearisation": "target"}),
                                         ("mpc", {"adaptation": "adopt", "adaptation_period_s": 60.0})])
def test_the_default_summary_is_the_whole_records_for_every_controller_and_model(kind, model):
    """The default (no log, no observer: summary fields only) gives the summary of a run that assembles every
    field, for the LQR (no QP, no plan), a re-linearising MPC and one that adopts a split (Table II's mismatch,
    whose setpoint steps re-linearise and whose plant's split differs from the model's)."""
    from qtsd.config import parse_config

    scenario = load_scenario(ROOT / "config" / "scenarios" / "paper-table2.toml")
    config = parse_config({"model": model})
    whole = run_scenario(scenario, config, kind, summary_only=False)
    lean = run_scenario(scenario, config, kind)
    for field in dataclasses.fields(whole):
        if field.name != "wall_s":
            assert _same(getattr(lean, field.name), getattr(whole, field.name)), field.name
