"""Random, valid plain data for any of our message types (tests, benchmarks, self-checks).

Generated from the message class's own field list, so it covers every field of every type
and follows the row groups and matrix shapes that `convert` enforces.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hrmr_msgs_py.convert import (
    _INT_RANGES,
    MATRIX_COLUMNS,
    ROW_GROUPS,
    _split_type,
    _type_name,
)
from hrmr_msgs_py.convert import message_class as _message_class

MESSAGE_TYPES = (
    "RobotState",
    "ObstacleState",
    "Observation",
    "CommMessage",
    "RobotCommand",
    "WorldState",
    "Transition",
    "PolicyUpdate",
    "EpisodeResult",
)


def message_class(name: str) -> type:
    """hrmr_msgs.msg.<name>."""
    return _message_class(f"hrmr_msgs/{name}")


def _values(base: str, count: int, rng: np.random.Generator) -> np.ndarray:
    if base == "double":
        return rng.normal(size=count) * 10.0
    if base == "float":
        return (rng.normal(size=count) * 10.0).astype(np.float32)
    if base == "boolean":
        return rng.random(count) < 0.5
    if base == "string":
        return ["".join(rng.choice(list("abcdef0123456789"), size=8)) for _ in range(count)]
    low, high = _INT_RANGES[base]
    return rng.integers(max(low, -1000), min(high, 1000), size=count, endpoint=True)


def sample_data(msg_class: type, rng: np.random.Generator, rows: int | None = None) -> dict:
    """Plain data for one message; `rows` fixes the length of every sequence (else random 0-6)."""
    type_name = _type_name(msg_class)
    row_of: dict[str, int] = {}
    for group in ROW_GROUPS.get(type_name, ()):
        count = int(rng.integers(0, 7)) if rows is None else rows
        row_of.update(dict.fromkeys(group, count))
    data: dict[str, Any] = {}
    for name, field_type in msg_class.get_fields_and_field_types().items():
        kind, base, size = _split_type(field_type)
        if field_type == "std_msgs/Header":
            data["stamp_ns"] = int(rng.integers(0, 10**12))
        elif "/" in base:
            data[name] = sample_data(_message_class(base), rng, rows)
        elif kind == "scalar":
            if base == "string":
                data[name] = "".join(rng.choice(list("abcdef0123456789"), size=12))
            elif base in ("float", "double"):
                data[name] = float(_values(base, 1, rng)[0])
            elif base == "boolean":
                data[name] = bool(_values(base, 1, rng)[0])
            else:
                data[name] = int(_values(base, 1, rng)[0])
        elif kind == "array":
            data[name] = _values(base, size, rng)
        else:
            count = row_of.get(name, int(rng.integers(0, 7)) if rows is None else rows)
            columns = MATRIX_COLUMNS.get((type_name, name))
            if columns is None:
                data[name] = _values(base, count, rng)
            else:
                data[name] = _values(base, count * columns, rng).reshape(count, columns)
    return data
