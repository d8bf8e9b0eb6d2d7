"""Numeric fields of ROS messages by dotted path, read from the serialized bytes with numpy.

A field path names a value in a message: ``pose.position.x``, ``position[3]`` (a JointState's
fourth joint), ``data[0:3]``, ``pose.position`` (every number below it, in message order);
an index may also pick one element of an array of messages (``poses[0].position.x``), a
slice only the last part. ``check_fields`` checks paths against the message type (a
ValueError lists the type's fields); ``extract`` returns an (N, D) float64 array for N raw
messages of one connection. When every message of a connection has the same byte layout
(lengths of its strings and sequences alike, as a robot's state messages do), each field is
one strided numpy view over the concatenated bytes; otherwise, or if those values disagree
with rosbags' own deserializer on the first and the last message, every message is
deserialized. Uses only numpy and the typestore rosbags gives (no rosbags import here).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

BASE, NAME, ARRAY, SEQUENCE = 1, 2, 3, 4  # rosbags.interfaces.Nodetype
NUMERIC = {"bool": "u1", "byte": "u1", "char": "u1", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
           "int32": "i4", "uint32": "u4", "int64": "i8", "uint64": "u8", "float32": "f4", "float64": "f8"}
_PART = re.compile(r"^([A-Za-z_]\w*)(?:\[(-?\d*)(?:(:)(-?\d*))?\])?$")


class Unsupported(Exception):
    """The byte layout cannot be read with numpy (the caller deserializes instead)."""


def parse_path(path: str) -> list[tuple[str, object]]:
    """[(name, None | int | slice)] of a dotted field path; a ValueError for a malformed one."""
    parts = []
    for i, text in enumerate(str(path).split(".")):
        m = _PART.match(text.strip())
        if not m or (m.group(3) is None and m.group(2) == "" and "[" in text):
            raise ValueError(f"malformed field path {path!r}: use names joined by '.', each optionally "
                             "indexed as name[3] or (last) sliced as name[0:3]")
        name, start, colon, stop = m.groups()
        if colon:
            if i != len(str(path).split(".")) - 1:
                raise ValueError(f"field path {path!r}: only its last part may be sliced")
            index = slice(int(start) if start else None, int(stop) if stop else None)
        else:
            index = None if start is None else int(start)
        parts.append((name, index))
    return parts


def _fields_of(typestore, msgtype: str) -> list:
    """[(name, desc)] of a message type, from the typestore's definitions (no deserializer compiled)."""
    return typestore.fielddefs[msgtype][1]


def _type_name(desc) -> str:
    kind, rest = desc
    if kind == BASE:
        return rest[0]
    if kind == NAME:
        return rest
    return f"{_type_name(rest[0])}[{rest[1] if kind == ARRAY else ''}]"


def describe_fields(msgtype: str, typestore, prefix: str = "") -> list[str]:
    """'path: type' of every field of a message type, nested messages expanded."""
    out = []
    for name, desc in _fields_of(typestore, msgtype):
        if desc[0] == NAME:
            out += describe_fields(desc[1], typestore, f"{prefix}{name}.")
        else:
            out.append(f"{prefix}{name}: {_type_name(desc)}")
    return out


def check_fields(fields, msgtype: str, typestore, where: str) -> None:
    """Raises ValueError, listing the type's fields, for a path that names no numeric field."""
    for path in fields:
        desc = (NAME, msgtype)
        for name, index in parse_path(path):
            problem = None
            if desc[0] != NAME:
                problem = f"{_type_name(desc)} has no field {name!r}"
            else:
                found = dict(_fields_of(typestore, desc[1])).get(name)
                if found is None:
                    problem = f"no field {name!r}"
                elif index is not None and found[0] not in (ARRAY, SEQUENCE):
                    problem = f"{name!r} is a {_type_name(found)}, not an array to index"
                desc = found
                if found is not None and index is not None and found[0] in (ARRAY, SEQUENCE) and not isinstance(index, slice):
                    desc = found[1][0]
            if problem:
                listing = "\n  ".join(describe_fields(msgtype, typestore))
                raise ValueError(f"{where}: field {path!r}: {problem} in {msgtype}; its fields are:\n  {listing}")
        if not _has_numbers(desc, typestore):
            raise ValueError(f"{where}: field {path!r} is a {_type_name(desc)}, not numeric")


def _has_numbers(desc, typestore) -> bool:
    if desc[0] == BASE:
        return desc[1][0] in NUMERIC
    if desc[0] == NAME:
        return any(_has_numbers(d, typestore) for _, d in _fields_of(typestore, desc[1]))
    return _has_numbers(desc[1][0], typestore)


# ----------------------------------------------------------------------------- byte layout


class _Layout:
    """Where every number of one serialized message lies: {path: [(offset, dtype), ...]}."""

    def __init__(self, raw, msgtype: str, typestore, cdr: bool):
        self.raw, self.typestore, self.cdr = raw, typestore, cdr
        self.order = "<" if not cdr or raw[1] == 1 else ">"
        self.pos = 4 if cdr else 0
        self.columns: dict[str, list[tuple[int, str]]] = {}
        self.prefixes: list[int] = list(range(4)) if cdr else []
        self._message(msgtype, "")
        if self.pos > len(raw):
            raise Unsupported("layout runs past the message")

    def _align(self, size: int) -> None:
        if self.cdr:
            self.pos = 4 + -(-(self.pos - 4) // size) * size

    def _count(self) -> int:
        self._align(4)
        self.prefixes += range(self.pos, self.pos + 4)
        n = int(np.frombuffer(self.raw, self.order + "u4", 1, self.pos)[0])
        self.pos += 4
        return n

    def _message(self, msgtype: str, prefix: str) -> None:
        for name, desc in _fields_of(self.typestore, msgtype):
            self._field(desc, prefix + name)

    def _field(self, desc, path: str) -> None:
        kind, rest = desc
        if kind == NAME:
            self._message(rest, path + ".")
        elif kind == BASE and rest[0] == "string":
            length = self._count()
            self.pos += length
        elif kind == BASE:
            if rest[0] not in NUMERIC:
                raise Unsupported(rest[0])
            size = int(NUMERIC[rest[0]][1])
            self._align(size)
            self.columns[path] = [(self.pos, self.order + NUMERIC[rest[0]])]
            self.pos += size
        else:
            n = rest[1] if kind == ARRAY else self._count()
            element = rest[0]
            if element[0] == BASE and element[1][0] in NUMERIC:
                size = int(NUMERIC[element[1][0]][1])
                if n:
                    self._align(size)
                self.columns[path] = [(self.pos + i * size, self.order + NUMERIC[element[1][0]]) for i in range(n)]
                self.pos += n * size
            else:
                for i in range(n):
                    self._field(element, f"{path}[{i}]")

    def select(self, path: str) -> list[tuple[int, str]]:
        """The (offset, dtype) columns of a field path (checked with ``check_fields``)."""
        parts = parse_path(path)
        last_name, last_index = parts[-1]
        base = ".".join(n if i is None else f"{n}[{i}]" for n, i in parts[:-1])
        base = f"{base}.{last_name}" if base else last_name
        if isinstance(last_index, int):
            element = f"{base}[{last_index if last_index >= 0 else self._length(base) + last_index}]"
            if not any(k == element or k.startswith(element + ".") for k in self.columns):
                columns = self.columns.get(base, [])
                return [columns[last_index]] if -len(columns) <= last_index < len(columns) else _missing(path)
            base, last_index = element, None
        if isinstance(last_index, slice) and any(k.startswith(base + "[") for k in self.columns):
            raise Unsupported(f"{path}: a slice of messages")
        columns = [c for k, cols in self.columns.items() if k == base or k.startswith((base + ".", base + "["))
                   for c in cols]
        return columns[last_index] if isinstance(last_index, slice) else columns

    def _length(self, base: str) -> int:
        return len({k[len(base) + 1:].split("]")[0] for k in self.columns if k.startswith(base + "[")})


def _missing(path: str):
    raise Unsupported(f"{path} out of range")


def _from_message(message, path: str) -> np.ndarray:
    value = message
    for name, index in parse_path(path):
        value = getattr(value, name)
        if index is not None:
            value = value[index]
    return _numbers(value)


def _numbers(value) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value.astype(np.float64).reshape(-1)
    if isinstance(value, (bool, int, float, np.number)):
        return np.array([value], dtype=np.float64)
    if isinstance(value, (list, tuple)):
        parts = [_numbers(v) for v in value]
        return np.concatenate(parts) if parts else np.zeros(0)
    if isinstance(value, str):
        return np.zeros(0)
    fields = [f.name for f in dataclasses.fields(value)] if dataclasses.is_dataclass(value) else []
    parts = [_numbers(getattr(value, f)) for f in fields if not f.startswith("__")]
    return np.concatenate(parts) if parts else np.zeros(0)


def deserialized_values(raws, fields, msgtype: str, deserialize) -> np.ndarray:
    """(N, D) values of the fields, deserializing every message (the general path)."""
    rows = [np.concatenate([_from_message(deserialize(raw, msgtype), f) for f in fields]) for raw in raws]
    if len({len(r) for r in rows}) > 1:
        raise ValueError(f"the fields {list(fields)} give vectors of different lengths across messages "
                         f"({sorted({len(r) for r in rows})}): pick fixed indices, e.g. position[0:7]")
    return np.stack(rows)


def extract(raws, fields, msgtype: str, typestore, deserialize, cdr: bool) -> np.ndarray:
    """(N, D) float64 values of the fields in N serialized messages (module docstring).

    typestore: rosbags' typestore of the message's definition; deserialize(raw, msgtype): its
    deserializer (CDR for ROS 2, ROS 1 otherwise, as cdr says)."""
    raws = list(raws)
    try:
        layout = _Layout(raws[0], msgtype, typestore, cdr)
        columns = [c for f in fields for c in layout.select(f)]
    except (Unsupported, IndexError, ValueError):
        return deserialized_values(raws, fields, msgtype, deserialize)
    width = len(raws[0])
    if any(len(r) != width for r in raws) or not columns:
        return deserialized_values(raws, fields, msgtype, deserialize)
    buffer = np.frombuffer(b"".join(raws), np.uint8)
    table = buffer.reshape(len(raws), width)
    prefixes = np.asarray(layout.prefixes, dtype=np.int64)
    if prefixes.size and np.any(table[:, prefixes] != table[0, prefixes]):
        return deserialized_values(raws, fields, msgtype, deserialize)
    values = np.empty((len(raws), len(columns)), dtype=np.float64)
    for j, (offset, dtype) in enumerate(columns):
        values[:, j] = np.ndarray((len(raws),), dtype=dtype, buffer=buffer, offset=offset, strides=(width,))
    for i in {0, len(raws) - 1}:  # the byte layout agrees with rosbags' deserializer, or it is not used
        expected = np.concatenate([_from_message(deserialize(raws[i], msgtype), f) for f in fields])
        if expected.shape != values[i].shape or not np.array_equal(expected, values[i], equal_nan=True):
            return deserialized_values(raws, fields, msgtype, deserialize)
    return values
