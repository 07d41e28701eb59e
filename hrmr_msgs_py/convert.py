"""numpy <-> hrmr_msgs conversion, with validation in both directions.

One table-driven converter serves every message type: it walks the fields the generated
message class declares, so a field added to a `.msg` file is converted without new code.
Plain data is a dict: scalars as Python numbers, arrays as numpy arrays, flat matrices of
the `.msg` files as 2-D arrays (their column counts are in `MATRIX_COLUMNS`), a nested
message as a nested dict, and `std_msgs/Header` as the integer `stamp_ns` (simulation time
in nanoseconds, so the round trip is exact).

Arrays cross with one buffer copy (`array.array` <-> `np.frombuffer`), never element by
element.  Everything a robot or the simulator receives goes through `from_msg`, which raises
`MessageError` for wrong sizes and non-finite numbers, so a bad message is dropped and
counted instead of corrupting a rollout.
"""

from __future__ import annotations

import array
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

FRAME_ID = "world"
NS_PER_S = 1_000_000_000

# (message type, field) -> number of columns of the flat row-major matrix it holds.
MATRIX_COLUMNS: dict[tuple[str, str], int] = {
    ("Observation", "robot_states"): 6,
    ("Observation", "obstacle_states"): 5,
    ("Observation", "target_positions"): 2,
    ("WorldState", "robot_states"): 6,
    ("WorldState", "obstacle_states"): 5,
    ("WorldState", "target_positions"): 2,
}

# Per message type: groups of fields that must have the same number of rows.
ROW_GROUPS: dict[str, tuple[tuple[str, ...], ...]] = {
    "Observation": (
        ("robot_ids", "robot_states", "robot_status", "robot_intents"),
        ("obstacle_ids", "obstacle_states"),
        ("target_positions", "target_claimed_by"),
    ),
    "WorldState": (
        ("robot_ids", "robot_states", "robot_claimed_target", "robot_status"),
        ("obstacle_ids", "obstacle_states", "obstacle_static"),
        ("target_positions", "target_claimed_by"),
    ),
    "CommMessage": (("query", "key", "value"),),
    "EpisodeResult": (("robot_ids", "arrival_times"),),
}

_INT_RANGES: dict[str, tuple[int, int]] = {
    "uint8": (0, 2**8 - 1),
    "uint16": (0, 2**16 - 1),
    "uint32": (0, 2**32 - 1),
    "uint64": (0, 2**64 - 1),
    "int8": (-(2**7), 2**7 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "int64": (-(2**63), 2**63 - 1),
}
_NUMPY_DTYPES: dict[str, str] = {
    "double": "<f8",
    "float": "<f4",
    "uint8": "u1",
    "uint16": "<u2",
    "uint32": "<u4",
    "uint64": "<u8",
    "int8": "i1",
    "int16": "<i2",
    "int32": "<i4",
    "int64": "<i8",
    "boolean": "?",
}
# array.array typecodes with the sizes of the numpy dtypes above (Linux x86_64 / aarch64).
_ARRAY_TYPECODES: dict[str, str] = {
    "double": "d",
    "float": "f",
    "uint8": "B",
    "uint16": "H",
    "uint32": "I",
    "uint64": "Q",
    "int8": "b",
    "int16": "h",
    "int32": "i",
    "int64": "q",
}


class MessageError(ValueError):
    """A message, or data meant for one, that does not fit its type: says which field and why."""


def _type_name(msg_or_class: Any) -> str:
    cls = msg_or_class if isinstance(msg_or_class, type) else type(msg_or_class)
    return cls.__name__


def _split_type(field_type: str) -> tuple[str, str, int | None]:
    """'sequence<double>' -> ('sequence', 'double', None); 'double[2]' -> ('array', 'double', 2)."""
    if field_type.startswith("sequence<"):
        inner = field_type[len("sequence<") : -1]
        return "sequence", inner.split(",")[0], None
    if field_type.endswith("]"):
        base, size = field_type[:-1].split("[")
        return "array", base, int(size)
    return "scalar", field_type, None


def message_class(type_name: str) -> type:
    """The generated class of 'pkg/Type' or 'pkg/msg/Type' (field types, graph type names)."""
    parts = type_name.split("/")
    package, name = parts[0], parts[-1]
    module = __import__(f"{package}.msg", fromlist=[name])
    return getattr(module, name)


def _check_finite(where: str, values: np.ndarray) -> None:
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values.ravel()))[0])
        raise MessageError(f"{where}: non-finite value {values.ravel()[bad]!r} at index {bad}")


def _check_int_range(where: str, base: str, values: np.ndarray) -> None:
    low, high = _INT_RANGES[base]
    if values.size and (values.min() < low or values.max() > high):
        raise MessageError(f"{where}: values must lie in [{low}, {high}] for {base}")


def _as_array(where: str, base: str, value: Any) -> np.ndarray:
    try:
        values = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise MessageError(f"{where}: not an array of {base}: {err}") from None
    if base == "boolean":
        if values.dtype.kind not in "bui" or (values.size and not np.isin(values, (0, 1)).all()):
            raise MessageError(f"{where}: expected booleans, got dtype {values.dtype}")
        return values.astype(bool)
    if base in _INT_RANGES:
        whole = values.dtype.kind in "bui" or (
            values.dtype.kind == "f" and np.array_equal(values, np.round(values))
        )
        if values.size and not whole:
            raise MessageError(f"{where}: expected integers ({base}), got dtype {values.dtype}")
        _check_int_range(where, base, values)
        return values.astype(_NUMPY_DTYPES[base])
    if values.size and values.dtype.kind not in "biuf":
        raise MessageError(f"{where}: expected numbers ({base}), got dtype {values.dtype}")
    values = values.astype(_NUMPY_DTYPES[base])
    _check_finite(where, values)
    return values


def _scalar_to_msg(where: str, base: str, value: Any) -> Any:
    if base == "string":
        if not isinstance(value, str):
            raise MessageError(f"{where}: expected a string, got {type(value).__name__}")
        return value
    if base == "boolean":
        if not isinstance(value, bool | np.bool_) and value not in (0, 1):
            raise MessageError(f"{where}: expected a bool, got {value!r}")
        return bool(value)
    if base in _INT_RANGES:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise MessageError(f"{where}: expected an integer ({base}), got {value!r}")
        low, high = _INT_RANGES[base]
        if not low <= int(value) <= high:
            raise MessageError(f"{where}: {value} out of range [{low}, {high}] for {base}")
        return int(value)
    if not isinstance(value, int | float | np.integer | np.floating) or isinstance(value, bool):
        raise MessageError(f"{where}: expected a number ({base}), got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise MessageError(f"{where}: non-finite value {value!r}")
    if base == "float":
        value = float(np.float32(value))
    return value


def _check_rows(type_name: str, rows: Mapping[str, int]) -> None:
    for group in ROW_GROUPS.get(type_name, ()):
        counts = {name: rows[name] for name in group if name in rows}
        if len(set(counts.values())) > 1:
            sizes = ", ".join(f"{name}={count}" for name, count in counts.items())
            raise MessageError(f"{type_name}: these fields must have the same length: {sizes}")


AUTH_TYPE = "hrmr_msgs/Auth"
"""the one optional field type: `to_msg` leaves it empty, the signer fills it"""


def to_msg(msg_class: type, data: Mapping[str, Any]) -> Any:
    """Build a message of `msg_class` from plain data; every field of the type is required
    except an `Auth` (the signature block, filled in by the signer)."""
    type_name = _type_name(msg_class)
    fields = msg_class.get_fields_and_field_types()
    unknown = set(data) - set(fields) - {"stamp_ns"}
    if unknown:
        raise MessageError(f"{type_name}: unknown field(s) {sorted(unknown)}")
    msg = msg_class()
    rows: dict[str, int] = {}
    for name, field_type in fields.items():
        where = f"{type_name}.{name}"
        if field_type == "std_msgs/Header":
            stamp_ns = _scalar_to_msg(f"{type_name}.stamp_ns", "int64", data.get("stamp_ns", 0))
            if stamp_ns < 0:
                raise MessageError(f"{type_name}.stamp_ns: negative simulation time {stamp_ns}")
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, NS_PER_S)
            msg.header.frame_id = FRAME_ID
            continue
        if name not in data:
            if field_type == AUTH_TYPE:  # filled in by the sender's signer (hrmr_msgs_py.auth)
                continue
            raise MessageError(f"{where}: missing")
        value = data[name]
        kind, base, size = _split_type(field_type)
        if "/" in base:
            if kind != "scalar":
                raise MessageError(f"{where}: sequences of messages are not supported")
            if not isinstance(value, Mapping):
                raise MessageError(f"{where}: expected a nested dict for {base}")
            setattr(msg, name, to_msg(message_class(base), value))
            continue
        if kind == "scalar":
            setattr(msg, name, _scalar_to_msg(where, base, value))
            continue
        if base == "string":  # a list of strings (Auth.receivers)
            if isinstance(value, str) or not all(isinstance(v, str) for v in value):
                raise MessageError(f"{where}: expected a list of strings")
            setattr(msg, name, list(value))
            continue
        values = _as_array(where, base, value)
        columns = MATRIX_COLUMNS.get((type_name, name))
        if columns is not None:
            if values.ndim != 2 or values.shape[1] != columns:
                if not (values.ndim == 1 and values.size == 0):
                    raise MessageError(
                        f"{where}: expected shape (n, {columns}), got {values.shape}"
                    )
                values = values.reshape(0, columns)
            rows[name] = values.shape[0]
        elif values.ndim != 1:
            raise MessageError(f"{where}: expected a 1-D array, got shape {values.shape}")
        else:
            rows[name] = values.shape[0]
        if kind == "array":
            if values.shape != (size,):
                raise MessageError(f"{where}: expected {size} values, got shape {values.shape}")
            setattr(msg, name, values)
        elif base == "boolean":
            setattr(msg, name, values.tolist())
        else:
            buffer = array.array(_ARRAY_TYPECODES[base])
            buffer.frombytes(np.ascontiguousarray(values).tobytes())
            setattr(msg, name, buffer)
    _check_rows(type_name, rows)
    return msg


def from_msg(msg: Any) -> dict[str, Any]:
    """Plain data from a received message, validated: raises MessageError if it is malformed."""
    type_name = _type_name(msg)
    data: dict[str, Any] = {}
    rows: dict[str, int] = {}
    for name, field_type in msg.get_fields_and_field_types().items():
        where = f"{type_name}.{name}"
        value = getattr(msg, name)
        if field_type == "std_msgs/Header":
            data["stamp_ns"] = int(value.stamp.sec) * NS_PER_S + int(value.stamp.nanosec)
            continue
        kind, base, _size = _split_type(field_type)
        if "/" in base:
            data[name] = from_msg(value)
            continue
        if kind == "scalar":
            if base in ("float", "double") and not math.isfinite(value):
                raise MessageError(f"{where}: non-finite value {value!r}")
            data[name] = value
            continue
        if base == "string":
            data[name] = list(value)
            continue
        if isinstance(value, array.array):
            values = np.frombuffer(value, dtype=_NUMPY_DTYPES[base]) if len(value) else (
                np.zeros(0, dtype=_NUMPY_DTYPES[base])
            )
        elif isinstance(value, bytes | bytearray):
            values = np.frombuffer(value, dtype="u1")
        else:
            values = np.asarray(value, dtype=_NUMPY_DTYPES[base])
        _check_finite(where, values)
        columns = MATRIX_COLUMNS.get((type_name, name))
        if columns is not None:
            if values.size % columns:
                raise MessageError(
                    f"{where}: {values.size} values is not a whole number of rows of {columns}"
                )
            values = values.reshape(-1, columns)
        rows[name] = values.shape[0]
        data[name] = values
    _check_rows(type_name, rows)
    return data


def stamp_ns_from_seconds(t: float) -> int:
    """Simulation time [s] -> header stamp [ns], rounded to the nearest nanosecond."""
    return round(t * NS_PER_S)
