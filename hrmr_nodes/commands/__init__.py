"""One module per `hrmr` subcommand; each exposes `register(subparsers)`.

The modules import their heavy dependencies (torch, rclpy) inside the handler so that
`hrmr --help` stays instant.
"""

from __future__ import annotations

import argparse

# Order as listed by `hrmr --help`.
COMMAND_MODULES = ("run", "launch", "train", "eval", "plot", "bag", "bench", "experiments")


class CommandError(Exception):
    """A user-facing failure: the CLI prints the message (no traceback) and exits with status 2."""


def not_implemented(issue: int):
    """Handler for a subcommand whose issue has not landed yet: says so plainly, exits non-zero."""

    def handler(args: argparse.Namespace) -> int:
        raise CommandError(
            f"`hrmr {args.command}` is not implemented yet (tracked in issue {issue})."
        )

    return handler
