"""Reading qtsd logs: one MCAP file, or a directory of rotated files, as one run.

Shared by replay, export, plot and identify. Files are walked record by
record (qtsd.recording.logfile), which needs no summary section: a file whose writer
was killed is read up to its last complete chunk and marks the run
``truncated``, and a chunk that fails its CRC is skipped. Each span that
could not be read is a ``LostSpan`` in ``Run.losses``, with its cause. A
message that does not hold what the tools read, and anything else that is
not a qtsd log, is one ``QtsdError`` naming the file and the fault.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from qtsd.config import Config, parse_config
from qtsd.runtime.events import from_logged, problem
from qtsd.errors import ConfigError, QtsdError
from qtsd.recording.logfile import Loss, regular_file, walk
from qtsd.recording.writer import (DETAIL_TOPIC, FILE_METADATA, LOG_FORMAT, LOG_FORMAT_KEY, OPTIONAL_NONE, REPAIR_METADATA, ROWS, RUN_METADATA,
                       TOPICS, VECTORS, writer_gone)



@dataclass
class Run:
    """One run of qtsd, decoded. Times are seconds since the run started (``t_s``)."""

    metadata: dict[str, str]
    config: Config
    files: list[Path]
    truncated: bool  # a file ended without its footer (the writer was killed) or was torn
    cycles: list[dict] = field(default_factory=list)  # /qtsd/cycle, NaN where the log has null
    events: list[dict] = field(default_factory=list)  # /qtsd/event: t_s, kind, detail, data (qtsd.runtime.events)
    plant: list[dict] = field(default_factory=list)  # /qtsd/sim/plant (dry runs only)
    # Every message in log order as (topic, message): replay needs events and cycles interleaved.
    messages: list[tuple[str, dict]] = field(default_factory=list, repr=False)
    start_epoch_ns: int = 0  # wall-clock time of t_s = 0: log_time = start_epoch_ns + t_s * 1e9
    losses: list["LostSpan"] = field(default_factory=list)  # what the files do not give back, and why

    @property
    def controller(self) -> str:
        """The controller kind that ran. Rehearsal logs before the one runner named it "manual" (no
        controller ran then, and their cycles coast in a replay): the configured kind stands in."""
        kind = self.metadata.get("controller", self.config.controller.kind)
        return kind if kind in ("mpc", "lqr") else self.config.controller.kind


@dataclass
class _File:
    path: Path
    metadata: dict[str, str]
    file_metadata: dict[str, str]
    messages: list[tuple[int, str, dict]]  # (log_time_ns, topic, message)
    truncated: bool
    losses: list[Loss] = field(default_factory=list)
    headless: bool = False  # killed before its first cycle (qtsd.recording.logfile): skipped, with a note


@dataclass
class LostSpan:
    """Messages a run's files do not give back: after ``after_t_s`` and before ``before_t_s``."""

    file: Path
    kind: str  # "killed", "write_error", "corrupt", "missing_file", "summary", "headless" (a file with no cycles)
    why: str
    after_t_s: float | None  # the last message read before it (None: the file's start)
    before_t_s: float | None  # the first message read after it (None: the end of what was read)
    missing_cycles: int | None = None  # cycles that fell in it, where the cycle numbers or period tell

    def describe(self) -> str:
        if self.kind == "headless":
            return f"{self.file.name}: {self.why}; skipped"
        if self.kind == "summary":
            return (f"{self.file.name}: its index is corrupt ({self.why}); no message is lost, but a viewer "
                    "cannot seek in it: `qtsd repair` rewrites it")
        start = "from its start" if self.after_t_s is None else f"after t = {self.after_t_s:g} s"
        if self.before_t_s is None:  # nothing was read after it
            return f"{self.file.name}: nothing {start}: {self.why}"
        n = "" if self.missing_cycles is None else \
            f" ({self.missing_cycles} cycle{'' if self.missing_cycles == 1 else 's'})"
        return f"{self.file.name}: lost {start} up to t = {self.before_t_s:g} s{n}: {self.why}"


def _decode(topic: str, data: bytes, where: str) -> dict:
    try:
        message = json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise QtsdError(f"{where}: a {topic} message is not JSON: {e}") from None
    if not isinstance(message, dict):
        raise QtsdError(f"{where}: a {topic} message is not a JSON object")
    return to_record(topic, message)


def _nan_for_null(values: list) -> list:
    return [math.nan if v is None else v for v in values]


def to_record(topic: str, message: dict) -> dict:
    """A logged message of either form as the in-memory record: lists, NaN where unknown, None.

    Form 2 (qtsd.recording.writer.LOG_FORMAT): per-tank and per-pump objects, a key left out where the
    value is unknown, a field left out for None. Form 1 (qtsd 0.1.0): lists holding null.
    """
    nan = math.nan
    if topic == "/qtsd/event" and "data" in message:
        message["data"] = from_logged(message["data"])  # flows per pump as lists
    vectors = VECTORS.get(topic, {})
    form2 = isinstance(message.get("levels_m"), dict)
    for key, keys in vectors.items():
        value = message.get(key)
        if isinstance(value, dict):
            message[key] = [value.get(k, nan) for k in keys]
        elif isinstance(value, list):
            message[key] = _nan_for_null(value)
    for key, keys in ROWS.get(topic, {}).items():
        value = message.get(key)
        if isinstance(value, list):
            message[key] = [[row.get(k, nan) for k in keys] if isinstance(row, dict)
                            else _nan_for_null(row) if isinstance(row, list) else row for row in value]
    if form2 and topic == "/qtsd/cycle":
        previous = message.get("previous_flows_m3s")
        if isinstance(previous, list) and all(v != v for v in previous):
            message["previous_flows_m3s"] = None  # {}: not known, as the record had it
        for key in OPTIONAL_NONE:
            message.setdefault(key, None)
    return message


def _read_file(path: Path) -> _File:
    """Every message of one file that can be read, and a Loss for each span that cannot (qtsd.recording.logfile)."""
    walked = walk(path)
    if walked.headless:  # no cycles in it: killed before the first, or a recorder has yet to write it
        if not writer_gone(path):
            walked.losses[0].why = "no cycle in it yet: a recorder is writing it"
        return _File(path, {}, {}, [], truncated=True, losses=walked.losses, headless=True)
    channels = {cid: c[0] for cid, c in walked.channels.items()}
    metadata: dict[str, str] | None = None
    file_metadata: dict[str, str] = {}
    repaired: dict[str, str] = {}
    for name, values in walked.metadata:
        if name == RUN_METADATA:
            metadata = dict(values)
        elif name == FILE_METADATA:
            file_metadata = dict(values)
        elif name == REPAIR_METADATA:
            repaired = dict(values)
    if metadata is None:
        if walked.losses:
            raise QtsdError(f"{path}: not a readable qtsd log ({walked.losses[0].why}, "
                            f"and no '{RUN_METADATA}' metadata record before it)")
        raise QtsdError(f"{path}: not a qtsd log (no '{RUN_METADATA}' metadata record)")
    if walked.messages and not channels:
        # the chunk that declared them was lost and the file has no summary: qtsd declares its
        # channels in TOPICS order, and the mcap writer numbers them from 1
        channels = {i + 1: topic for i, topic in enumerate(TOPICS)}
    messages: list[tuple[int, str, dict]] = []
    for m in walked.messages:
        topic = channels.get(m.channel_id)
        if topic is None:
            raise QtsdError(f"{path}: a message on channel {m.channel_id}, which was never declared")
        where = f"{path}: the {topic} message at {m.log_time} ns"
        try:
            message = _decode(topic, m.data, str(path))
        except RecursionError:
            raise QtsdError(f"{where} is nested too deeply to be a qtsd message") from None
        check_message(topic, message, where)
        messages.append((m.log_time, topic, message))
    losses = list(walked.losses)
    if repaired:  # closed by `qtsd repair` or the next run: what it lost was recorded then
        try:
            recorded = json.loads(repaired.get("losses", "[]"))
            losses += [Loss(str(r["kind"]), f"{r['why']} (repaired)", _int_or_none(r.get("after_ns")),
                            _int_or_none(r.get("before_ns"))) for r in recorded]
        except (ValueError, TypeError, KeyError, RecursionError):
            raise QtsdError(f"{path}: its '{REPAIR_METADATA}' metadata is not what qtsd repair writes") from None
    return _File(path, metadata, file_metadata, messages, truncated=any(x.kind in ("killed", "write_error") for x in losses),
                 losses=losses)


def _int_or_none(text):
    try:
        return int(text)
    except (TypeError, ValueError):
        return None


MAX_MAGNITUDE = 1e6  # no quantity qtsd logs comes near, in SI units: beyond it a number is not one of ours


def _plausible(x) -> bool:
    # comparisons, not float(): an int of 400 digits is valid JSON and must not raise OverflowError
    return (type(x) is float or type(x) is int) and -MAX_MAGNITUDE <= x <= MAX_MAGNITUDE


def _numbers(v, n: int, nullable: bool) -> bool:
    if type(v) is not list or len(v) != n:
        return False
    try:  # one C call: TypeError for a string, a null or a list in it, OverflowError for a 400-digit int
        total = math.fsum(v)
    except (TypeError, OverflowError, ValueError):
        return False
    if total != total:  # a NaN in it: a null on a nullable field
        if not nullable:
            return False
        v = [x for x in v if x == x]
    return not v or (min(v) >= -MAX_MAGNITUDE and max(v) <= MAX_MAGNITUDE)


# What the tools rely on, per topic: field -> (width or None for a number, nullable, required). A log
# that breaks it was not written by qtsd, and guessing around it could make a replay lie.
_FIELDS = {
    # A cycle's vectors: form 2 can leave any of their keys out (unknown), so each may hold NaN.
    "/qtsd/cycle": {"t_s": (None, False, True), "levels_m": (4, True, True), "setpoint_m": (2, False, True),
                    "pump_flow_m3s": (2, True, False), "estimator_levels_m": (4, True, False),
                    "estimate_m": (4, True, False), "disturbance_m": (4, True, False),
                    "output_disturbance_m": (4, True, False),
                    "controller_flows_m3s": (2, True, False), "output_v": (2, True, False),
                    "raw_v": (4, True, False), "currents_a": (4, True, False)},
    "/qtsd/sim/plant": {"t_s": (None, False, True), "levels_m": (4, False, True), "flow_m3s": (2, False, True)},
    "/qtsd/event": {"t_s": (None, False, True)},
}
_STRINGS = {"/qtsd/cycle": ("mode", "qp_status"), "/qtsd/event": ("kind", "detail")}
MAX_T_S = 1e10  # 300 years: a t_s beyond it cannot be a time of a run


def _short(v) -> str:
    text = json.dumps(v, default=str)[:60] if not isinstance(v, int) or abs(v) < 10 ** 20 else "a huge integer"
    return text.replace("NaN", "null")


def check_message(topic: str, message: dict, where: str) -> None:
    """QtsdError naming the field when a message does not hold what the tools read from it."""
    for key, (width, nullable, required) in _FIELDS.get(topic, {}).items():
        if key not in message:
            if required:
                raise QtsdError(f"{where} has no {key}")
            continue
        v = message[key]
        if width is None:
            if not (type(v) in (int, float) and -MAX_T_S <= v <= MAX_T_S):
                raise QtsdError(f"{where}: {key} = {_short(v)} is not a number of seconds within ±{MAX_T_S:g}")
        elif not _numbers(v, width, nullable):
            raise QtsdError(f"{where}: {key} = {_short(v)} is not {width} "
                            f"{'numbers or nulls' if nullable else 'numbers'} within ±{MAX_MAGNITUDE:g}")
    if topic == "/qtsd/cycle" and message.get("previous_flows_m3s") is not None \
            and not _numbers(message["previous_flows_m3s"], 2, True):
        raise QtsdError(f"{where}: previous_flows_m3s = {_short(message['previous_flows_m3s'])} is not 2 numbers")
    for key in _STRINGS.get(topic, ()):
        if key in message and not isinstance(message[key], str):
            raise QtsdError(f"{where}: {key} = {_short(message[key])} is not a string")
    if topic == "/qtsd/event" and "data" in message:
        wrong = problem(message["data"])
        if wrong:
            raise QtsdError(f"{where}: the data of a {_short(message.get('kind'))} event {wrong}")


def log_files(path: str | Path) -> list[Path]:
    """The MCAP files of a log path: the file itself, or a directory's *.mcap in name (= start time) order."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".mcap" and p.is_file())
        if files:
            return files
        runs = sorted(p for p in path.glob("run-*") if p.is_dir() and any(p.glob("*.mcap")))
        if len(runs) == 1:  # the recorder's directory, with a single run in it
            return log_files(runs[0])
        if runs:
            raise QtsdError(f"{path}: holds {len(runs)} runs ({runs[0].name} ... {runs[-1].name}); "
                            "give the directory of one run")
        raise QtsdError(f"{path}: a directory with no .mcap files")
    if not path.exists():
        raise QtsdError(f"{path}: no such file or directory")
    regular_file(path)
    return [path]


def read_run(path: str | Path) -> Run:
    """Read one log file, or a directory of the rotated files of one run, as one run."""
    every = [_read_file(p) for p in log_files(path)]
    files = [f for f in every if not f.headless]  # a file killed before its first cycle: a note, nothing more
    if not files:
        why = every[0].losses[0].why if len(every) == 1 else \
            f"each of its {len(every)} files was killed before its first cycle"
        raise QtsdError(f"{path}: holds no cycles ({why})")
    runs = {f.file_metadata.get("run_start_utc", str(f.path)) for f in files}
    if len(runs) > 1:
        raise QtsdError(f"{path}: holds files of {len(runs)} runs ({', '.join(sorted(runs))}); "
                        "give one file or the directory of one run")
    first = files[0]
    for f in files:  # form 1 (qtsd 0.1.0) has no log_format; both forms decode to the same records
        if f.metadata.get(LOG_FORMAT_KEY, "1") not in ("1", LOG_FORMAT):
            raise QtsdError(f"{f.path}: log format {f.metadata[LOG_FORMAT_KEY]!r}, which this qtsd cannot read "
                            f"(it reads formats 1 to {LOG_FORMAT}): a log of a newer qtsd?")
    try:
        config = parse_config(json.loads(first.metadata["config"]), f"{first.path}: recorded configuration")
    except KeyError:
        raise QtsdError(f"{first.path}: the '{RUN_METADATA}' metadata has no 'config'") from None
    except (ValueError, RecursionError) as e:  # not JSON
        raise QtsdError(f"{first.path}: the recorded configuration is not JSON: {e}") from None
    except ConfigError as e:
        raise QtsdError(f"{e} (a log of another qtsd version?)") from None
    run = Run(metadata=first.metadata, config=config, files=[f.path for f in files],
              truncated=any(f.truncated for f in every))
    per_topic = {"/qtsd/cycle": run.cycles, "/qtsd/event": run.events, "/qtsd/sim/plant": run.plant}
    # Files are in start-time order and each is written in time order: concatenating keeps log order.
    for f in files:
        for log_time_ns, topic, message in f.messages:
            if not run.messages and isinstance(message.get("t_s"), (int, float)):
                run.start_epoch_ns = log_time_ns - int(round(message["t_s"] * 1e9))
            if topic == DETAIL_TOPIC:  # recorder.detail: back into the cycle it belongs to, as it was made
                if run.cycles and run.cycles[-1].get("t_s") == message.get("t_s"):
                    run.cycles[-1].update((k, v) for k, v in message.items() if k != "t_s")
                continue
            run.messages.append((topic, message))
            if topic in per_topic:
                per_topic[topic].append(message)
    order = {f.path: i for i, f in enumerate(every)}
    run.losses = sorted(_lost_spans(files, run) + [LostSpan(f.path, "headless", f.losses[0].why, None, None, 0)
                                                   for f in every if f.headless], key=lambda s: order[s.file])
    if loss_reporter is not None:
        for line in describe_losses(run):
            loss_reporter(line)
    return run


# The CLI sets this (to print): every tool that reads a log then says what the log lost, and why.
loss_reporter = None


def _lost_spans(files: list[_File], run: Run) -> list[LostSpan]:
    """Each file's losses on the run's time line, with the cause the next file knows and the cycles in them;
    and the files of the run that are not there (a part number skipped)."""
    import bisect

    def t(ns):
        return None if ns is None else (ns - run.start_epoch_ns) / 1e9

    cycle_t = [c["t_s"] for c in run.cycles]
    period = run.config.controller.period_s
    spans = []
    for i, f in enumerate(files):
        following = files[i + 1] if i + 1 < len(files) else None
        found = [(loss.kind, loss.why, loss.after_ns, loss.before_ns) for loss in f.losses]
        part, next_part = _int_or_none(f.file_metadata.get("part")), None
        if following is not None:
            next_part = _int_or_none(following.file_metadata.get("part"))
        if part is not None and next_part is not None and next_part > part + 1 and f.messages:
            gone = f"part {part + 1}" if next_part == part + 2 else f"parts {part + 1} to {next_part - 1}"
            found.append(("missing_file", f"{gone} of the run is not in {f.path.parent} (deleted?)",
                          f.messages[-1][0], None))
        for kind, why, after_ns, before_ns in found:
            before = t(before_ns)
            if before_ns is None and following is not None and following.messages:
                before = t(following.messages[0][0])
                first_event = next((m for _, topic, m in following.messages if topic == "/qtsd/event"), None)
                if kind == "killed" and first_event and first_event.get("kind") == "recording_resumed":
                    # the recorder abandoned this file after a write error and said so in the next one
                    kind, why = "write_error", f"the recorder abandoned it: {first_event.get('detail')}"
            span = LostSpan(f.path, kind, why, t(after_ns), before)
            if span.after_t_s is not None and span.before_t_s is not None:
                j = bisect.bisect_right(cycle_t, span.after_t_s) - 1
                k = bisect.bisect_left(cycle_t, span.before_t_s)
                if 0 <= j < len(cycle_t) and k < len(cycle_t):
                    a, b = run.cycles[j], run.cycles[k]
                    if isinstance(a.get("cycle"), int) and isinstance(b.get("cycle"), int):
                        span.missing_cycles = max(0, b["cycle"] - a["cycle"] - 1)
                    else:
                        span.missing_cycles = max(0, round((b["t_s"] - a["t_s"]) / period) - 1)
            spans.append(span)
    return spans


def describe_losses(run: Run) -> list[str]:
    """One line per span the log lost, for the tools to print before their results."""
    return [f"note: {span.describe()}" for span in run.losses]


def field_array(cycles: list[dict], key: str, width: int):
    """One field of every cycle as a (cycles x width) numpy array; NaN where a cycle lacks it or has null."""
    import numpy as np

    out = np.full((len(cycles), width), np.nan)
    for i, c in enumerate(cycles):
        v = c.get(key)
        if isinstance(v, list) and len(v) == width:
            out[i] = [np.nan if x is None else x for x in v]
    return out
