"""`hrmr launch`: the decentralised runtime (simulator, one node per robot, recorder) over ROS 2."""

from __future__ import annotations

import argparse
from pathlib import Path

from hrmr_nodes.commands import (
    CommandError,
    add_safety_filter_flags,
    renamed_flag,
    safety_filter_flags,
)

DEFAULT_POLICY_NAMES = (
    "hrmr-navi-v8.pt", "hrmr-navi-v7.pt", "hrmr-navi-v6.pt", "hrmr-navi-v5.pt",
    "hrmr-navi-v4.pt", "hrmr-navi-v3.pt", "hrmr-navi-r5-v2.pt", "hrmr-navi-r5.pt",
    "hrmr-navi-r3.pt")


def add_launch_arguments(parser: argparse.ArgumentParser, episodes: int = 3,
                         robots: int = -1) -> None:
    """The flags of `hrmr launch` (shared with `hrmr run`, whose main job is 5 robots)."""
    parser.add_argument("--policy", type=Path, default=None,
                        help="policy checkpoint (default: the shipped one in "
                        "policies/checkpoints/)")
    parser.add_argument("--robots", type=int, default=robots,
                        help="number of robots N (default: " + (
                            "the scenario's)" if robots < 0 else f"{robots})"))
    parser.add_argument("--obstacles", type=int, default=-1,
                        help="moving obstacles M (default: the scenario's; square_crossing "
                        "has as many as robots)")
    parser.add_argument("--static-obstacles", type=int, default=-1,
                        help="static obstacles (default: the scenario's)")
    parser.add_argument("--scenario", default="square_crossing",
                        help="built-in scenario (square_crossing, circle_crossing, hybrid, "
                        "scalability)")
    parser.add_argument("--scenario-file", type=Path, default=None,
                        help="YAML of scenario parameters applied on top of --scenario")
    parser.add_argument("--set", dest="scn_set", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="any scenario parameter, dotted for nested ones (e.g. "
                        "reward.alpha=0.3); repeatable; over --scenario-file and the counts")
    parser.add_argument("--episodes", type=int, default=episodes,
                        help=f"episodes to run ({episodes})")
    parser.add_argument("--seed", type=int, default=0,
                        help="evaluation seed: episode k is episode k of `hrmr eval --seed`")
    parser.add_argument("--first-episode", type=int, default=0, help="first episode id (0)")
    parser.add_argument("--record", type=Path, default=None,
                        help="record everything: a rosbag2 folder (metadata.yaml + MCAP), or "
                        "a bare FILE.mcap")
    parser.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None,
                        metavar="PORT",
                        help="serve the run live to the Foxglove app over WebSocket (markers, "
                        "odometry, obstacles, clock) on PORT (default when given: 8765, "
                        "Foxglove's own)")
    parser.add_argument("--foxglove-host", default="127.0.0.1",
                        help="address the live view listens on (%(default)s; 0.0.0.0 to be "
                        "reached from other machines)")
    parser.add_argument("--single-process", action="store_true",
                        help="all nodes in this process on one executor")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID (default: a free one in 1..101); refused when "
                        "another participant on this machine uses it, unless --force-domain")
    parser.add_argument("--insecure", action="store_true",
                        help="no message authentication: nothing is tagged or checked, so any "
                        "node on the domain can steer robots or fake results (the summary says "
                        "so); default: a fresh keyring per run, every message tagged")
    parser.add_argument("--keyring", type=Path, default=None, metavar="DIR",
                        help="use this keyring folder (public.json, master.key, one NAME.key "
                        "per node; a remote robot needs public.json and its own key) instead "
                        "of a fresh one")
    parser.add_argument("--force-domain", action="store_true",
                        help="use --domain-id even when it is in use (e.g. to join your own "
                        "viewer or probe started on it first)")
    parser.add_argument("--ros-params", type=Path, default=None,
                        help="ROS 2 parameters YAML passed to every node (--params-file); the "
                        "flags above win over it, in both process modes")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep (default) or fixed-rate real time")
    parser.add_argument("--step-deadline", type=float, default=2.0,
                        help="lockstep: seconds to wait for commands before holding a robot")
    parser.add_argument("--hop-deadline", type=float, default=0.5,
                        help="seconds a robot waits for its neighbours' messages per hop")
    parser.add_argument("--stochastic", action="store_true",
                        help="sample actions instead of taking the most likely ones")
    add_safety_filter_flags(parser, "each robot node (not with --train)")
    parser.add_argument("--json", type=Path, default=None,
                        help="write metrics and episode records to this JSON file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    for old, new in (("--params", "--ros-params (a ROS 2 parameters YAML) or --scenario-file "
                                  "(scenario YAML)"),
                     ("--results", "--json"), ("--quiet", "--no-progress")):
        renamed_flag(parser, old, new)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "launch",
        help="start simulator, robot nodes and recorder over ROS 2 and run episodes",
        description="Starts the simulator and one node per robot (each its own process, or "
        "all in one with --single-process) on an isolated ROS domain, runs the seeded "
        "episodes in lockstep, prints the results and exits non-zero if a node failed.",
    )
    add_launch_arguments(parser)
    parser.add_argument("--train", action="store_true",
                        help="distributed training: robots sample and publish Transitions, "
                        "a trainer node runs MEPPO updates and publishes PolicyUpdates; "
                        "--policy is the checkpoint to start from")
    parser.add_argument("--steps-per-update", type=int, default=64,
                        help="--train: complete steps (all robots of a step) per update (64)")
    parser.add_argument("--train-output", type=Path, default=Path("runs/ros_train.pt"),
                        help="--train: checkpoint written after every update "
                        "(runs/ros_train.pt)")
    parser.add_argument("--groups", type=int, default=1, metavar="K",
                        help="--train: K simulator groups (a simulator and its robots each, "
                        "topics under /env_<k>) feed the one trainer; group k runs episodes "
                        "k * --episodes onwards (1: no /env_<k> prefix)")
    parser.add_argument("--unpaced", action="store_true",
                        help="--train: simulators step on without waiting for the trainer "
                        "(default: each waits for the next policy version once it has "
                        "stepped its share, steps-per-update / K + 2, of an update)")
    hosts = parser.add_argument_group(
        "training across hosts", "one trainer host and one host per simulator group, on one "
        "ROS domain: the same --keyring, --run-id, --groups and --episodes everywhere; start "
        "the trainer first. Discovery must reach the other hosts: export "
        "ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (the default here is LOCALHOST)")
    hosts.add_argument("--trainer-only", action="store_true",
                       help="--train: start only the trainer, reading all --groups; it sends "
                       "checkpoints inline (robots elsewhere cannot read its files)")
    hosts.add_argument("--group", type=int, default=None, metavar="k",
                       help="--train: start only simulator group k of --groups (its simulator "
                       "and robots); the trainer runs on another host")
    hosts.add_argument("--run-id", type=int, default=0,
                       help="the run's id in every message (default: a fresh one; hosts of "
                       "one run must give the same)")
    parser.set_defaults(handler=run)


def default_policy() -> Path:
    """The shipped policy `make run` uses: the newest of DEFAULT_POLICY_NAMES present, else
    any shipped one."""
    import policies

    folder = Path(policies.__file__).parent / "checkpoints"
    for name in DEFAULT_POLICY_NAMES:
        if (folder / name).is_file():
            return folder / name
    candidates = sorted(folder.glob("*.pt"))
    if not candidates:
        raise CommandError(f"no shipped policy in {folder}; pass --policy PATH "
                           "(train one with `hrmr train`)")
    return candidates[0]


def config_from_args(args: argparse.Namespace):
    from hrmr_nodes.launcher import LaunchConfig

    if args.episodes < 1:
        raise CommandError("--episodes must be >= 1")
    if args.foxglove is not None and not 1 <= args.foxglove <= 65535:
        raise CommandError(f"--foxglove must be a port in 1..65535, got {args.foxglove}")
    safety_filter, filter_robots, filter_until = safety_filter_flags(args)
    if args.safety_filter and getattr(args, "train", False):
        raise CommandError("--safety-filter is not for --train: a Transition must carry the "
                           "command the robot sampled")
    for flag, value, least in (("--robots", args.robots, 1), ("--obstacles", args.obstacles, -1),
                               ("--static-obstacles", args.static_obstacles, -1)):
        if value < least and value != -1:
            raise CommandError(f"{flag} must be >= {max(least, 0)} (or -1 for the scenario's), "
                               f"got {value}")
    return LaunchConfig(
        policy=args.policy or default_policy(), robots=args.robots, obstacles=args.obstacles,
        static_obstacles=args.static_obstacles, scenario=args.scenario,
        scenario_file=args.scenario_file, episodes=args.episodes, seed=args.seed,
        first_episode=args.first_episode, record=args.record,
        single_process=args.single_process, domain_id=args.domain_id,
        force_domain=args.force_domain, insecure=args.insecure, keyring=args.keyring,
        scenario_overrides=_overrides(args.scn_set),
        params_file=args.ros_params, mode=args.mode, step_deadline=args.step_deadline,
        hop_deadline=args.hop_deadline, stochastic=args.stochastic, quiet=args.no_progress,
        safety_filter=safety_filter, filter_robots=filter_robots, filter_until=filter_until,
        foxglove_port=args.foxglove, foxglove_host=args.foxglove_host,
        **_train_options(args),
    )


def _overrides(items: list[str]) -> dict:
    """--set KEY=VALUE items as a nested mapping (checked when the scenario is built)."""
    from sim_node.config import ConfigError, set_items_to_dict

    try:
        return set_items_to_dict(items)
    except ConfigError as err:
        raise CommandError(str(err)) from None


def _train_options(args: argparse.Namespace) -> dict:
    if not getattr(args, "train", False):
        if getattr(args, "groups", 1) != 1 or getattr(args, "trainer_only", False) or getattr(
                args, "group", None) is not None:
            raise CommandError("--groups, --group and --trainer-only are for --train")
        return {}
    if args.steps_per_update < 1:
        raise CommandError("--steps-per-update must be >= 1")
    if args.groups < 1:
        raise CommandError(f"--groups must be >= 1, got {args.groups}")
    remote = args.trainer_only or args.group is not None
    if args.trainer_only and args.group is not None:
        raise CommandError("--trainer-only and --group are for different hosts: give one")
    if args.group is not None and not 0 <= args.group < args.groups:
        raise CommandError(f"--group must be in 0..{args.groups - 1} (--groups {args.groups}), "
                           f"got {args.group}")
    if remote and (args.keyring is None and not args.insecure or args.run_id == 0
                   and not args.insecure):
        raise CommandError("--trainer-only/--group: every host needs the same --keyring and "
                           "--run-id (or --insecure everywhere)")
    if args.groups > 1 and args.single_process:
        raise CommandError("--groups > 1 runs one process per node: leave out --single-process")
    return {"train": True, "steps_per_update": args.steps_per_update,
            "train_output": args.train_output, "groups": args.groups,
            "trainer_only": args.trainer_only, "only_group": args.group, "run_id": args.run_id,
            "paced": not args.unpaced}


def launch_and_report(cfg, results_path: Path | None):
    """Run, print the node reports and the metrics table; returns the LaunchResult."""
    from hrmr_nodes.launcher import launch, metrics_of, write_results
    from sim_node.evaluate import format_table

    try:
        result = launch(cfg)
    except (ValueError, FileNotFoundError) as err:
        raise CommandError(str(err)) from err
    for line in result.node_reports:
        print(line)
    metrics = metrics_of(result.records) if result.records else {}
    ran = cfg.resolved_scenario()
    metrics.update(scenario=ran.scenario, robots=ran.num_robots, obstacles=ran.n_obstacles,
                   seed=cfg.seed)
    mode = "one process" if cfg.single_process else "one process per node"
    print(format_table(metrics, title=f"ROS 2 run ({mode}, domain {result.domain_id}, "
                                      f"{result.wall_s:.1f} s)"))
    if cfg.record is not None:
        if any(f.startswith("recorder") for f in result.failures):
            print(f"the recorder died: {cfg.record} is incomplete; `hrmr bag recover "
                  f"{cfg.record} FIXED.mcap` writes a complete file of what it had flushed")
        else:
            print(f"recorded {cfg.record}")
    if result.log_dir is not None:
        print(f"node logs in {result.log_dir}/")
    if cfg.insecure:
        print("INSECURE: messages were neither tagged nor checked (--insecure)")
    if results_path is not None:
        write_results(results_path, cfg, result)
        print(f"wrote {results_path}")
    for failure in result.failures:
        print(f"FAILED: {failure}")
    return result


def run(args: argparse.Namespace) -> int:
    result = launch_and_report(config_from_args(args), args.json)
    return result.exit_code
