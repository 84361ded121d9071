"""The ArduPilot DataFlash (.bin) format: self-describing records, pure bytes in and out.

A log is a stream of records, each `0xA3 0x95 <type>` then the packed fields (little-endian,
no padding). FMT records (type 128) say each type's name, length, format characters and column
labels; UNIT and MULT give the unit and multiplier characters their meaning, and FMTU ties them
to a type's columns. So any reader (pymavlink's DFReader, MAVExplorer, UAV Log Viewer) parses a
log without this code. The layout follows ArduPilot's AP_Logger/LogStructure.h.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

HEAD = b"\xa3\x95"
FMT_TYPE = 128
# Format character -> struct code (LogStructure.h's list; the ones this project writes).
STRUCT_CODES = {"b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d",
                "q": "q", "Q": "Q", "n": "4s", "N": "16s", "Z": "64s", "M": "B"}
TEXT_LENGTH = {"n": 4, "N": 16, "Z": 64}
# Unit characters as ArduPilot's log_Units, plus the ones a ship needs that a drone does not.
UNITS = {"-": "", "?": "UNKNOWN", "A": "A", "E": "rad/s", "L": "rad/s/s", "m": "m", "n": "m/s", "o": "m/s/s",
         "O": "degC", "s": "s", "r": "rad", "v": "V", "b": "B", "#": "instance", "S": "satellites", "q": "rpm",
         "N": "N", "T": "N.m", "R": "rev/s", "z": "Hz"}
MULTIPLIERS = {"-": 0.0, "?": 1.0, "0": 1.0, "C": 1e-3, "F": 1e-6}


class LogFormatError(ValueError):
    """A declaration the format cannot carry (too long a name, an unknown character)."""


@dataclass(frozen=True)
class Column:
    label: str
    format: str  # one format character
    unit: str = "-"  # a key of UNITS
    mult: str = "-"  # a key of MULTIPLIERS


@dataclass(frozen=True)
class MessageType:
    """One record type: what ArduPilot declares as a LogStructure entry, with its doc line."""

    type_id: int
    name: str
    columns: tuple[Column, ...]
    doc: str = ""
    _struct: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        fmt = self.format
        if not 0 < self.type_id < 256 or self.type_id == FMT_TYPE and self.name != "FMT":
            raise LogFormatError(f"{self.name}: type id {self.type_id} not available")
        if not 1 <= len(self.name) <= 4 or not self.name.isascii():
            raise LogFormatError(f"{self.name!r}: names are 1-4 ASCII characters")
        if len(fmt) > 16 or len(self.labels) > 64:
            raise LogFormatError(f"{self.name}: at most 16 columns and 64 characters of labels")
        for c in self.columns:
            if c.format not in STRUCT_CODES or c.unit not in UNITS or c.mult not in MULTIPLIERS:
                raise LogFormatError(f"{self.name}.{c.label}: unknown format, unit or multiplier character")
        s = struct.Struct("<3s" + "".join(STRUCT_CODES[c] for c in fmt))
        if s.size > 255:
            raise LogFormatError(f"{self.name}: {s.size} bytes, more than a record holds (255)")
        object.__setattr__(self, "_struct", s)

    @property
    def format(self) -> str:
        return "".join(c.format for c in self.columns)

    @property
    def labels(self) -> str:
        return ",".join(c.label for c in self.columns)

    @property
    def length(self) -> int:
        return self._struct.size

    def pack(self, *values) -> bytes:
        """One record. Text fields take str or bytes (cut to their width); numbers as they are."""
        return self._struct.pack(HEAD + bytes((self.type_id,)), *values)

    def pack_text(self, *values) -> bytes:
        """As pack, encoding str values to UTF-8 first (the slow path, for events)."""
        return self.pack(*(v.encode("utf-8", "replace")[:TEXT_LENGTH.get(c.format, 64)] if isinstance(v, str) else v
                           for v, c in zip(values, self.columns)))


def _column(spec: str) -> Column:
    label, fmt, unit, mult = (spec.split(":") + ["-", "-"])[:4]
    return Column(label, fmt, unit, mult)


def message(type_id: int, name: str, spec: str, doc: str = "") -> MessageType:
    """A declaration in one line: "TimeUS:Q:s:F,X:f:m,..." (label:format[:unit[:multiplier]])."""
    return MessageType(type_id, name, tuple(_column(s) for s in spec.split(",")), doc)


# The self-description, as LogStructure.h's LOG_COMMON_STRUCTURES declares it.
FMT = message(FMT_TYPE, "FMT", "Type:B,Length:B:b,Name:n,Format:N,Columns:Z",
              "the format of a record type: its id, length, name, format characters and column labels")
UNIT = message(177, "UNIT", "TimeUS:Q:s:F,Id:b,Label:Z", "a unit character and its unit")
MULT = message(178, "MULT", "TimeUS:Q:s:F,Id:b,Mult:d", "a multiplier character and its value")
FMTU = message(179, "FMTU", "TimeUS:Q:s:F,FmtType:B,UnitIds:N,MultIds:N",
               "the unit and multiplier characters of a record type's columns")
SELF_DESCRIPTION = (FMT, UNIT, MULT, FMTU)


def header(types) -> bytes:
    """What starts every log: FMT of every type, the UNIT and MULT tables, then FMTU of each."""
    all_types = list(SELF_DESCRIPTION) + [t for t in types if t not in SELF_DESCRIPTION]
    ids = [t.type_id for t in all_types]
    if len(set(ids)) != len(ids) or len({t.name for t in all_types}) != len(all_types):
        raise LogFormatError("two record types share an id or a name")
    out = [FMT.pack(t.type_id, t.length, t.name.encode(), t.format.encode(), t.labels.encode()) for t in all_types]
    out += [UNIT.pack(0, ord(k), v.encode()) for k, v in UNITS.items()]
    out += [MULT.pack(0, ord(k), v) for k, v in MULTIPLIERS.items()]
    out += [FMTU.pack(0, t.type_id, "".join(c.unit for c in t.columns).encode(),
                      "".join(c.mult for c in t.columns).encode()) for t in all_types if t is not FMT]
    return b"".join(out)
