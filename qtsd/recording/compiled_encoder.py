"""A record's encoding (a cycle's, the simulated plant's) as straight-line code, compiled once for each set of keys.

qtsd.recording.writer's ``encode_cycle`` goes field by field: for each of a record's 38 to 46 fields a
look-up, a dispatch on the field's kind and a call, some 20 us a cycle, the largest part of recording
one. A record has the same keys, in the same order, every cycle, so the dispatch can be done once: for
each key tuple this module writes the source of one function from the table (qtsd.record.CYCLE_FIELDS),
as the standard library's dataclasses and namedtuple write their methods, and compiles it. The function
copies the record, then overwrites each vector and number with its logged form in place (a dict keeps
a key's place when its value is replaced, so the message's key order is the record's, as before) and
deletes what is left out. The simulated plant's message (qtsd.recording.writer.PLANT_FIELDS) is compiled the
same way, against ``encode_each_key``.

It takes the values of a regular cycle only: each vector of its length with every value known and
within the rounding's range, each number so. Anything else (a NaN, an infinity, a string, a field the
table does not have) raises, and the field-by-field encoder, which keeps every rule for those and says
what is wrong, encodes the record instead. Both give the same message to the byte
(tests/recording/test_compiled_encoder.py).
"""

from __future__ import annotations

from typing import Callable

from qtsd.record import Field

# round() without a call: for |y| <= 2**51, y + 1.5 * 2**52 lies where doubles are the integers, so IEEE
# 754's addition rounds y to an integer there, half to even as round() does, and taking 1.5 * 2**52 away
# again is exact. Beyond it a value has no more than a binary digit below the last place kept, so it is
# logged as it is (no level or flow comes near; round() would overflow on 1e300).
TO_INTEGER = 1.5 * 2.0 ** 52
EXACT_UP_TO = 2.0 ** 51


def scale(digits: int | None) -> float | None:
    """x to ``digits`` decimal places is round(x * scale) / scale: as round(x, digits) gives it, about ten times
    faster. 10**digits is exact in a double and IEEE 754 division rounds correctly, so n / 10**digits is the
    double nearest the decimal n * 10**-digits, which JSON prints in its shortest form (2.560577)."""
    return None if digits is None else float(10 ** digits)


def limit(scale: float | None) -> float:
    """The largest |x| whose x * scale rounds through TO_INTEGER."""
    return 0.0 if not scale else EXACT_UP_TO / scale


class Irregular(Exception):
    """A value the compiled code does not take: the field-by-field encoder takes the record."""


# What a compiled encoder may raise on a value it does not take (a wrong length, a string, an int too large).
NOT_TAKEN = (Irregular, TypeError, ValueError, OverflowError)
_SHAPES_KEPT = 64  # key tuples compiled at most, a table (a daemon has a handful; a fuzzer must not grow memory)


class CompiledEncoders:
    """The compiled encoders of one table's records (the cycle's, the plant's), one per key tuple.

    ``rows_encoder(field)``: the encoder of a list of vectors (the plan), called from the compiled code."""

    def __init__(self, fields: tuple[Field, ...], rows_encoder: Callable[[Field], Callable] | None = None):
        self._fields = {f.name: f for f in fields}
        self._rows_encoder = rows_encoder
        self._compiled: dict[tuple[tuple[str, ...], bool], Callable | None] = {}

    def for_keys(self, keys: tuple[str, ...], detail_too: bool):
        """The encoder of records with these keys, in this order: record -> (message, detail). None: the table
        does not have one of the keys, or too many shapes are compiled already (the field-by-field encoder)."""
        shape = (keys, detail_too)
        try:
            return self._compiled[shape]
        except KeyError:
            pass
        if len(self._compiled) >= _SHAPES_KEPT:
            return None
        fields = self._fields
        encoder = _compile([fields[k] for k in keys], detail_too, self._rows_encoder) \
            if all(k in fields for k in keys) else None
        self._compiled[shape] = encoder
        return encoder


def _compile(fields: list[Field], detail_too: bool, rows_encoder) -> Callable:
    names: dict[str, object] = {"Irregular": Irregular, "T": TO_INTEGER}
    lines = ["def encode(m):", "    out = m.copy()", "    detail = {}"]
    for n, f in enumerate(fields):
        key = f.name
        if f.detail and not detail_too:
            lines.append(f"    del out[{key!r}]")  # (not logged: not looked at either)
            continue
        if f.vector is None and f.rows is None and f.schema.get("type") != "number":
            lines.append(f"    if m[{key!r}] is None: del out[{key!r}]")  # logged as it is; None: left out
            continue
        into = "detail" if f.detail else "out"
        left_out = f"out[{key!r}] = {{}}" if key == "previous_flows_m3s" else f"del out[{key!r}]"
        lines += [f"    v = m[{key!r}]", "    if v is None:", f"        {left_out}", "    else:"]
        if f.detail:
            lines.append(f"        del out[{key!r}]")
        s, lim = scale(f.digits), limit(scale(f.digits))
        names[f"S{n}"], names[f"L{n}"] = s, lim
        if f.rows is not None:
            if rows_encoder is None:
                raise TypeError(f"{key} is a list of vectors, and the table has no rows encoder")
            names[f"rows{n}"] = rows_encoder(f)
            lines.append(f"        {into}[{key!r}] = rows{n}(v)")
        elif f.vector is not None:
            values = [f"v{i}" for i in range(len(f.vector))]
            lines.append(f"        {', '.join(values)}, = v")
            if s is None:  # every digit: known values as they are
                lines.append(f"        if ({' + '.join(values)}) * 0.0 != 0.0: raise Irregular")
                pairs = [f"{k!r}: {x}" for k, x in zip(f.vector, values)]
            else:  # within the limit, which no NaN and no infinity is
                lines.append(f"        if not ({' and '.join(f'-L{n} < {x} < L{n}' for x in values)}): raise Irregular")
                pairs = [f"{k!r}: (({x} * S{n} + T) - T) / S{n}" for k, x in zip(f.vector, values)]
            lines.append(f"        {into}[{key!r}] = {{{', '.join(pairs)}}}")
        elif s is None:
            lines += ["        if v - v != 0.0: raise Irregular", f"        {into}[{key!r}] = v"]
        else:
            lines += [f"        if not -L{n} < v < L{n}: raise Irregular", f"        {into}[{key!r}] = ((v * S{n} + T) - T) / S{n}"]
    lines.append("    return out, detail")
    exec(compile("\n".join(lines), f"<qtsd encoder of {len(fields)} fields>", "exec"), names)
    return names["encode"]  # type: ignore[return-value]
