"""Evaluations of (method, column) pairs with a cache keyed by everything that decides them.

The key is the checkpoint's sha256, the scenario parameters, the episode count and the seed,
so re-running a table after training another baseline only evaluates what changed, and a
new checkpoint under the same name is never served stale results.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from hrmr_nodes.experiments.specs import METHODS, REPO, Method

CACHE_DIR = REPO / "runs" / "experiments" / "cache"


class MissingCheckpointError(Exception):
    """A method's checkpoint is not shipped (yet): its row says so instead of numbers."""


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def policy_id(method: Method) -> str:
    if method.path is None:
        return method.policy
    if not method.path.is_file():
        raise MissingCheckpointError(f"{method.path} is not there")
    return file_sha256(method.path)


def _cache_path(method: Method, scenario: dict, episodes: int, seed: int) -> Path:
    key = json.dumps(
        {"policy": policy_id(method), "scenario": scenario, "episodes": episodes, "seed": seed},
        sort_keys=True,
    )
    return CACHE_DIR / f"{method.key}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"


def evaluate_cell(
    method_key: str, scenario: dict, episodes: int, seed: int, *,
    fresh: bool = False, trajectories: int = 0,
) -> dict:
    """Metrics (and, with `trajectories`, the first episodes' records) of one method on one
    setting; from the cache unless `fresh` or trajectories are asked for."""
    from hrmr_nodes.commands.bench import write_json_atomic
    from hrmr_nodes.commands.eval import load_controller
    from sim_node.config import ScenarioConfig
    from sim_node.evaluate import evaluate

    method = METHODS[method_key]
    cache = _cache_path(method, scenario, episodes, seed)
    if cache.is_file() and not fresh and not trajectories:
        return json.loads(cache.read_text())
    config = ScenarioConfig.from_dict(scenario)
    controller = load_controller(str(method.path or "orca"), deterministic=True,
                                 orca_assignment=method.orca_assignment)
    start = time.perf_counter()
    result = evaluate(controller, config, episodes, seed, batch_size=100,
                      record_trajectories=trajectories)
    wall = round(time.perf_counter() - start, 2)
    metrics = dict(result.metrics, policy=method.policy, wall_s=wall)
    write_json_atomic(cache, metrics)
    if trajectories:
        metrics["records"] = [r for r in result.records if "trajectory" in r]
    return metrics
