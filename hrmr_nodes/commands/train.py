"""`hrmr train`: in-process batched MEPPO/PPO2 training."""

from __future__ import annotations

import argparse

from hrmr_nodes.commands import not_implemented


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a policy in-process with MEPPO or PPO2 (batched environments)",
        description="Batched in-process training of HRMR-Navi and its variants.",
    )
    parser.set_defaults(handler=not_implemented(4))
