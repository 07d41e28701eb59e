"""`hrmr eval`: evaluate a policy or a baseline on seeded episodes."""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

from hrmr_nodes.commands import (
    CommandError,
    add_safety_filter_flags,
    renamed_flag,
    safety_filter_flags,
    threads_flag,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    from sim_node.config import add_scenario_arguments

    parser = subparsers.add_parser(
        "eval",
        help="evaluate a policy checkpoint or the ORCA baseline on seeded episodes",
        description="Success/collision/timeout rates, extra time and reward on seeded episodes. "
        "Episode k of --seed S is the same episode for every policy and batch size.",
    )
    parser.add_argument(
        "--policy",
        required=True,
        help="`orca` (RVO2 baseline) or a checkpoint PATH (loaded by policies.controller)",
    )
    parser.add_argument(
        "--orca-assignment", choices=("optimal", "nearest", "paired"), default="optimal",
        help="with --policy orca: how robots pick targets: optimal = centralised assignment "
        "over all true positions (an oracle), nearest = each robot its nearest free target "
        "every step, paired = each robot its own generated target (default: %(default)s)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="number of episodes")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed")
    parser.add_argument("--batch-size", type=int, default=64, help="episodes stepped at once")
    parser.add_argument(
        "--stochastic", action="store_true", help="sample the policy's actions (default: mean)"
    )
    add_safety_filter_flags(parser, "the evaluation")
    parser.add_argument("--json", type=Path, default=None, help="write metrics and records here")
    parser.add_argument(
        "--plot", type=Path, default=None, metavar="DIR",
        help="save trajectory PNGs (and their records) of the first --plot-episodes episodes",
    )
    parser.add_argument("--plot-episodes", type=int, default=3, help="episodes to plot")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch threads (1: the model's small batched ops gain nothing from more, and "
        "spinning threads cost ~100x when another process uses the cores; 0: every core)",
    )
    parser.add_argument(
        "--workers", type=int, default=1,
        help="processes stepping the batches side by side (e.g. one per core, with --threads "
        "1); the episodes and their records are those of one process (default: %(default)s)",
    )
    add_scenario_arguments(parser)
    renamed_flag(parser, "--params", "--scenario-file")
    parser.set_defaults(handler=run)


def load_controller(policy: str, deterministic: bool, orca_assignment: str = "optimal"):
    """The Controller for `--policy`: the ORCA baseline or a checkpoint via policies."""
    if policy == "orca":
        from sim_node.orca_baseline import OrcaController

        return OrcaController(assignment=orca_assignment)
    if not Path(policy).exists():
        raise CommandError(f"--policy: no such checkpoint {policy!r} (or use `orca`)")
    try:
        from policies.controller import load_controller as load_policy
    except ImportError as err:
        raise CommandError(f"--policy {policy}: cannot load policies.controller ({err})") from err
    try:
        return load_policy(policy, deterministic=deterministic)
    except (OSError, ValueError, KeyError, RuntimeError) as err:
        raise CommandError(f"--policy {policy}: cannot load the checkpoint ({err})") from err


def filtered(controller, safety_filter: int, filter_robots: str = "none",
             filter_until: str = "horizon"):
    """`controller` behind the safety filter of `--safety-filter` (0: as it is)."""
    if safety_filter == 0:
        return controller
    from policies.safety_filter import SafetyFilteredController

    return SafetyFilteredController(controller, safety_filter, robots=filter_robots,
                                    until_arrival=filter_until == "arrival")


def worker_controller(policy: str, deterministic: bool, orca_assignment: str, threads: int,
                      safety_filter: int = 0, filter_robots: str = "none",
                      filter_until: str = "horizon"):
    """The controller of one `--workers` process, with the parent's torch threads (a thread
    count changes the last bits of a policy's actions)."""
    import torch

    torch.set_num_threads(threads)
    return filtered(load_controller(policy, deterministic, orca_assignment), safety_filter,
                    filter_robots, filter_until)


def run(args: argparse.Namespace) -> int:
    from sim_node.config import ConfigError, scenario_from_args
    from sim_node.evaluate import evaluate, format_table

    if args.episodes < 1:
        raise CommandError("--episodes must be >= 1")
    if args.batch_size < 1:
        raise CommandError("--batch-size must be >= 1")
    try:
        config = scenario_from_args(args)
    except ConfigError as err:
        raise CommandError(str(err)) from err
    args.threads = threads_flag(args.threads)
    if args.workers < 1:
        raise CommandError("--workers must be >= 1")
    args.safety_filter, args.filter_robots, args.filter_until = safety_filter_flags(args)
    import torch

    torch.set_num_threads(args.threads)
    controller = filtered(load_controller(args.policy, deterministic=not args.stochastic,
                                          orca_assignment=args.orca_assignment),
                          args.safety_filter, args.filter_robots, args.filter_until)
    n_plot = args.plot_episodes if args.plot is not None else 0
    start = time.perf_counter()
    try:
        result = evaluate(
            controller, config, args.episodes, args.seed, batch_size=args.batch_size,
            record_trajectories=n_plot, progress=not args.no_progress, workers=args.workers,
            make_controller=functools.partial(
                worker_controller, args.policy, not args.stochastic, args.orca_assignment,
                args.threads, args.safety_filter, args.filter_robots, args.filter_until),
        )
    except ConfigError as err:
        raise CommandError(str(err)) from err
    wall = time.perf_counter() - start
    metrics = dict(result.metrics, policy=args.policy, deterministic=not args.stochastic,
                   safety_filter=args.safety_filter,
                   filter_robots=args.filter_robots if args.safety_filter else None,
                   filter_until=args.filter_until if args.safety_filter else None,
                   wall_s=round(wall, 3))
    print(format_table(metrics, title=f"policy {args.policy}"))
    print(f"({wall:.1f} s)")
    if args.plot is not None:
        from sim_node.plotting import plot_episode

        args.plot.mkdir(parents=True, exist_ok=True)
        for rec in result.records:
            if "trajectory" not in rec:
                continue
            stem = args.plot / f"episode_{rec['episode_id']:04d}"
            stem.with_suffix(".json").write_text(json.dumps(rec) + "\n")
            plot_episode(rec, stem.with_suffix(".png"), title=f"{args.policy}: {config.scenario}")
            print(f"wrote {stem.with_suffix('.png')}")
    if args.json is not None:
        from hrmr_nodes.commands.bench import write_json_atomic

        records = [{k: v for k, v in r.items() if k != "trajectory"} for r in result.records]
        write_json_atomic(
            args.json, dict(metrics, config=config.to_dict(), records=records)
        )
        print(f"wrote {args.json}")
    return 0
