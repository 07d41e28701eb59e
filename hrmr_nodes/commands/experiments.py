"""`hrmr experiments`: regenerate the paper's tables and figures into docs/."""

from __future__ import annotations

import argparse

from hrmr_nodes.commands import not_implemented


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "experiments",
        help="regenerate a paper table or figure into docs/results.md and docs/figures/",
        description="Reproduces Tables II-VI and Figs. 4-9 from the shipped checkpoints.",
    )
    parser.set_defaults(handler=not_implemented(6))
