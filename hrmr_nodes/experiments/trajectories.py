"""Figs. 8-9: trajectories of episode 0 of the evaluation seed.

Fig. 8 runs the real ROS 2 team (simulator node + robot nodes over DDS, one process) with the
recorder on, and draws the episode back from the MCAP bag, so the picture shows what the
nodes did.  Fig. 9 (L = 0 against L = 2) comes from the in-process evaluation of the same
episode, which the ROS rollout test shows to be identical.
"""

from __future__ import annotations

from pathlib import Path

from hrmr_nodes.experiments.specs import EVAL_SEED, METHODS


def ros_episode(method_key: str, robots: int, bag: Path) -> dict:
    """Launch the team for one episode, record it to `bag`, return the episode from the bag."""
    from hrmr_nodes.bag_episodes import episodes_from_bag
    from hrmr_nodes.commands import CommandError
    from hrmr_nodes.launcher import LaunchConfig, launch

    method = METHODS[method_key]
    bag.parent.mkdir(parents=True, exist_ok=True)
    if bag.exists():
        bag.unlink()
    cfg = LaunchConfig(policy=method.path, robots=robots, obstacles=robots, episodes=1,
                       seed=EVAL_SEED, first_episode=0, record=bag, single_process=True,
                       quiet=True, timeout_s=600.0)
    result = launch(cfg)
    if result.exit_code != 0 or not bag.is_file():
        raise CommandError(f"the ROS run for {method.label}, {robots} robots failed: "
                           f"{'; '.join(result.failures) or 'no bag written'}")
    episodes = episodes_from_bag(bag)
    if not episodes:
        raise CommandError(f"{bag} holds no episode")
    episode = episodes[0]
    if result.records:
        episode["outcome"] = result.records[0].get("outcome")
    return episode


def in_process_episode(method_key: str, robots: int) -> dict:
    from hrmr_nodes.experiments.runner import evaluate_cell

    scenario = {"scenario": "square_crossing", "num_robots": robots, "num_obstacles": robots}
    return evaluate_cell(method_key, scenario, 1, EVAL_SEED, trajectories=1)["records"][0]
