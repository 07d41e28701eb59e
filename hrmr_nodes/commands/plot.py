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
        description="Trajectory pictures in the paper's Fig. 8 style from an episode record "
        "JSON (`hrmr eval --plot`, `hrmr eval --json`) or a recorded MCAP bag; or, with "
        "--curves, mean episode reward against steps from training CSV logs (Fig. 4 style).",
    )
    parser.add_argument(
        "record", type=Path, nargs="?",
        help="episode record JSON, eval JSON with trajectories, or a recorded .mcap",
    )
    parser.add_argument("--episode", type=int, default=None,
                        help="episode id to draw when the file holds several (default: first)")
    parser.add_argument("--curves", type=Path, nargs="+", default=None, metavar="LOG",
                        help="training CSV logs (hrmr train) to draw as reward curves")
    parser.add_argument("--labels", nargs="+", default=None, help="legend labels for --curves")
    parser.add_argument("-o", "--out", type=Path, default=None,
                        help="PNG path (default: beside the input)")
    parser.add_argument("--title", default="", help="title prefix")
    parser.set_defaults(handler=run)


def _records(path: Path) -> list[dict]:
    if path.suffix == ".mcap" or path.is_dir():  # a bag: MCAP file or rosbag2 folder
        from hrmr_nodes.bag_episodes import episodes_from_bag

        try:
            return episodes_from_bag(path)
        except OSError as err:
            raise CommandError(f"cannot read {path}: {err}") from err
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CommandError(f"cannot read {path}: {err}") from err
    records = data.get("records", [data]) if isinstance(data, dict) else []
    return [r for r in records if isinstance(r, dict) and "trajectory" in r]


def run(args: argparse.Namespace) -> int:
    if args.curves:
        from policies.curves import plot_curves

        out = args.out or args.curves[0].with_suffix(".png")
        try:
            plot_curves([str(p) for p in args.curves], str(out), labels=args.labels)
        except (OSError, ValueError, KeyError) as err:
            raise CommandError(f"cannot plot curves: {err}") from err
        print(f"wrote {out}")
        return 0
    if args.record is None:
        raise CommandError("give an episode record / MCAP file, or --curves LOG...")
    from sim_node.plotting import plot_episode

    records = _records(args.record)
    if args.episode is not None:
        records = [r for r in records if r.get("episode_id") == args.episode]
    if not records:
        raise CommandError(f"{args.record}: no episode with a trajectory found")
    suffix = ".png" if args.episode is None else f"_episode{args.episode}.png"
    out = args.out or args.record.with_name(args.record.stem + suffix)  # never latest.png twice
    plot_episode(records[0], out, title=args.title or args.record.name)
    print(f"wrote {out}")
    return 0
