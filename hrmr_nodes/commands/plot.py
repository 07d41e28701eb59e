"""`hrmr plot`: trajectories (Fig. 8 style) and learning curves (Fig. 4 style)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hrmr_nodes.commands import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plot",
        help="draw trajectories from an episode record or MCAP, or learning curves from logs",
        description="Trajectory pictures in the paper's Fig. 8 style and reward curves.",
    )
    parser.add_argument(
        "record", type=Path,
        help="episode record JSON (as written by `hrmr eval --plot DIR`), or an eval JSON "
        "whose records carry trajectories",
    )
    parser.add_argument("--episode", type=int, default=None,
                        help="episode id to draw when the file holds several records")
    parser.add_argument("--out", type=Path, default=None, help="PNG path (default: beside it)")
    parser.add_argument("--title", default="", help="title prefix")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from sim_node.plotting import plot_episode

    if args.record.suffix == ".mcap":
        raise CommandError("plotting from MCAP comes with the ROS runtime issue; use a JSON record")
    try:
        data = json.loads(args.record.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CommandError(f"cannot read {args.record}: {err}") from err
    records = data.get("records", [data])
    records = [r for r in records if "trajectory" in r]
    if args.episode is not None:
        records = [r for r in records if r.get("episode_id") == args.episode]
    if not records:
        raise CommandError(f"{args.record}: no episode record with a trajectory found")
    out = args.out or args.record.with_suffix(".png")
    plot_episode(records[0], out, title=args.title)
    print(f"wrote {out}")
    return 0
