"""`hrmr bag`: tools for recorded MCAP bags (`recover`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hrmr_nodes.commands import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bag", help="recorded bags: recover one whose recorder died",
        description="Tools for the MCAP bags `hrmr launch --record` writes.",
    )
    tools = parser.add_subparsers(dest="bag_command", metavar="<tool>", required=True)
    recover = tools.add_parser(
        "recover", help="rewrite a bag cut short (no summary/footer) as a complete one",
        description="Read IN with a streaming pass up to its first damaged record (a killed "
        "recorder's flushed chunks are intact) and write every schema, channel and message "
        "before it to OUT, with summary, index and footer, so `mcap`, rosbags and Foxglove "
        "read it (like `ros2 bag reindex`).",
    )
    recover.add_argument("input", type=Path, help="the damaged .mcap")
    recover.add_argument("output", type=Path, help="the complete .mcap to write")
    recover.set_defaults(handler=_recover)


def _recover(args: argparse.Namespace) -> int:
    from hrmr_nodes.bag_recover import recover_bag

    if not args.input.is_file():
        raise CommandError(f"input: no such file {args.input}")
    try:
        report = recover_bag(args.input, args.output)
    except (OSError, ValueError) as err:
        raise CommandError(str(err)) from err
    print(f"wrote {args.output}: {report.messages} messages on {report.channels} channels "
          f"(input read until: {report.stopped_at})")
    return 0
