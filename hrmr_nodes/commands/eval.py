"""`hrmr eval`: evaluate a policy or a baseline on seeded episodes."""

from __future__ import annotations

import argparse

from hrmr_nodes.commands import not_implemented


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a policy checkpoint or the ORCA baseline on seeded episodes",
        description="Success/collision/timeout rates, extra time and reward on seeded episodes.",
    )
    parser.set_defaults(handler=not_implemented(3))
