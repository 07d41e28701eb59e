"""`hrmr bag`: tools for recorded MCAP bags (`recover`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hrmr_nodes.commands import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bag", help="recorded bags: recover one whose recorder died, verify its tags",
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
    recover.add_argument("input", type=Path, help="the damaged .mcap (or its rosbag2 folder)")
    recover.add_argument("output", type=Path, help="the complete .mcap to write")
    recover.set_defaults(handler=_recover)
    verify = tools.add_parser(
        "verify", help="check every tagged message of a bag against the run's keyring",
        description="Every hrmr_msgs message in BAG must carry valid tags (HMAC per link) "
        "of the node allowed on its topic, all of one launch, with growing sequence numbers. "
        "Needs the keyring's master.key. Prints the counts per topic; exit 1 if anything is "
        "refused.",
    )
    verify.add_argument("bag", type=Path, help="the recording: rosbag2 folder or .mcap")
    verify.add_argument("--keyring", type=Path, required=True,
                        help="the run's keyring folder (RUN_logs/keyring by default)")
    verify.set_defaults(handler=_verify)


def _recover(args: argparse.Namespace) -> int:
    from hrmr_nodes.bag_recover import recover_bag
    from hrmr_nodes.bag_writer import bag_file

    source = bag_file(args.input)
    if not source.is_file():
        raise CommandError(f"input: no such file {source}")
    try:
        report = recover_bag(source, args.output)
    except (OSError, ValueError) as err:
        raise CommandError(str(err)) from err
    print(f"wrote {args.output}: {report.messages} messages on {report.channels} channels "
          f"(input read until: {report.stopped_at})")
    return 0


def _verify(args: argparse.Namespace) -> int:
    from hrmr_msgs_py.auth import KeyringError
    from hrmr_nodes.bag_verify import NOBODY, verify_bag
    from hrmr_nodes.bag_writer import bag_file

    if not bag_file(args.bag).is_file():
        raise CommandError(f"bag: no such file {bag_file(args.bag)}")
    try:
        counts = verify_bag(args.bag, args.keyring)
    except KeyringError as err:
        raise CommandError(str(err)) from err
    refused = 0
    for topic in sorted(counts):
        parts = ", ".join(f"{reason} {n}" for reason, n in sorted(counts[topic].items()))
        print(f"{topic}: {parts}")
        refused += sum(n for reason, n in counts[topic].items() if reason not in ("ok", NOBODY))
    print("every signed message verified" if not refused and counts
          else f"{refused} message(s) refused" if refused else "no tagged message in the bag")
    return 1 if refused or not counts else 0
