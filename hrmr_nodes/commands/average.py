"""`hrmr average`: the mean of several fine-tunes' weights, as one policy (a model soup)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hrmr_nodes.commands import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "average",
        help="average the weights of fine-tunes of one policy into one policy (a model soup)",
        description="Write the uniform mean of the given checkpoints' weights as a policy "
        "that `hrmr eval`, `hrmr run` and `hrmr launch` read and `hrmr train --init-from` "
        "trains on. The checkpoints must be fine-tunes of one starting policy (runs with "
        "--init-from the same file): the mean of unrelated runs is no policy. They must "
        "share a model config; the output records each one's path and sha256 and has no "
        "optimizer state (it cannot be resumed).",
        epilog="Example: hrmr average --out runs/soup.pt "
        "policies/training/hrmr-navi-scal-G3{0,1,2,3,4,5}.pt",
    )
    parser.add_argument("checkpoints", type=Path, nargs="+",
                        help="two or more `hrmr train` checkpoints (fine-tunes of one policy)")
    parser.add_argument("--out", type=Path, required=True,
                        help="where the averaged checkpoint goes (written atomically)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from policies.checkpoint import CheckpointError, save_checkpoint
    from policies.weight_average import average_checkpoints

    if args.out.resolve() in {p.resolve() for p in args.checkpoints}:
        raise CommandError(f"--out {args.out} is one of the inputs; write the mean elsewhere")
    try:
        mean = average_checkpoints(args.checkpoints)
    except CheckpointError as err:
        raise CommandError(str(err)) from err
    save_checkpoint(args.out, mean)
    sources = mean["averaged_from"]
    print(f"wrote {args.out}: the mean of {len(sources)} policies' weights")
    for source in sources:
        start = source["init_from_sha256"][:12] or "not recorded"
        print(f"  {source['path']}  seed {source['seed']}, {source['steps']:,} steps, "
              f"sha256 {source['sha256'][:12]}, start {start}")
    if not all(source["init_from_sha256"] for source in sources):
        print("note: not every input records the policy it started from (runs saved before "
              "2026-12-24); that they are fine-tunes of one policy is unchecked")
    return 0
