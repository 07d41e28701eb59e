"""`hrmr run`: the README's main job (launch the team with the shipped policy, record, plot)."""

from __future__ import annotations

import argparse

from hrmr_nodes.commands import not_implemented


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="launch 5 robots with the shipped policy, record to MCAP, print metrics, plot",
        description="The main job behind `make run`: simulator + one node per robot with the "
        "shipped policy for a few episodes, recorded to runs/latest.mcap, metrics printed, "
        "trajectories drawn to runs/latest.png.",
    )
    parser.set_defaults(handler=not_implemented(5))
