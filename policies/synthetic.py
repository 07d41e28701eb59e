"""Random but well-formed `LocalObservation`s, for tests and benchmarks that need no simulator."""

from __future__ import annotations

import numpy as np

from sim_node.observation import EGO_DIM, OBST_DIM, ROBOT_DIM, TARGET_DIM, LocalObservation


def random_observation(
    rng: np.random.Generator,
    num_envs: int,
    num_robots: int,
    num_obstacles: int,
    num_targets: int | None = None,
    comm_prob: float = 0.5,
) -> LocalObservation:
    """B envs x N robots with random features, random masks (incl. empty groups) and comm links.

    comm_mask is symmetric, never i->i; padded rows are zero, as in the real contract.
    """
    b, n, o = num_envs, num_robots, num_obstacles
    t = n if num_targets is None else num_targets
    r = max(n - 1, 0)
    f32 = np.float32
    ego = rng.normal(size=(b, n, EGO_DIM)).astype(f32)
    ego[..., 2] = 0.1
    ego[..., 3] = 0.2
    robots = rng.normal(size=(b, n, r, ROBOT_DIM)).astype(f32)
    robots_mask = rng.random((b, n, r)) < 0.6
    obstacles = rng.normal(size=(b, n, o, OBST_DIM)).astype(f32)
    obstacles_mask = rng.random((b, n, o)) < 0.6
    targets = rng.normal(size=(b, n, t, TARGET_DIM)).astype(f32)
    targets[..., 3] = (rng.random((b, n, t)) < 0.3).astype(f32)
    targets_mask = np.ones((b, n, t), dtype=bool)
    robots *= robots_mask[..., None]
    obstacles *= obstacles_mask[..., None]
    robot_ids = np.where(robots_mask, rng.integers(0, max(n, 1), size=(b, n, r)), -1)
    upper = np.triu(rng.random((b, n, n)) < comm_prob, k=1)
    comm_mask = upper | upper.transpose(0, 2, 1)
    active = rng.random((b, n)) < 0.9
    return LocalObservation(
        ego=ego,
        robots=robots,
        robots_mask=robots_mask,
        robot_ids=robot_ids.astype(np.int64),
        obstacles=obstacles,
        obstacles_mask=obstacles_mask,
        targets=targets,
        targets_mask=targets_mask,
        comm_mask=comm_mask,
        active=active,
    )
