"""The `hrmr` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import importlib
import sys

from hrmr_nodes.commands import COMMAND_MODULES, CommandError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hrmr",
        description="HRMR-Navi: decentralised multi-robot navigation on ROS 2 Jazzy "
        "(hierarchical relational graph policy, attention communication, MEPPO).",
        epilog="Run `hrmr <command> --help` for the options of one command.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="<command>", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"hrmr_nodes.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except CommandError as err:
        print(f"hrmr {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hrmr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
