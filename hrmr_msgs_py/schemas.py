"""Message-definition text for MCAP schemas (encoding `ros2msg`), as rosbag2 writes it.

The text of a type is its `.msg` file, followed for every type it depends on (depth first,
each once) by a line of 80 '=', a line `MSG: pkg/Type`, and that type's `.msg` file.  The
`.msg` files come from the ROS prefix (the venv's `share/<pkg>/msg/`), so the schemas are
exactly the definitions the running system was built from.
"""

from __future__ import annotations

import functools
import os
import re
import sys
from pathlib import Path

SEPARATOR = "=" * 80
_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}
_ARRAY_SUFFIX = re.compile(r"\[[^\]]*\]$")
_BOUNDED_STRING = re.compile(r"^(w?string)<=\d+$")


def _share_dirs() -> list[Path]:
    prefixes = os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    dirs = [Path(prefix) / "share" for prefix in prefixes if prefix]
    dirs.append(Path(sys.prefix) / "share")
    return dirs


def _normalise(name: str) -> tuple[str, str]:
    """'hrmr_msgs/msg/CommMessage' or 'hrmr_msgs/CommMessage' -> ('hrmr_msgs', 'CommMessage')."""
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"not a message type name: {name!r} (expected pkg/msg/Type)")


@functools.cache
def msg_definition(type_name: str) -> str:
    """The `.msg` text of one type, e.g. 'std_msgs/msg/Header'."""
    package, name = _normalise(type_name)
    for share in _share_dirs():
        path = share / package / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text()
    raise FileNotFoundError(
        f"no definition of {package}/msg/{name} under {[str(d) for d in _share_dirs()]}"
    )


def dependencies(type_name: str) -> list[str]:
    """The message types a type uses, as 'pkg/Type', depth first, each once."""
    package, _ = _normalise(type_name)
    found: list[str] = []
    for line in msg_definition(type_name).splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = _ARRAY_SUFFIX.sub("", line.split()[0])
        if field_type in _PRIMITIVES or _BOUNDED_STRING.match(field_type) or "=" in line.split()[1]:
            continue
        if "/" in field_type:
            dep_package, dep_name = field_type.split("/")[0], field_type.split("/")[-1]
        elif field_type == "Header":
            dep_package, dep_name = "std_msgs", "Header"
        else:
            dep_package, dep_name = package, field_type
        dep = f"{dep_package}/{dep_name}"
        for nested in [dep, *dependencies(dep)]:
            if nested not in found:
                found.append(nested)
    return found


@functools.cache
def schema_text(type_name: str) -> str:
    """The full ros2msg schema of a type: its definition plus every dependency's."""
    package, name = _normalise(type_name)
    parts = [msg_definition(type_name).rstrip("\n")]
    for dep in dependencies(type_name):
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{msg_definition(dep).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


def schema_name(msg_class: type) -> str:
    """'pkg/msg/Type' of a generated message class (the MCAP schema name)."""
    module = msg_class.__module__.split(".")[0]
    return f"{module}/msg/{msg_class.__name__}"
