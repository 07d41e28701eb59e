"""The `hrmr` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import importlib
import sys

from hrmr_nodes.commands import COMMAND_MODULES, CommandError


class _ShowsDefaults:
    """Every option's help ends with its default (issue 14): the value, or "the
    scenario's" for scenario flags left to the scenario; unless the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = (action.help or "").strip()
        default = action.default
        if (default is argparse.SUPPRESS or isinstance(default, bool) or action.nargs == 0
                or (isinstance(default, list | tuple) and not default)
                or "default" in text.lower() or "%(default)" in text
                or (default is not None and f"({_shown(default)})" in text)):
            return text
        if default is None:
            if action.dest.startswith("scn_"):
                return f"{text} (default: the scenario's)".strip()
            return text
        return f"{text} (default: {_shown(default)})".strip()


class DefaultsHelpFormatter(_ShowsDefaults, argparse.HelpFormatter):
    pass


class RawDescriptionDefaultsHelpFormatter(_ShowsDefaults, argparse.RawDescriptionHelpFormatter):
    pass


def _shown(default) -> str:
    return " ".join(map(str, default)) if isinstance(default, list | tuple) else str(default)


def _use_formatter(parser: argparse.ArgumentParser) -> None:
    """The formatter for this parser and every subcommand's, however deep.  An option with
    no help text gets one saying its default (argparse prints no line for an empty help)."""
    parser.formatter_class = {
        argparse.RawDescriptionHelpFormatter: RawDescriptionDefaultsHelpFormatter,
    }.get(parser.formatter_class, DefaultsHelpFormatter)
    for action in parser._actions:
        if action.option_strings and not action.help and not any(
                action.default is v for v in (None, False, True, argparse.SUPPRESS)):
            action.help = "(default: %(default)s)"
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _use_formatter(sub)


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
    _use_formatter(parser)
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
