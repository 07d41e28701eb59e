"""`hrmr bench`: benchmarks that print their figures and the machine they ran on."""

from __future__ import annotations

import argparse

from hrmr_nodes.commands import not_implemented


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="benchmarks: msgs (DDS), env (batched core vs VMAS), train, ros",
        description="Each benchmark prints its figures and the machine, and writes --json.",
    )
    parser.set_defaults(handler=not_implemented(2))
