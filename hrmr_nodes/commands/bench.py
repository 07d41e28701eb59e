"""`hrmr bench <what>`: benchmarks that print their figures and the machine they ran on.

Each benchmark lives beside the code it measures and exposes `add_arguments(parser)` and
`run(args) -> dict`; this module only wires them to the CLI and writes `--json`.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from hrmr_nodes.commands import CommandError

# name -> (module, one-line help)
BENCHMARKS = {
    "msgs": ("hrmr_nodes.bench_msgs", "CommMessage exchange between two processes over Fast DDS"),
    "env": ("sim_node.benchmark", "batched environment steps/s, side by side with VMAS"),
    "train": ("policies.benchmark", "training iteration steps/s and one robot's decision latency"),
    "ros": ("hrmr_nodes.bench_ros", "lockstep steps/s and latency of the ROS runtime"),
    "auth": ("hrmr_nodes.bench_auth", "signing and verifying messages (Ed25519) next to HMAC"),
    "train-ros": ("hrmr_nodes.bench_train_ros",
                  "distributed training over ROS 2: trainer throughput per simulator-group count"),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="benchmarks: " + ", ".join(BENCHMARKS),
        description="Each benchmark prints its figures and the machine it ran on; "
        "--json PATH writes them too.",
    )
    kinds = parser.add_subparsers(dest="benchmark", metavar="<benchmark>", required=True)
    for name, (module_name, help_text) in BENCHMARKS.items():
        sub = kinds.add_parser(name, help=help_text, description=help_text)
        sub.add_argument("--json", type=Path, default=None, help="also write the figures here")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            sub.set_defaults(handler=_missing(name, module_name))
            continue
        module.add_arguments(sub)
        sub.set_defaults(handler=_runner(module))


def _runner(module):
    def handler(args: argparse.Namespace) -> int:
        try:
            figures = module.run(args)
        except ValueError as err:  # the benchmarks' checks of their flags: one line, exit 2
            raise CommandError(str(err)) from None
        if args.json is not None:
            write_json_atomic(args.json, figures)
            print(f"wrote {args.json}")
        return 0

    return handler


def _missing(name: str, module_name: str):
    def handler(args: argparse.Namespace) -> int:
        raise CommandError(f"benchmark {name!r} is not implemented yet ({module_name} missing)")

    return handler


def write_json_atomic(path: Path, data: dict) -> None:
    """Write JSON through a temporary file and a rename, so no reader sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
