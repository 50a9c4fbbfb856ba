"""The ADAM-4000 ASCII protocol as both ends use it: framing, checksums, engineering-unit numbers.

A frame is ASCII ending in CR. With checksums on, two upper-case hex digits
before the CR carry the sum of every preceding character modulo 256, in the
commands and in the replies. Analog values are engineering units in the
fixed format +dd.ddd (mA for the ADAM-4017+ 4-20 mA range, V for the
ADAM-4024 voltage outputs). An ADAM-4017+ channel beyond its range reads
+999999, below it -000000 (the 4017+ command set table, #AAN and #AA rows:
ADAM 4000 Series User's Manual, p. 4-16 of the edition at
https://www.easymanua.ls/advantech/adam-4000-series/manual?p=100).
"""

from __future__ import annotations

import math
import re

CR = b"\r"
VALUE_RE = re.compile(r"[+-]\d\d\.\d\d\d")
VALUE_LEN = 7
OVER_RANGE, UNDER_RANGE = "+999999", "-000000"


def checksum(body: str) -> str:
    return f"{sum(body.encode('ascii')) & 0xFF:02X}"


def frame(body: str, with_checksum: bool) -> bytes:
    """The bytes on the wire for one command or reply."""
    return (body + (checksum(body) if with_checksum else "")).encode("ascii") + CR


def unframe(raw: bytes, with_checksum: bool) -> str | None:
    """The body of one received frame (without CR), or None if it is not ASCII or its checksum is wrong."""
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        return None
    if text.endswith("\r"):
        text = text[:-1]
    if not text or any(not (32 <= ord(c) < 127) for c in text):
        return None
    if with_checksum:
        if len(text) < 3 or text[-2:] != checksum(text[:-2]):
            return None
        text = text[:-2]
    return text


def format_value(x: float) -> str:
    """+dd.ddd, the engineering-unit format; values beyond +-99.999 are held there."""
    x = min(max(float(x), -99.999), 99.999)
    return f"{x:+07.3f}"


def parse_values(text: str, count: int) -> list[float] | None:
    """``count`` +dd.ddd numbers run together, or None if the text is not exactly that."""
    if len(text) != count * VALUE_LEN:
        return None
    parts = [text[i:i + VALUE_LEN] for i in range(0, len(text), VALUE_LEN)]
    if not all(VALUE_RE.fullmatch(p) for p in parts):
        return None
    return [float(p) for p in parts]


def parse_readings(text: str, count: int) -> list[float] | None:
    """Like ``parse_values`` for an input module's readings: over range is +inf, under range -inf."""
    if len(text) != count * VALUE_LEN:
        return None
    out = []
    for i in range(0, len(text), VALUE_LEN):
        part = text[i:i + VALUE_LEN]
        if part == OVER_RANGE:
            out.append(math.inf)
        elif part == UNDER_RANGE:
            out.append(-math.inf)
        elif VALUE_RE.fullmatch(part):
            out.append(float(part))
        else:
            return None
    return out
