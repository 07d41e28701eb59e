"""`hrmr run`: the README's main job behind `make run`."""

from __future__ import annotations

import argparse
from pathlib import Path

from hrmr_nodes.commands import CommandError
from hrmr_nodes.commands.launch import add_launch_arguments, config_from_args, launch_and_report


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run 5 robots with the shipped policy over ROS 2, record MCAP, print metrics, plot",
        description="The main job behind `make run`: the simulator and one ROS node per robot "
        "(5 robots, shipped policy) for a few seeded episodes, recorded to the rosbag2 folder "
        "runs/latest/; "
        "prints the metrics and draws the first episode to runs/latest.png from the bag.",
    )
    add_launch_arguments(parser, episodes=3, robots=5)
    parser.set_defaults(handler=run, record=None)
    parser.add_argument("--out-dir", type=Path, default=Path("runs"),
                        help="where the latest/ bag, latest.json and latest.png go (runs/)")


def run(args: argparse.Namespace) -> int:
    from hrmr_nodes.bag_episodes import episodes_from_bag
    from sim_node.plotting import plot_episode

    bag = args.record or args.out_dir / "latest"
    args.record = bag
    cfg = config_from_args(args)
    print(f"policy: {cfg.policy}")
    result = launch_and_report(cfg, args.json or args.out_dir / "latest.json")
    from hrmr_nodes.bag_writer import bag_file

    episodes = episodes_from_bag(bag) if bag_file(bag).is_file() else []
    if not episodes:
        raise CommandError(f"{bag} holds no recorded episode to draw")
    picture = args.out_dir / "latest.png"
    robots = cfg.resolved_scenario().num_robots
    plot_episode(episodes[0], picture, title=f"{bag.name}: {robots} robots")
    print(f"wrote {picture}")
    return result.exit_code
