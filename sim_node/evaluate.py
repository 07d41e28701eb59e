"""Evaluation on seeded episodes: the controller protocol, metrics (SPEC 3) and records.

Episode k of seed S is `sample_episode(config, S, k)` whatever the batch size and whatever the
controller, so every policy and baseline is scored on exactly the same episodes.  A collision
always ends an evaluation episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from sim_node.config import ScenarioConfig
from sim_node.env import COLLISION_KINDS, BatchedNavEnv
from sim_node.observation import LocalObservation


class Controller(Protocol):
    """Anything that drives the robots of a BatchedNavEnv."""

    def reset(self, env: BatchedNavEnv) -> None:
        """Called after `env.reset`, before the first `act` of those episodes."""

    def act(
        self, env: BatchedNavEnv, obs: LocalObservation
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(speed (B, N), heading_change (B, N), target_index (B, N) int) for the next step."""


@dataclass
class EvalResult:
    """Metrics (SPEC 3 definitions) and one record per episode, ordered by episode id."""

    metrics: dict
    records: list[dict] = field(default_factory=list)


def compute_metrics(records: list[dict]) -> dict:
    """success/collision/timeout rates, extra time mean/std over successful episodes (NaN-free:
    None when there is none), mean episode reward."""
    n = len(records)
    outcomes = [r["outcome"] for r in records]
    extra = [r["extra_time"] for r in records if r["outcome"] == "success"]
    rewards = [r["episode_reward"] for r in records]
    return {
        "episodes": n,
        "success_rate": outcomes.count("success") / n if n else None,
        "collision_rate": outcomes.count("collision") / n if n else None,
        "timeout_rate": outcomes.count("timeout") / n if n else None,
        "extra_time_mean": float(np.mean(extra)) if extra else None,
        "extra_time_std": float(np.std(extra)) if extra else None,
        "mean_episode_reward": float(np.mean(rewards)) if n else None,
        "mean_episode_steps": float(np.mean([r["steps"] for r in records])) if n else None,
        # share of episodes whose collisions involved each kind (one episode may count twice)
        "collision_with": {kind: sum(kind in r.get("collision_with", ()) for r in records) / n
                           for kind in COLLISION_KINDS} if n else None,
    }


def evaluate(
    controller: Controller,
    config: ScenarioConfig,
    episodes: int,
    seed: int,
    batch_size: int = 64,
    record_trajectories: int = 0,
    progress: bool = False,
    workers: int = 1,
    make_controller: Callable[[], Controller] | None = None,
) -> EvalResult:
    """Run episodes 0..episodes-1 of `seed` in batches and score them.

    record_trajectories: the first this many episodes also keep their trajectories
    (`trajectory` key: what `sim_node.plotting` draws).
    workers: with more than 1, the batches are stepped in that many spawned processes, each
    driving its own controller from `make_controller` (a picklable callable). The batches
    are the ones one process would step, so the records are the same; only the wall time
    changes.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if workers > 1 and make_controller is None:
        raise ValueError("workers > 1 needs make_controller, to build each process's controller")
    config = config.replace(collision_ends_episode=True)
    batches = [np.arange(first, min(first + batch_size, episodes), dtype=np.int64)
               for first in range(0, episodes, batch_size)]
    records: list[dict] = []
    counts = StepCounts()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", leave=False)
    in_processes = workers > 1 and len(batches) > 1
    if in_processes:
        done = _batches_in_processes(make_controller, config, seed, batches,
                                     record_trajectories, min(workers, len(batches)))
    else:
        done = (_run_batch(controller, config, seed, ids, record_trajectories, bar)
                for ids in batches)
    for batch_records, batch_counts in done:
        records.extend(batch_records)
        counts.add(batch_counts)
        if bar is not None and in_processes:
            bar.update(len(batch_records))
    if bar is not None:
        bar.close()
    records.sort(key=lambda r: r["episode_id"])
    metrics = compute_metrics(records)
    metrics.update(
        scenario=config.scenario,
        robots=config.num_robots,
        obstacles=config.n_obstacles,
        static_obstacles=config.num_static_obstacles,
        seed=int(seed),
        near_obstacle_steps=int(counts.near_steps),
        slow_near_obstacle_share=(counts.slow_steps / counts.near_steps
                                  if counts.near_steps else None),
        obstacle_pass_within={
            f"{gap:g} m": n / counts.robot_episodes if counts.robot_episodes else None
            for gap, n in zip(NEAR_MISS_GAPS, counts.passes, strict=True)},
        zigzag_share=(counts.zigzag_steps / counts.turning_steps
                      if counts.turning_steps else None),
    )
    return EvalResult(metrics=metrics, records=records)


NEAR_MISS_GAPS = (0.01, 0.03)
"""[m] surface gaps for `obstacle_pass_within`: the share of robot-episodes whose robot came
this close to an obstacle after some step (a hit counts: its gap is below 0). Why: an
evaluation cell has only 20-40 failed episodes, and which ones is each policy's own
(policies/training/README.md, "Runs G46-G49"), so the success rates of two policies differ by
0.012-0.015 of noise per cell. A policy that mishandles fewer encounters should also pass
close to fewer obstacles, and there are more close passes than hits (within 3 cm, 2-3 times
as many at 20 robots; over six policies the share followed their hits with a correlation of
0.92, policies/training/README.md). (Not 0.02: our ORCA robots keep
almost exactly that gap, so their share would hang on rounding.)"""


ZIGZAG_TURN = math.radians(25.0)
"""[rad] `zigzag_share` counts a robot-step whose executed heading change and the one of the
step before are both larger than this and of opposite signs. Why: replayed obstacle hits of
`hrmr-navi-scal-v9` show the robot swinging 40-60 degrees one way, then the other, at full
speed, into an obstacle it saw coming (policies/training/README.md, "Runs G50-G52"); this
share says how much a policy does that (25 degrees: well above the small corrections of a
robot holding a course)."""


def zigzag(previous_turn: np.ndarray, turn: np.ndarray) -> np.ndarray:
    """Which heading changes swing back against the one before (ZIGZAG_TURN); shared with
    tools/obstacle_hits.py, so that its count before a hit is the same test."""
    return (np.abs(previous_turn) > ZIGZAG_TURN) & (np.abs(turn) > ZIGZAG_TURN) & (
        previous_turn * turn < 0)


@dataclass
class StepCounts:
    """What a batch of episodes adds to the step-counted figures of `evaluate`'s metrics."""

    near_steps: int = 0
    """robot-steps with an obstacle's centre within NEAR_OBSTACLE"""
    slow_steps: int = 0
    """of those, the ones commanded below 0.5 v_pref"""
    robot_episodes: int = 0
    passes: list[int] = field(default_factory=lambda: [0] * len(NEAR_MISS_GAPS))
    """robot-episodes whose closest surface gap to an obstacle fell below each NEAR_MISS_GAPS"""
    turning_steps: int = 0
    """robot-steps of robots that acted in this step and in the one before"""
    zigzag_steps: int = 0
    """of those, the ones whose heading change swung against the one before (ZIGZAG_TURN)"""

    def add(self, other: StepCounts) -> None:
        self.near_steps += other.near_steps
        self.slow_steps += other.slow_steps
        self.robot_episodes += other.robot_episodes
        self.passes = [a + b for a, b in zip(self.passes, other.passes, strict=True)]
        self.turning_steps += other.turning_steps
        self.zigzag_steps += other.zigzag_steps


def _run_batch(
    controller: Controller, config: ScenarioConfig, seed: int, ids: np.ndarray,
    record_trajectories: int, bar=None,
) -> tuple[list[dict], StepCounts]:
    """The records and the step counts of the episodes `ids`."""
    env = BatchedNavEnv(config, len(ids), seed, auto_reset=False)
    obs = env.reset(seed, episode_ids=ids)
    controller.reset(env)
    keep = ids < record_trajectories
    frames = [env.world_state()] if keep.any() else []
    batch_records: list[dict] = []
    counts = StepCounts(robot_episodes=env.pos.shape[0] * env.pos.shape[1])
    closest = np.full(env.pos.shape[:2], np.inf)
    while env.running.any():
        speed, turn, target = controller.act(env, obs)
        near, slow = _slow_near_obstacle(env, speed)
        counts.near_steps += near
        counts.slow_steps += slow
        acting = env.active & env.running[:, None]
        turned_before = acting & (env.t > 0)[:, None]
        previous_turn = env.last_turn.copy()
        result = env.step(speed, turn, target)
        closest = np.minimum(closest, _obstacle_gap(env, acting))
        counts.turning_steps += int(turned_before.sum())
        counts.zigzag_steps += int((turned_before & zigzag(previous_turn, env.last_turn)).sum())
        obs = result.obs
        batch_records.extend(result.records())
        if frames:
            frames.append(env.world_state())
        if bar is not None:
            bar.update(int(result.episode_done.sum()))
    for rec in batch_records:
        rec["seed"] = int(seed)
        b = int(np.flatnonzero(ids == rec["episode_id"])[0])
        if keep[b]:
            rec["trajectory"] = trajectory_record(env, frames, b, rec["steps"])
    counts.passes = [int((closest < gap).sum()) for gap in NEAR_MISS_GAPS]
    return batch_records, counts


_WORKER_CONTROLLER: Controller | None = None


def _start_worker(make_controller: Callable[[], Controller]) -> None:
    global _WORKER_CONTROLLER
    _WORKER_CONTROLLER = make_controller()


def _worker_batch(config: ScenarioConfig, seed: int, ids: np.ndarray,
                  record_trajectories: int) -> tuple[list[dict], StepCounts]:
    assert _WORKER_CONTROLLER is not None, "worker started without its controller"
    return _run_batch(_WORKER_CONTROLLER, config, seed, ids, record_trajectories)


def _batches_in_processes(
    make_controller: Callable[[], Controller], config: ScenarioConfig, seed: int,
    batches: list[np.ndarray], record_trajectories: int, workers: int,
) -> Iterator[tuple[list[dict], StepCounts]]:
    """The batches' results in the order they finish (`evaluate` sorts the records)."""
    from concurrent.futures import as_completed

    from sim_node.worker_pool import spawn_pool

    with spawn_pool(workers, _start_worker, (make_controller,)) as pool:
        futures = [pool.submit(_worker_batch, config, seed, ids, record_trajectories)
                   for ids in batches]
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


NEAR_OBSTACLE = 0.3
"""[m] centre distance to a moving or static obstacle below which a robot 'should slow down'"""


def _slow_near_obstacle(env: BatchedNavEnv, speed: np.ndarray) -> tuple[int, int]:
    """(robot-steps with an obstacle within NEAR_OBSTACLE, of those below 0.5 v_pref).

    Why: a policy that cannot slow down (a saturated speed) hits obstacles at full speed;
    this share says whether it brakes when something is close."""
    acting = env.active & env.running[:, None]
    if not acting.any() or env.num_moving + env.num_static == 0:
        return 0, 0
    d = _obstacle_distances(env)[0].min(axis=2)
    near = acting & (d < NEAR_OBSTACLE)
    commanded = np.clip(np.asarray(speed, dtype=np.float64), 0.0, env.config.v_pref)
    slow = near & (commanded < 0.5 * env.config.v_pref)
    return int(near.sum()), int(slow.sum())


def _obstacle_gap(env: BatchedNavEnv, acting: np.ndarray) -> np.ndarray:
    """(B, N) surface gap from each robot that acted in the last step (`acting`) to its
    nearest obstacle where the step left them, inf elsewhere: below 0 for a hit, as the
    simulator's collision test has it."""
    if env.num_moving + env.num_static == 0:
        return np.full(acting.shape, np.inf)
    d, orad = _obstacle_distances(env)
    gap = (d - orad[:, None, :]).min(axis=2) - env.config.robot_radius
    return np.where(acting, gap, np.inf)


def _obstacle_distances(env: BatchedNavEnv) -> tuple[np.ndarray, np.ndarray]:
    """(B, N, M) centre distances from every robot to every obstacle, and (B, M) radii."""
    opos, _, orad = env.obstacle_state()
    return np.linalg.norm(env.pos[:, :, None, :] - opos[:, None, :, :], axis=-1), orad


def trajectory_record(env: BatchedNavEnv, frames: list[dict], b: int, steps: int) -> dict:
    """Plain-list trajectory of env `b` (world frame) from per-step `world_state` frames."""
    frames = frames[: steps + 1]
    M = env.num_moving

    def stack(key: str) -> list:
        return np.round(np.stack([f[key][b] for f in frames]), 4).tolist()

    return {
        "dt": env.config.dt,
        "arena_size": env.config.arena_size,
        "robot_radius": env.config.robot_radius,
        "robot_pos": stack("robot_pos"),
        "robot_theta": stack("robot_theta"),
        "obstacle_pos": stack("obstacle_pos"),
        "obstacle_radius": frames[0]["obstacle_radius"][b].round(4).tolist(),
        "num_moving_obstacles": M,
        "targets": env.targets[b].round(4).tolist(),
        "robot_claim": env.robot_claim[b].tolist(),
        "arrival_step": env.arrival_step[b].tolist(),
        "collided": env.collided[b].tolist(),
    }


def format_table(metrics: dict, title: str = "") -> str:
    """The metrics as an aligned two-column table."""

    def fmt(v) -> str:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return "-"
        if isinstance(v, dict):
            return ", ".join(f"{key}: {fmt(x)}" for key, x in v.items())
        return f"{v:.4f}" if isinstance(v, float) else str(v)

    keys = ["scenario", "robots", "obstacles", "static_obstacles", "episodes", "seed",
            "success_rate", "collision_rate", "timeout_rate", "extra_time_mean",
            "extra_time_std", "mean_episode_reward", "mean_episode_steps",
            "slow_near_obstacle_share", "obstacle_pass_within", "zigzag_share"]
    lines = [title] if title else []
    width = max(len(k) for k in keys)
    lines += [f"{k:<{width}}  {fmt(metrics.get(k))}" for k in keys if k in metrics]
    return "\n".join(lines)
