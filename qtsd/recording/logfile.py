"""An MCAP file walked record by record, keeping every chunk that can be read and naming what cannot.

The mcap library's readers give up at the first bad byte (or, without CRC
checks, read garbage on). This walker follows the MCAP specification
(github:foxglove/mcap, website/docs/spec/index.md): after the 8-byte magic,
every record is ``<opcode u8><length u64><body>``; a Chunk (op 0x06) holds
message_start_time, message_end_time, uncompressed_size, uncompressed_crc
(CRC32 of the uncompressed records, 0 = not computed), compression and the
records, which are walked the same way inside. So:

- a chunk that does not decompress, or whose CRC does not match, is skipped
  whole and reported as a ``Loss`` of kind ``corrupt``;
- a record whose opcode or length is not plausible (a flipped length byte)
  loses the walk's place: it resumes at the next chunk that reads whole;
- a file that ends inside a record without its Footer (op 0x02) and closing
  magic was left by a killed writer: kind ``killed`` (or ``write_error`` when
  the recorder recorded why, see qtsd.recording.reader);
- a killed file that ends before its first message is ``headless``: shorter
  than the magic (``0x89 M C A P 0x30 \\r \\n``, the spec's "Magic"), or cut
  inside the Header record that must follow it (``<0x01><uint64 length>``,
  then the profile and library Strings: "Header", "Header (op=0x01)"), or
  anywhere before its first message. It holds no cycles: the tools say so in
  one line and go on, and repair removes it (a SIGKILL while the recorder
  opens a file leaves one, 0 bytes long). A file being written looks the
  same until its first cycle: whoever removes or skips one asks its lock
  first (qtsd.recording.writer.writer_gone).

No file is trusted to be small: sizes come from the file and are checked
against it before anything is allocated.
"""

from __future__ import annotations

import bisect
import os
import stat
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from qtsd.errors import QtsdError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_METADATA, OP_DATA_END = 0x0C, 0x0F
KNOWN_OPS = frozenset(range(0x01, 0x10))  # 0x01..0x0F in the spec; qtsd writes no private records
FOOTER_RECORD_BYTES = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
CHUNK_FIXED_BYTES = 8 + 8 + 8 + 4  # the fields before the compression string
MAX_UNCOMPRESSED_BYTES = 1 << 26  # no chunk of a qtsd log comes near; a bigger claim is a flipped byte
_ZSTD_FIELD = b"\x04\x00\x00\x00zstd"  # how a zstd chunk's compression field looks: the resync anchor


@dataclass
class Loss:
    """Messages a file does not give back: between two log times (ns; None = the file's start / end)."""

    kind: str  # "killed", "write_error", "corrupt", "summary" (the index only: no message lost)
    why: str
    after_ns: int | None  # the last message read before the loss
    before_ns: int | None = None  # the first message read after it (filled in once known)


@dataclass
class RawMessage:
    """One MCAP message record as read from the file, not yet decoded."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


@dataclass
class WalkedFile:
    """What a walk through an MCAP file found: its schemas, channels, metadata, messages and losses."""

    path: Path
    schemas: dict[int, tuple[str, str, bytes]] = field(default_factory=dict)  # id: name, encoding, data
    channels: dict[int, tuple[str, str, int, dict]] = field(default_factory=dict)  # id: topic, enc, schema, meta
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    messages: list[RawMessage] = field(default_factory=list)
    losses: list[Loss] = field(default_factory=list)
    closed: bool = False  # it ends with a Footer and the magic: its writer finished it
    records: int = 0
    headless: bool = False  # killed before its first message: no cycles, nothing to keep (see the docstring)


class _Bad(Exception):
    """A record that cannot be parsed."""


def _string(b: bytes, i: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", b, i)
    i += 4
    if i + n > len(b):
        raise _Bad("a string runs past its record")
    return b[i:i + n].decode(), i + n


def _map(b: bytes, i: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", b, i)
    i += 4
    end = i + n
    if end > len(b):
        raise _Bad("a map runs past its record")
    out = {}
    while i < end:
        k, i = _string(b, i)
        v, i = _string(b, i)
        out[k] = v
    return out, end


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if size > MAX_UNCOMPRESSED_BYTES:
        raise _Bad(f"it claims {size} uncompressed bytes")
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        try:
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        except zstandard.ZstdError as e:
            raise _Bad(f"zstd: {e}") from None
    if compression == "lz4":
        import lz4.frame

        try:
            return lz4.frame.decompress(data)
        except RuntimeError as e:
            raise _Bad(f"lz4: {e}") from None
    raise _Bad(f"unknown compression {compression[:20]!r}")


def _chunk_records(body: bytes) -> bytes:
    """The uncompressed records of a Chunk body, checked against its size and CRC."""
    _, _, size, crc = struct.unpack_from("<QQQI", body, 0)
    compression, i = _string(body, CHUNK_FIXED_BYTES)
    (n,) = struct.unpack_from("<Q", body, i)
    i += 8
    if i + n != len(body):
        raise _Bad("its records do not fill it")
    records = _decompress(compression, body[i:i + n], size)
    if len(records) != size:
        raise _Bad(f"{len(records)} bytes uncompressed where it says {size}")
    if crc != 0 and zlib.crc32(records) != crc:
        raise _Bad("its CRC does not match")
    return records


class _Walk:
    def __init__(self, path: Path, data: bytes):
        self.f = WalkedFile(path)
        self.data = data
        self.last_ns: int | None = None

    def lose(self, kind: str, why: str) -> None:
        self.f.losses.append(Loss(kind, why, self.last_ns))

    def record(self, op: int, body: bytes, in_chunk: bool) -> None:
        f = self.f
        if op == OP_MESSAGE:
            cid, seq, log_time, publish_time = struct.unpack_from("<HIQQ", body, 0)
            f.messages.append(RawMessage(cid, seq, log_time, publish_time, body[22:]))
            self.last_ns = log_time
        elif op == OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, i = _string(body, 4)
            encoding, i = _string(body, i)
            meta, _ = _map(body, i)
            f.channels.setdefault(cid, (topic, encoding, sid, meta))
        elif op == OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", body, 0)
            name, i = _string(body, 2)
            encoding, i = _string(body, i)
            (n,) = struct.unpack_from("<I", body, i)
            f.schemas.setdefault(sid, (name, encoding, body[i + 4:i + 4 + n]))
        elif op == OP_METADATA and not in_chunk:
            name, i = _string(body, 0)
            meta, _ = _map(body, i)
            f.metadata.append((name, meta))
        elif op == OP_CHUNK and not in_chunk:
            records = _chunk_records(body)
            # a chunk's records are checked whole first: a chunk is kept or lost as one
            parsed = list(_iter_records(records, 0))
            for sub_op, start, end in parsed:
                self.record(sub_op, records[start:end], True)

    def run(self) -> WalkedFile:
        data, f = self.data, self.f
        f.closed = (len(data) >= 8 + FOOTER_RECORD_BYTES + 8 and data.endswith(MAGIC)
                    and data[-8 - FOOTER_RECORD_BYTES] == OP_FOOTER)
        pos = 8
        in_summary = False  # past Data End: what follows is the index, which repeats the data section
        while pos < len(data):
            if pos + 9 > len(data):
                break  # a torn record header
            op = data[pos]
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            end = pos + 9 + length
            if in_summary and (op not in KNOWN_OPS or end > len(data)):
                self.lose("summary", f"an unreadable summary record at byte {pos}")
                break
            if op not in KNOWN_OPS or end > len(data):
                nxt = _next_chunk(data, pos + 1)
                if nxt is None:
                    if op in KNOWN_OPS and not f.closed:
                        break  # the file ends inside this record: a torn tail, reported below
                    self.lose("corrupt", f"an unreadable record at byte {pos}")
                    break
                self.lose("corrupt", f"an unreadable record at byte {pos} (the file resumes at byte {nxt})")
                pos = nxt
                continue
            f.records += 1
            kept, last_ns = len(f.messages), self.last_ns
            try:
                self.record(op, data[pos + 9:end], False)
            except (_Bad, struct.error, UnicodeDecodeError) as e:
                del f.messages[kept:]  # a chunk is kept or lost whole
                self.last_ns = last_ns
                what = "a chunk" if op == OP_CHUNK else f"a record (op 0x{op:02x})"
                self.lose("corrupt", f"{what} at byte {pos} cannot be read: {e}")
            if op == OP_FOOTER:
                break
            in_summary = in_summary or op == OP_DATA_END
            pos = end
        if not f.closed:
            self.lose("killed", "its writer was killed (the file ends without its footer)")
        elif not any(loss.kind == "summary" for loss in f.losses):
            summary_start, _, summary_crc = struct.unpack_from("<QQI", data, len(data) - 8 - 20)
            if summary_crc and summary_start <= len(data) and \
                    zlib.crc32(data[summary_start:len(data) - 8 - 4]) != summary_crc:
                self.lose("summary", "the summary section does not match its CRC")
        return f


def _iter_records(b: bytes, pos: int):
    """(opcode, body start, body end) of every record in b; _Bad when one runs past the end."""
    while pos < len(b):
        if pos + 9 > len(b):
            raise _Bad("a torn record inside the chunk")
        op = b[pos]
        (length,) = struct.unpack_from("<Q", b, pos + 1)
        end = pos + 9 + length
        if end > len(b):
            raise _Bad("a record runs past the chunk")
        yield op, pos + 9, end
        pos = end


def _next_chunk(data: bytes, pos: int) -> int | None:
    """The offset of the next Chunk record after pos that reads whole, or None."""
    while True:
        hit = data.find(_ZSTD_FIELD, pos + 9 + CHUNK_FIXED_BYTES)
        if hit < 0:
            return None
        start = hit - CHUNK_FIXED_BYTES - 9
        pos = start + 1
        if start < 8 or data[start] != OP_CHUNK:
            continue
        (length,) = struct.unpack_from("<Q", data, start + 1)
        if start + 9 + length > len(data):
            continue
        try:
            records = _chunk_records(data[start + 9:start + 9 + length])
            list(_iter_records(records, 0))
        except (_Bad, struct.error, UnicodeDecodeError):
            continue
        return start


HEADLESS_BYTES = 1 << 16  # more than a file holds before its first message (magic, header, the run's metadata)


def headless_why(data: bytes) -> str | None:
    """Why ``data`` (a file's first bytes) holds no message because its writer was killed before the
    first, or None when it is not such a file (it has a message, it was closed, or it is not MCAP)."""
    if len(data) < len(MAGIC):  # the magic is 8 bytes: a file shorter than it was cut inside it
        if not MAGIC.startswith(data):
            return None
        if not data:
            return "empty (0 bytes): its writer was killed as it made the file; no cycles in it"
        return (f"{len(data)} bytes, cut inside the MCAP magic: its writer was killed as it began the file; "
                "no cycles in it")
    if not data.startswith(MAGIC):
        return None
    pos = len(MAGIC)
    while pos + 9 <= len(data):  # first, unpacking no chunk: a whole record other than these is not headless
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if pos + 9 + length > len(data):
            break  # torn: where the writer was killed
        if data[pos] not in (OP_HEADER, OP_METADATA):
            return None
        pos += 9 + length
    return _killed_before_first_message(_Walk(Path(), data).run(), data)


def _killed_before_first_message(f: WalkedFile, data: bytes) -> str | None:
    if len(data) > len(MAGIC) and data[len(MAGIC)] != OP_HEADER:
        return None  # the first record after the magic must be the Header: another file, or a corrupt one
    if f.closed or f.messages or [x.kind for x in f.losses] != ["killed"]:
        return None
    header_end = None
    if len(data) >= len(MAGIC) + 9:
        header_end = len(MAGIC) + 9 + struct.unpack_from("<Q", data, len(MAGIC) + 1)[0]
    if header_end is None or header_end > len(data):
        return (f"{len(data)} bytes, cut inside its MCAP header: its writer was killed as it began the file; "
                "no cycles in it")
    return f"{len(data)} bytes, no footer and no cycles: its writer was killed before its first cycle"


def read_headless(path: Path) -> str | None:
    """headless_why of the file at ``path``, reading no more than a headless file can hold."""
    try:
        with open(path, "rb") as stream:
            if os.fstat(stream.fileno()).st_size > HEADLESS_BYTES:
                return None
            data = stream.read(HEADLESS_BYTES + 1)
    except OSError:
        return None
    return None if len(data) > HEADLESS_BYTES else headless_why(data)


def regular_file(path: Path) -> None:
    """QtsdError unless path is a regular file (a FIFO or a device would block or never end)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise QtsdError(f"{path}: no such file") from None
    except OSError as e:
        raise QtsdError(f"{path}: cannot read: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise QtsdError(f"{path}: not a regular file (a log is an MCAP file or the directory of a run)")


def walk(path: str | Path) -> WalkedFile:
    """Every readable record of one MCAP file; QtsdError when it is not an MCAP file at all."""
    path = Path(path)
    regular_file(path)
    try:
        with open(path, "rb") as stream:
            data = stream.read()
    except OSError as e:
        raise QtsdError(f"{path}: cannot read: {e.strerror or e}") from None
    headless = headless_why(data) if len(data) < len(MAGIC) else None
    if not data.startswith(MAGIC) and headless is None:
        raise QtsdError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    f = WalkedFile(path) if headless else _Walk(path, data).run()
    headless = headless or _killed_before_first_message(f, data)
    if headless is not None:  # no cycles in it: nothing the tools can use, and nothing to keep
        f.headless, f.losses = True, [Loss("killed", headless, None)]
        return f
    if f.records == 0:
        raise QtsdError(f"{path}: not an MCAP file (nothing after the magic)")
    # each loss ends where the next message read begins
    times = sorted(m.log_time for m in f.messages)
    for loss in f.losses:
        if loss.after_ns is None:
            loss.before_ns = times[0] if times else None
        else:
            i = bisect.bisect_right(times, loss.after_ns)
            loss.before_ns = times[i] if i < len(times) else None
    return f


def refuse_output_on_input(output: str | Path | None, inputs, option: str) -> None:
    """QtsdError when ``output`` would overwrite an input, or land inside an input directory (a run's
    directory, whose files a later read would take for part of the run)."""
    if output is None:
        return
    out = Path(os.path.realpath(output))
    for given in inputs:
        if given is None:
            continue
        source = Path(os.path.realpath(given))
        if out == source or (out.exists() and source.exists() and os.path.samefile(out, source)):
            raise QtsdError(f"{option} {output}: that is the input {given}; give another path")
        if source.is_dir() and source in out.parents:
            raise QtsdError(f"{option} {output}: inside the input directory {given}; give a path outside it")
