"""Check a ROS 2 parameters file against our nodes' declared parameters before a launch.

Why: rcl reports a bad file only once the nodes start, as `RCLError` lines or a node's
traceback mid-run, and a typo'd name is silently ignored.  Here the whole file is checked
first and the first problem is one line naming the file, node, parameter and expected type.
Node names as the launcher creates them: `/simulator`, `/robot_<i>/robot`, `/trainer`;
keys may use rcl's wildcards (`/**`, `*`).
"""

from __future__ import annotations

import re
from pathlib import Path

ROS_BUILTINS = ("use_sim_time", "start_type_description_service")
"""parameters every rclpy node has; `qos_overrides.*` too"""


class ParamsFileError(ValueError):
    """A parameters file that would fail or be ignored; the message names file and parameter."""


def _node_parameters() -> dict[str, dict[str, tuple[object, str]]]:
    from hrmr_nodes.robot_node import PARAMETERS as ROBOT
    from hrmr_nodes.trainer_node import PARAMETERS as TRAINER
    from sim_node.ros_node import PARAMETERS as SIMULATOR

    return {"simulator": SIMULATOR, "robot_0/robot": ROBOT, "trainer": TRAINER}


def _pattern(key: str) -> re.Pattern:
    """rcl's node-name wildcards: `**` any number of tokens, `*` within one token."""
    parts = []
    for token in re.split(r"(\*\*|\*)", key.strip("/")):
        parts.append(".*" if token == "**" else "[^/]*" if token == "*" else re.escape(token))
    return re.compile("".join(parts) + r"\Z")


def _flatten(values: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for name, value in values.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = value
    return out


def _type_name(value: object) -> str:
    return {bool: "bool", int: "integer", float: "double", str: "string"}.get(
        type(value), type(value).__name__)


def _fits(default: object, value: object) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, int | float)
    return type(value) is type(default)


LAUNCH_FLAGS = ("scenario", "scenario_file", "robots", "obstacles", "static_obstacles", "seed",
                "first_episode", "episodes", "mode", "step_deadline", "hop_deadline")
"""node parameters that are `hrmr launch` flags (`--` + the name, dashed)"""


def _load(path: Path) -> dict:
    import yaml

    try:
        return yaml.safe_load(Path(path).read_text())
    except OSError as err:
        raise ParamsFileError(f"--ros-params {path}: cannot read it ({err.strerror})") from None
    except yaml.YAMLError as err:
        where = getattr(err, "problem_mark", None)
        line = f" at line {where.line + 1}" if where is not None else ""
        raise ParamsFileError(f"--ros-params {path}: not valid YAML{line}") from None


def values_for(path: Path, node: str) -> dict[str, object]:
    """What a (validated) parameters file sets for the node `node` (`simulator`,
    `robot_3/robot`, `trainer`), its matching sections applied in file order, as rcl does."""
    values: dict[str, object] = {}
    for key, section in _load(path).items():
        if _pattern(str(key)).match(node):
            values.update(_flatten(section["ros__parameters"]))
    kind = "robot_0/robot" if node.endswith("/robot") else node
    declared = _node_parameters().get(kind, {})
    for name, value in values.items():  # rcl reads `1` as an integer; the node declares 1.0
        if name in declared and isinstance(declared[name][0], float) and isinstance(value, int):
            values[name] = float(value)
    return values


def validate_params_file(path: Path, launcher_sets: dict[str, set[str]] | None = None) -> None:
    """Raise ParamsFileError for the first problem of `path`; return None if it is sound.

    `launcher_sets`: per node, the parameters the launcher passes itself (flags and their
    defaults, and its own wiring).  A file may not set those: one rule in both process modes,
    the command line over the file, and the run summary shows what ran."""
    launcher_sets = launcher_sets or {}

    path = Path(path)
    data = _load(path)
    if not isinstance(data, dict) or not data:
        raise ParamsFileError(f"--ros-params {path}: expected a mapping of node names to "
                              "`ros__parameters`")
    nodes = _node_parameters()
    for key, section in data.items():
        where = f"--ros-params {path}: {key}"
        if not isinstance(section, dict) or set(section) != {"ros__parameters"} or not (
                isinstance(section["ros__parameters"], dict)):
            raise ParamsFileError(f"{where}: expected exactly one key `ros__parameters` "
                                  "holding a mapping")
        pattern = _pattern(str(key))
        matched = {name: params for name, params in nodes.items() if pattern.match(name)}
        if not matched:
            raise ParamsFileError(f"{where}: matches none of the run's nodes (/simulator, "
                                  "/robot_<i>/robot, /trainer)")
        for name, value in _flatten(section["ros__parameters"]).items():
            if name in ROS_BUILTINS or name.startswith("qos_overrides."):
                continue
            known = {node: params[name] for node, params in matched.items() if name in params}
            if not known:
                raise ParamsFileError(
                    f"{where}: unknown parameter {name!r} for {', '.join(matched)}")
            for node, (default, _) in known.items():
                if name in launcher_sets.get(node, ()):
                    how = (f"its flag --{name.replace('_', '-')}" if name in LAUNCH_FLAGS
                           else "the launcher itself")
                    raise ParamsFileError(
                        f"{where}: parameter {name!r} of {node} is set by {how}, which wins; "
                        "leave it out of the file")
                if not _fits(default, value):
                    raise ParamsFileError(
                        f"{where}: parameter {name!r} of {node} expects {_type_name(default)}, "
                        f"got {value!r}")
