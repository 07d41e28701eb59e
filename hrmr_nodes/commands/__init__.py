"""One module per `hrmr` subcommand; each exposes `register(subparsers)`.

The modules import their heavy dependencies (torch, rclpy) inside the handler so that
`hrmr --help` stays instant.
"""

from __future__ import annotations

import argparse

# Order as listed by `hrmr --help`.
COMMAND_MODULES = ("run", "launch", "train", "average", "eval", "plot", "bag", "keyring",
                   "bench", "experiments")


class CommandError(Exception):
    """A user-facing failure: the CLI prints the message (no traceback) and exits with status 2."""


class _Renamed(argparse.Action):
    """An old flag name: a one-line error naming the new one (exit 2), not a silent alias,
    so that every subcommand keeps one vocabulary (issue 14)."""

    def __init__(self, option_strings, dest, new: str = "", **kwargs):
        self.new = new
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is now {self.new}")


def threads_flag(requested: int) -> int:
    """`--threads` as torch threads (`hrmr_nodes.machine.torch_threads`: 0 is every core), a bad
    value a one-line CommandError."""
    from hrmr_nodes.machine import torch_threads

    try:
        return torch_threads(requested)
    except ValueError as err:
        raise CommandError(str(err)) from err


def add_safety_filter_flags(parser: argparse.ArgumentParser, where: str) -> None:
    """`--safety-filter STEPS`, `--filter-robots R` and `--filter-until U`, the same for every
    command that runs a policy (`where`: who applies the filter, for the help)."""
    from policies.config import UNTIL_CHOICES
    from policies.safety_filter import MAX_HORIZON, ROBOT_CHOICES

    parser.add_argument(
        "--safety-filter", type=int, default=0, metavar="STEPS",
        help=f"{where} passes the policy's speeds and heading changes through "
        f"policies.safety_filter, looking STEPS (1-{MAX_HORIZON}) ahead: a command whose "
        "straight line meets an obstacle the robot sees (moving on at its current velocity) is "
        "replaced by the grid command that stays clear longest; targets are the policy's "
        "(default 0: no filter)")
    parser.add_argument(
        "--filter-robots", choices=ROBOT_CHOICES, default=None,
        help="with --safety-filter: other robots the filter avoids besides the obstacles: "
        "none, the robots parked on their targets, or all (moving ones at their current "
        "velocity) (default: none)")
    parser.add_argument(
        "--filter-until", choices=UNTIL_CHOICES, default=None,
        help="with --safety-filter: hold each command's straight line over all STEPS, or only "
        "until it brings the robot onto a free target, where the simulator parks it and what "
        "the line meets beyond is never met (as `hrmr train --teacher-until`) (default: "
        "horizon)")


def safety_filter_flags(args: argparse.Namespace) -> tuple[int, str, str]:
    """The checked (steps, robots, until) of `add_safety_filter_flags`."""
    from policies.safety_filter import MAX_HORIZON

    if not 0 <= args.safety_filter <= MAX_HORIZON:
        raise CommandError(f"--safety-filter must be 0 (off) or 1 to {MAX_HORIZON} steps, got "
                           f"{args.safety_filter}")
    if args.filter_robots is not None and not args.safety_filter:
        raise CommandError("--filter-robots needs --safety-filter STEPS")
    if args.filter_until is not None and not args.safety_filter:
        raise CommandError("--filter-until needs --safety-filter STEPS")
    return args.safety_filter, args.filter_robots or "none", args.filter_until or "horizon"


def renamed_flag(parser: argparse.ArgumentParser, old: str, new: str) -> None:
    """Refuse `old` with "OLD is now NEW" (hidden from --help)."""
    parser.add_argument(old, action=_Renamed, new=new, dest=f"_renamed_{old.strip('-')}",
                        default=argparse.SUPPRESS)


def not_implemented(issue: int):
    """Handler for a subcommand whose issue has not landed yet: says so plainly, exits non-zero."""

    def handler(args: argparse.Namespace) -> int:
        raise CommandError(
            f"`hrmr {args.command}` is not implemented yet (tracked in issue {issue})."
        )

    return handler
