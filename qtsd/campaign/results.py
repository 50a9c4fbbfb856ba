"""The results of a campaign on disk: rows appended as runs finish, then results.parquet and results.csv.

``results.jsonl`` gets one JSON line per finished run, flushed at once, so a client that is
killed loses only the runs in flight; a line cut short by the kill is dropped on resume.
``campaign.json`` holds the spec's fingerprint: the same DIR with another spec is refused.
The tables are written from the lines in a stream (``ROWS_PER_GROUP`` at a time), so that
neither the client nor the tables hold every run in memory. No cell of results.csv is one a
spreadsheet evaluates (qtsd.tools.spreadsheet): a text such as a run's error or a parameter's
value that begins with ``= + - @``, a tab or a line break gets a single quote before it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

from qtsd.campaign.spec import CampaignSpec
from qtsd.campaign.worker import RUN_FIELDS, SEGMENT_FIELDS
from qtsd.errors import QtsdError
from qtsd.tools import spreadsheet

ROWS_PER_GROUP = 4096
LINES = "results.jsonl"
MANIFEST = "campaign.json"
OWNED = (LINES, MANIFEST, "results.parquet", "results.csv", "summary.md", "runs")  # what --force removes


def columns(spec: CampaignSpec) -> list[str]:
    """Every column of the table, in order: the run, its parameters, per segment, per run."""
    n_segments = len(spec.scenario_doc.get("setpoint", [])) or 1
    seg = [f"seg{k}_{f}" for k in range(1, n_segments + 1) for f in SEGMENT_FIELDS]
    return ["run_id", "index", "seed", "status", "error", *spec.targets, *seg, *RUN_FIELDS]


def cell(value):
    """A parameter's value as a table cell: a list or a table as its JSON text."""
    return json.dumps(value) if isinstance(value, (list, dict)) else value


class ResultStore:
    """A campaign directory's results: the rows kept as runs finish, and the tables written from them."""

    def __init__(self, out: Path, spec: CampaignSpec, force: bool):
        self.out, self.spec = Path(out), spec
        self.lines_path = self.out / LINES
        self._claim(force)
        self.done = self._read_done()
        self._file = open(self.lines_path, "a", encoding="utf-8")

    def _claim(self, force: bool) -> None:
        manifest = self.out / MANIFEST
        fingerprint = self.spec.fingerprint()
        if self.out.exists() and not self.out.is_dir():
            raise QtsdError(f"--out {self.out}: not a directory")
        if self.out.is_dir() and any(self.out.iterdir()):
            if not manifest.is_file():
                raise QtsdError(f"--out {self.out}: not empty and not a campaign directory (no {MANIFEST}); "
                                "give a new or empty directory")
            try:
                old = json.loads(manifest.read_text()).get("fingerprint")
            except (OSError, ValueError, AttributeError):
                old = None
            if old != fingerprint:
                if not force:
                    raise QtsdError(f"--out {self.out}: holds a campaign of another spec (or other base files); "
                                    "give a new directory, or --force to discard its results")
            if force:
                for name in OWNED:
                    path = self.out / name
                    shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
        (self.out / "runs").mkdir(parents=True, exist_ok=True)
        manifest.write_text(json.dumps({"fingerprint": fingerprint, "spec": str(self.spec.path),
                                        "runs": self.spec.total_runs}, indent=1) + "\n")

    def _read_done(self) -> dict[str, str]:
        """run id -> status of every whole line; a torn last line (a killed client) is cut off."""
        done: dict[str, str] = {}
        if not self.lines_path.exists():
            return done
        good = 0
        with open(self.lines_path, "rb") as f:
            for line in f:
                try:
                    row = json.loads(line)
                    done[row["run_id"]] = row["status"]
                except (ValueError, KeyError, TypeError):
                    break
                if not line.endswith(b"\n"):
                    del done[row["run_id"]]
                    break
                good += len(line)
        if good != self.lines_path.stat().st_size:
            os.truncate(self.lines_path, good)
        return done

    def append(self, row: dict) -> None:
        self._file.write(json.dumps(row, allow_nan=True) + "\n")
        self._file.flush()  # in the kernel now: a killed client keeps it
        self.done[row["run_id"]] = row["status"]

    def close(self) -> None:
        self._file.close()

    def rows(self):
        """Every row, each run once (the last line for a run retried after it was lost), in run order."""
        latest: dict[str, int] = {}
        with open(self.lines_path, "rb") as f:
            offset = 0
            for line in f:
                latest[json.loads(line)["run_id"]] = offset
                offset += len(line)
        with open(self.lines_path, "rb") as f:
            for _run, offset in sorted(latest.items()):
                f.seek(offset)
                yield json.loads(f.readline())

    def write_tables(self) -> tuple[Path, Path]:
        """results.parquet and results.csv from the lines, in groups of ROWS_PER_GROUP rows."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        names = columns(self.spec)
        types = self._column_types(names)
        schema = pa.schema([(n, types[n]) for n in names])
        parquet, table_csv = self.out / "results.parquet", self.out / "results.csv"
        with pq.ParquetWriter(parquet, schema) as writer, open(table_csv, "w", newline="") as f:
            out = spreadsheet.writer(f)
            out.writerow([spreadsheet.text(n) for n in names])
            group = []
            for row in self.rows():
                group.append([row.get(n) for n in names])
                out.writerow([_csv_cell(row.get(n)) for n in names])
                if len(group) == ROWS_PER_GROUP:
                    writer.write_table(_table(group, names, schema))
                    group = []
            if group:
                writer.write_table(_table(group, names, schema))
        return parquet, table_csv

    def _column_types(self, names):
        """Each column's type from every value it has: bool, int64, float64 (NaN for none), or text."""
        import pyarrow as pa

        seen = {n: set() for n in names}
        for row in self.rows():
            for n in names:
                v = row.get(n)
                if v is not None:
                    seen[n].add(bool if isinstance(v, bool) else int if isinstance(v, int)
                                else float if isinstance(v, float) else str)
        types = {}
        for n, kinds in seen.items():
            if kinds == {bool}:
                types[n] = pa.bool_()
            elif kinds == {int}:
                types[n] = pa.int64()
            elif kinds and kinds <= {int, float}:
                types[n] = pa.float64()
            elif not kinds and (n.endswith("_m") or n.endswith("_s") or n.endswith("_m3s")):
                types[n] = pa.float64()
            else:
                types[n] = pa.string()
        return types


def _table(group, names, schema):
    import pyarrow as pa

    cols = list(zip(*group))
    arrays = []
    for name, values in zip(names, cols):
        t = schema.field(name).type
        if t == pa.string():
            values = [None if v is None else (v if isinstance(v, str) else json.dumps(v)) for v in values]
        elif t == pa.float64():
            values = [math.nan if v is None else float(v) for v in values]
        arrays.append(pa.array(values, type=t))
    return pa.Table.from_arrays(arrays, schema=schema)


def _csv_cell(v):
    # a float as its repr, exact: the CSV reads back to the same doubles as the parquet file
    return spreadsheet.cell(cell(v))
