"""Episodes of a recorded run, rebuilt from the bag's WorldState messages for plotting."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hrmr_nodes.bag_reader import iter_messages

STATUS_COLLIDED = 2


def episodes_from_bag(path: Path, topic: str = "/world_state") -> list[dict]:
    """One record per recorded episode, in the trajectory format `sim_node.plotting` draws."""
    frames: dict[int, list] = {}
    for _, _, msg in iter_messages(path, topics=[topic]):
        frames.setdefault(int(msg.episode), []).append(msg)
    records = []
    for episode, msgs in sorted(frames.items()):
        by_step = {int(m.step): m for m in msgs}  # the last one of a step wins
        steps = [by_step[k] for k in sorted(by_step)]
        first, last = steps[0], steps[-1]
        robots = [np.asarray(m.robot_states, dtype=float).reshape(-1, 6) for m in steps]
        obstacles = [np.asarray(m.obstacle_states, dtype=float).reshape(-1, 5) for m in steps]
        arrived_step = np.full(len(robots[0]), -1)
        for m in steps:
            claimed = np.asarray(m.robot_claimed_target) >= 0
            arrived_step = np.where(claimed & (arrived_step < 0), int(m.step), arrived_step)
        records.append({
            "episode_id": episode,
            "trajectory": {
                "steps": [int(m.step) for m in steps],  # WorldState is best effort: gaps
                "dt": float(first.dt),
                "arena_size": float(first.arena_size),
                "robot_radius": float(robots[0][0, 5]) if len(robots[0]) else 0.1,
                "robot_pos": np.stack([r[:, 0:2] for r in robots]).tolist(),
                "robot_theta": np.stack([r[:, 4] for r in robots]).tolist(),
                "obstacle_pos": np.stack([o[:, 0:2] for o in obstacles]).tolist(),
                "obstacle_radius": obstacles[0][:, 4].tolist(),
                "num_moving_obstacles": int(np.sum(~np.asarray(first.obstacle_static,
                                                               dtype=bool))),
                "targets": np.asarray(first.target_positions, dtype=float).reshape(-1, 2).tolist(),
                "robot_claim": [int(x) for x in last.robot_claimed_target],
                "arrival_step": arrived_step.tolist(),
                "collided": [int(s) == STATUS_COLLIDED for s in last.robot_status],
            },
        })
    return records
