"""The cycle encoder compiled for a record's keys gives, to the byte, what the field-by-field encoder gives.

encode_each_field (qtsd.recording.writer) is the encoder every log until issue 21's recorder work was
written with, and holds every rule of the log contract (docs/log.md); the compiled code
(qtsd.recording.compiled_encoder) must give the same bytes for every record, and take the regular ones
itself (else it saves nothing). The records are the in-memory records of real dry runs, taken as the
runner writes them: the paper's Table II, every sensor fault of the scenario format (NaN levels, a read
that fails, a frozen estimate) and an adapting model, with the daemon's timing fields.
"""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from qtsd.config import parse_config
from qtsd.recording import compiled_encoder
from qtsd.recording import writer
from qtsd.recording.writer import Recorder, encode, encode_cycle, encode_each_field, encode_each_key
from qtsd.scenario import DEFAULT_SCENARIO, load_scenario
from qtsd.sim.dry_run import run_scenario

SCENARIOS = "config/scenarios"


PLANT = "/qtsd/sim/plant"


def _records(tmp_path, scenario, config, topic="/qtsd/cycle") -> list[dict]:
    """Every record of ``topic`` as the runner hands it to the recorder (in memory: lists, NaN, None)."""
    seen: list[dict] = []
    write = Recorder.write

    def keep(self, topic_written, t_s, message):
        if topic_written == topic:
            seen.append(dict(message))
        write(self, topic_written, t_s, message)
    Recorder.write = keep
    try:
        run_scenario(scenario, config, None, tmp_path / "run.mcap")
    finally:
        Recorder.write = write
    return seen


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    config = parse_config({})
    table2 = _records(tmp, DEFAULT_SCENARIO, config)
    faults = _records(tmp, load_scenario(f"{SCENARIOS}/sensor-faults.toml", config), config)
    adapting = parse_config({"model": {"adaptation": "adopt"}})
    adapted = _records(tmp, load_scenario(f"{SCENARIOS}/second-mismatch.toml", adapting), adapting)
    rng = np.random.default_rng(21)
    daemon = [{**r, "start_error_s": float(rng.normal(3e-4, 5e-5)), "cycle_s": float(rng.normal(4e-3, 4e-4)),
               "overrun": False, "cycle": k, "skipped_deadlines": 0, "between_cycles_s": 0.0,
               "write_s": 2.1e-4} for k, r in enumerate(table2)]
    plant = _records(tmp, load_scenario(f"{SCENARIOS}/sensor-faults.toml", config), config, PLANT)
    return {"table2": table2, "faults": faults, "adapted": adapted, "daemon": daemon, "plant": plant}


def _both(record: dict, detail_too: bool):
    """What each encoder gives: the two messages as JSON bytes, or the error (a string in a number field is
    a TypeError of the field-by-field encoder: a bug of the caller's, not a value of the plant's)."""
    out = []
    for encoder in (encode_cycle, encode_each_field):
        try:
            message, detail = encoder(record, detail_too)
            out.append((orjson.dumps(message), orjson.dumps(detail)))
        except (ValueError, TypeError) as e:
            out.append(f"{type(e).__name__}: {e}")
    return out


@pytest.mark.parametrize("run", ["table2", "faults", "adapted", "daemon"])
@pytest.mark.parametrize("detail_too", [False, True])
def test_every_record_of_a_real_run_encodes_to_the_same_bytes(records, run, detail_too):
    taken = 0
    for record in records[run]:
        compiled, each_field = _both(record, detail_too)
        assert compiled == each_field, record["t_s"]
        encoder = writer._CYCLE_COMPILED.for_keys(tuple(record), detail_too)
        try:
            encoder(record)
            taken += 1
        except compiled_encoder.NOT_TAKEN:
            pass
    # the compiled code takes the regular cycles: all of Table II; the fault drill's NaN levels and
    # failed reads go field by field
    assert taken / len(records[run]) >= (0.5 if run == "faults" else 0.99), (taken, len(records[run]))


IRREGULAR = [math.nan, math.inf, -math.inf, 1e300, "x", None, 3, True, np.float64(0.1), np.float64(math.nan), 2 ** 80,
             10 ** 400]


@pytest.mark.parametrize("detail_too", [False, True])
def test_an_irregular_value_in_any_field_gives_what_the_field_by_field_encoder_gives(records, detail_too):
    """Each field of a regular record, one at a time, given a NaN, an infinity, a huge number, a string,
    None, an int, numpy's floats; a vector also one irregular entry, a wrong length, not a list: the same
    message or the same refusal."""
    base = records["daemon"][200]
    for key, value in base.items():
        trials = list(IRREGULAR)
        if isinstance(value, list) and value and isinstance(value[0], float):
            trials += [value[:-1], value + [0.0], "abcd", [*value[:-1], math.nan], [*value[:-1], math.inf],
                       [*value[:-1], "x"], [*value[:-1], 1e300], [np.float64(v) for v in value]]
        for trial in trials:
            record = {**base, key: trial}
            compiled, each_field = _both(record, detail_too)
            assert compiled == each_field, (key, trial)
    compiled, each_field = _both({**base, "not_in_the_table": 1.5}, detail_too)
    assert compiled == each_field and b"not_in_the_table" in compiled[0]


def _plant_both(message: dict):
    out = []
    for encoder in (encode, lambda topic, m: encode_each_key(topic, m)):
        try:
            out.append(orjson.dumps(encoder(PLANT, message)))
        except (ValueError, TypeError) as e:
            out.append(f"{type(e).__name__}: {e}")
    return out


def test_the_simulated_plants_messages_encode_to_the_same_bytes(records):
    """The plant's truth, a message a dry-run cycle: compiled for its keys as the cycle's, the same bytes as
    key by key for every message of a run with a failing pump, and for an irregular value in each field."""
    taken = 0
    for message in records["plant"]:
        compiled, each_key = _plant_both(message)
        assert compiled == each_key
        try:
            writer._PLANT_COMPILED.for_keys(tuple(message), False)(message)
            taken += 1
        except compiled_encoder.NOT_TAKEN:
            pass
    assert taken == len(records["plant"])
    base = records["plant"][100]
    for key, value in base.items():
        trials = list(IRREGULAR)
        if isinstance(value, list):
            trials += [value[:-1], [*value[:-1], math.nan], [*value[:-1], math.inf], [*value[:-1], "x"]]
        for trial in trials:
            compiled, each_key = _plant_both({**base, key: trial})
            assert compiled == each_key, (key, trial)
