"""The simulator: a ROS-free batched core (scenarios, kinematics, ORCA obstacles, sensing,
rewards, metrics) and, in `sim_node.ros`, the ROS node around it.  The core never imports rclpy.

Public names are imported lazily so that `import sim_node` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "BatchedNavEnv": "sim_node.env",
    "StepResult": "sim_node.env",
    "ScenarioConfig": "sim_node.config",
    "ConfigError": "sim_node.config",
    "RewardConfig": "sim_node.config",
    "ObstacleOrcaConfig": "sim_node.config",
    "Gaussian": "sim_node.config",
    "BUILTIN_SCENARIOS": "sim_node.config",
    "add_scenario_arguments": "sim_node.config",
    "scenario_from_args": "sim_node.config",
    "LocalObservation": "sim_node.observation",
    "build_local_observation": "sim_node.observation",
    "Controller": "sim_node.evaluate",
    "EvalResult": "sim_node.evaluate",
    "OrcaController": "sim_node.orca_baseline",
    "make_parallel_env": "sim_node.parallel_env",
    "HrmrParallelEnv": "sim_node.parallel_env",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'sim_node' has no attribute {name!r}")
