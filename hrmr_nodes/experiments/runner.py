"""Evaluations of (method, column) pairs with a cache keyed by everything that decides them.

The key is the checkpoint's sha256, the whole resolved scenario (so a changed built-in
scenario default is never served stale results), the episode count and the seed, so
re-running a table after training another baseline only evaluates what changed, and a new
checkpoint under the same name is never served stale results.  The committed raw tables
(docs/results/<table>.json) seed the cache on a fresh clone: a cell whose checkpoint hash,
resolved scenario, episodes and seed all match is taken from there instead of re-run.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterator
from pathlib import Path

from hrmr_nodes.experiments.specs import METHODS, REPO, Method

CACHE_DIR = REPO / "runs" / "experiments" / "cache"


class MissingCheckpointError(Exception):
    """A method's checkpoint is not shipped (yet): its row says so instead of numbers."""


def policy_id(method: Method) -> str:
    from policies.checkpoint import file_sha256  # torch: not at `hrmr --help`

    if method.path is None:
        return method.policy
    if not method.path.is_file():
        raise MissingCheckpointError(f"{method.path} is not there")
    return file_sha256(method.path)


ADDED_AT_OLD_BEHAVIOUR = {("reward", "target_switch"): "free",
                          ("reward", "discomfort_horizon"): 0.0,
                          ("reward", "turn_reversal"): 0.0}
"""scenario parameters added after tables were recorded, with the value that reproduces what
every run before them did: at that value they stay out of the key, so a new option does not
throw away every recorded cell (set to anything else, they are in it)."""


def resolved_scenario(scenario: dict) -> dict:
    """Every parameter of the scenario a column's overrides give, built-in defaults included
    (less `ADDED_AT_OLD_BEHAVIOUR` where it has its old value)."""
    from sim_node.config import ScenarioConfig

    resolved = ScenarioConfig.from_dict(scenario).to_dict()
    for (section, name), old in ADDED_AT_OLD_BEHAVIOUR.items():
        if resolved.get(section, {}).get(name, old) == old:
            resolved.get(section, {}).pop(name, None)
    return resolved


def _cache_path(method: Method, scenario: dict, episodes: int, seed: int) -> Path:
    return _cache_file(method.key, policy_id(method), resolved_scenario(scenario), episodes,
                       seed, _filter_key(method))


def _filter_key(method: Method) -> dict:
    """The safety filter in a cell's key, only where there is one (older keys stay valid)."""
    if not method.safety_filter:
        return {}
    key = {"safety_filter": method.safety_filter, "filter_robots": method.filter_robots}
    if method.filter_until != "horizon":
        key["filter_until"] = method.filter_until
    return key


def _cache_file(method_key: str, policy: str, resolved: dict, episodes: int,
                seed: int, extra: dict | None = None) -> Path:
    key = json.dumps(
        {"policy": policy, "scenario": resolved, "episodes": episodes, "seed": seed,
         **(extra or {})},
        sort_keys=True,
    )
    return CACHE_DIR / f"{method_key}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"


def seed_cache_from_committed(raw: dict) -> int:
    """Cache entries for the cells of a committed raw table (`docs/results/<table>.json`)
    that are still what they were: same method checkpoint (by hash), same resolved scenario
    (as the table recorded it), episodes and seed.  Returns how many were seeded."""
    from hrmr_nodes.commands.bench import write_json_atomic

    seeded = 0
    episodes, seed = raw.get("episodes"), raw.get("seed")
    for key, cells in raw.get("results", {}).items():
        method = METHODS.get(key)
        if method is None or key in raw.get("missing", {}):
            continue
        try:
            policy = policy_id(method)
        except MissingCheckpointError:
            continue
        if method.path is not None and raw.get("checkpoints", {}).get(method.policy) != policy:
            continue  # retrained since: its committed numbers are not this checkpoint's
        for column, metrics in zip(raw.get("columns", []), cells, strict=False):
            resolved = column.get("resolved")  # tables before it was recorded: re-run
            if resolved is None or resolved != resolved_scenario(column["scenario"]):
                continue  # or a built-in default changed since the table was written
            if metrics.get("episodes") != episodes or metrics.get("seed") != seed:
                continue
            if any(metrics.get(k) != v for k, v in _filter_key(method).items()):
                continue  # the filter's settings changed since
            cache = _cache_file(key, policy, resolved, episodes, seed, _filter_key(method))
            if not cache.is_file():
                write_json_atomic(cache, metrics)
                seeded += 1
    return seeded


def _worker_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(max(1, threads))


def evaluate_cells(
    cells: list[tuple[str, dict]], episodes: int, seed: int, *, fresh: bool = False,
    workers: int = 1, threads: int = 1,
) -> Iterator[tuple[int, dict | MissingCheckpointError]]:
    """(index into `cells`, metrics or the missing checkpoint) for every (method key,
    scenario) cell, in the order they finish.

    Cells are independent and each one is seeded on its own, so a cell's metrics do not
    depend on which process evaluated it: with `workers` > 1 the cells not yet cached are
    spread over that many processes (spawned, `threads` torch threads each), which is what
    keeps every core busy on a table of many small cells."""
    todo: list[int] = []
    for index, (key, scenario) in enumerate(cells):
        try:  # a missing checkpoint is found here, before any process is started
            cache = _cache_path(METHODS[key], scenario, episodes, seed)
        except MissingCheckpointError as exc:
            yield index, exc
            continue
        if cache.is_file() and not fresh:
            yield index, json.loads(cache.read_text())
        else:
            todo.append(index)
    if workers <= 1 or len(todo) <= 1:
        for index in todo:
            key, scenario = cells[index]
            try:
                yield index, evaluate_cell(key, scenario, episodes, seed, fresh=True)
            except MissingCheckpointError as exc:
                yield index, exc
        return
    from concurrent.futures import as_completed

    from sim_node.worker_pool import spawn_pool

    with spawn_pool(min(workers, len(todo)), _worker_threads, (threads,)) as pool:
        futures = {pool.submit(evaluate_cell, cells[i][0], cells[i][1], episodes, seed,
                               fresh=True): i for i in todo}
        try:
            for future in as_completed(futures):
                try:
                    yield futures[future], future.result()
                except MissingCheckpointError as exc:
                    yield futures[future], exc
        finally:
            for future in futures:
                future.cancel()


def evaluate_cell(
    method_key: str, scenario: dict, episodes: int, seed: int, *,
    fresh: bool = False, trajectories: int = 0,
) -> dict:
    """Metrics (and, with `trajectories`, the first episodes' records) of one method on one
    setting; from the cache unless `fresh` or trajectories are asked for."""
    from hrmr_nodes.commands.bench import write_json_atomic
    from hrmr_nodes.commands.eval import filtered, load_controller
    from sim_node.config import ScenarioConfig
    from sim_node.evaluate import evaluate

    method = METHODS[method_key]
    cache = _cache_path(method, scenario, episodes, seed)
    if cache.is_file() and not fresh and not trajectories:
        return json.loads(cache.read_text())
    config = ScenarioConfig.from_dict(scenario)
    controller = filtered(load_controller(str(method.path or "orca"), deterministic=True,
                                          orca_assignment=method.orca_assignment),
                          method.safety_filter, method.filter_robots, method.filter_until)
    start = time.perf_counter()
    result = evaluate(controller, config, episodes, seed, batch_size=100,
                      record_trajectories=trajectories)
    wall = round(time.perf_counter() - start, 2)
    metrics = dict(result.metrics, policy=method.policy, **_filter_key(method), wall_s=wall)
    write_json_atomic(cache, metrics)
    if trajectories:
        metrics["records"] = [r for r in result.records if "trajectory" in r]
    return metrics
