"""`hrmr launch`: start the simulator, robot nodes (and trainer/recorder) as ROS processes."""

from __future__ import annotations

import argparse

from hrmr_nodes.commands import not_implemented


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "launch",
        help="start simulator, robot nodes, optional trainer and recorder over ROS 2",
        description="Starts the decentralised runtime on an isolated ROS domain.",
    )
    parser.set_defaults(handler=not_implemented(5))
