"""`hrmr keyring`: a run's keyring made ahead, for runs whose nodes are on several machines."""

from __future__ import annotations

import argparse
from pathlib import Path

from hrmr_nodes.commands import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "keyring", help="make a keyring for a run spread over several machines",
        description="Writes a keyring folder (public.json, master.key, one NAME.key per node, "
        "mode 0600) for the simulator, trainer, launcher, recorder and ROBOTS robots, as "
        "`hrmr launch` makes one per run. Give every host of the run the same folder with "
        "--keyring (a host needs public.json and the keys of the nodes it runs), and the same "
        "--run-id. Simulator groups share the identities.",
    )
    parser.add_argument("folder", type=Path, help="the keyring folder to create")
    parser.add_argument("--robots", type=int, required=True, help="robots per group")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from hrmr_msgs_py.auth import PUBLIC_FILE, create_keyring
    from hrmr_nodes.launcher import keyring_identities

    if args.robots < 1:
        raise CommandError(f"--robots must be >= 1, got {args.robots}")
    if (args.folder / PUBLIC_FILE).exists():
        raise CommandError(f"{args.folder}: a keyring is already there (remove it first)")
    folder = create_keyring(args.folder, keyring_identities(args.robots))
    print(f"wrote {folder}: {', '.join(keyring_identities(args.robots))}")
    return 0
