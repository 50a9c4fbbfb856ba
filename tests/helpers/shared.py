"""The test's side of tests/helpers/shared.h: build a double with gcc, map the region it shares."""

from __future__ import annotations

import ctypes
import mmap
import subprocess
from pathlib import Path

HERE = Path(__file__).parent


class Shared(ctypes.Structure):
    _fields_ = [
        ("description", ctypes.c_int32 * 64),
        ("ai_v", ctypes.c_double * 16),
        ("ao_v", ctypes.c_double * 8),
        ("ao_raw", ctypes.c_uint32 * 8),
        ("ai_range", ctypes.c_int32 * 16),
        ("ao_range", ctypes.c_int32 * 8),
        ("ai_reads", ctypes.c_int32),
        ("ao_writes", ctypes.c_int32),
        ("io_calls", ctypes.c_int32),
        ("fail_at_io", ctypes.c_int32),
        ("fail_count", ctypes.c_int32),
        ("fail_code", ctypes.c_uint32),
        ("vanished", ctypes.c_int32),
        ("opens", ctypes.c_int32),
        ("closes", ctypes.c_int32),
        ("do_writes", ctypes.c_int32),
        ("do_ports", ctypes.c_uint8 * 4),
    ]


def build_double(source: str, out_dir: Path, soname: str, defines=()) -> Path:
    """Compile SOURCE (a C file of tests/helpers/) into OUT_DIR/SONAME (a shared library), with -D for each of DEFINES."""
    out = Path(out_dir) / soname
    subprocess.run(
        ["gcc", "-shared", "-fPIC", "-O1", "-Wall", "-Werror", *(f"-D{d}" for d in defines), "-o", str(out),
         str(HERE / source), "-lm"],
        check=True, capture_output=True, text=True,
    )
    return out


class Region:
    """A file of sizeof(qtsd_shared) bytes, mapped: the test writes volts and faults, reads writes."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.write_bytes(b"\0" * ctypes.sizeof(Shared))
        self._file = open(self.path, "r+b")
        self._map = mmap.mmap(self._file.fileno(), ctypes.sizeof(Shared))
        self.s = Shared.from_buffer(self._map)
        for i in range(16):
            self.s.ai_range[i] = -1
        for i in range(8):
            self.s.ao_range[i] = -1

    def set_description(self, text: str) -> None:
        codes = [ord(c) for c in text][:63] + [0]
        for i in range(64):
            self.s.description[i] = codes[i] if i < len(codes) else 0

    def serve(self, channels, volts) -> None:
        for ch, v in zip(channels, volts):
            self.s.ai_v[ch] = v

    def fail(self, at_io: int, count: int = 1, code: int = 0) -> None:
        """Make io calls at_io .. at_io+count-1 (counted from now) fail with code."""
        self.s.fail_at_io = self.s.io_calls + at_io
        self.s.fail_count = count
        self.s.fail_code = code
