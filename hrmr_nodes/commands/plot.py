"""`hrmr plot`: trajectories (Fig. 8 style) and learning curves (Fig. 4 style)."""

from __future__ import annotations

import argparse

from hrmr_nodes.commands import not_implemented


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plot",
        help="draw trajectories from an episode record or MCAP, or learning curves from logs",
        description="Trajectory pictures in the paper's Fig. 8 style and reward curves.",
    )
    parser.set_defaults(handler=not_implemented(3))
