"""What the policy-analysis tools (`extra_time`, `obstacle_hits`, `speed_profile`) share: the
command line and the seeded square_crossing evaluation set-up, so that each tool reads the
same episodes for the same flags."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.config import UNTIL_CHOICES  # noqa: E402
from policies.controller import load_controller  # noqa: E402
from sim_node.config import ConfigError, ScenarioConfig  # noqa: E402
from sim_node.orca_baseline import OrcaController  # noqa: E402


def policy_parser(doc: str, episodes: int | None,
                  safety_filter: bool = False) -> argparse.ArgumentParser:
    """POLICY --robots N [--episodes] [--seed 777], described by the tool's docstring;
    episodes=None: no --episodes (a tool that runs env steps, which argparse then refuses);
    safety_filter: also --safety-filter, --filter-robots and --filter-until, for a tool that
    reads only what the controller does (not its network)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("policy", help="checkpoint, or `orca` for the ORCA baseline")
    parser.add_argument("--robots", type=int, required=True)
    if episodes is not None:
        parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--scenario", default="square_crossing",
                        help="built-in scenario (%(default)s; e.g. scalability for Table VI)")
    parser.add_argument("--obstacles", type=int, default=None,
                        help="moving obstacles (default: as many as robots on square_crossing, "
                        "else the scenario's)")
    if not safety_filter:
        return parser
    parser.add_argument("--safety-filter", type=int, default=0, metavar="STEPS",
                        help="the policy behind the safety filter looking this many steps "
                        "ahead, as `hrmr eval --safety-filter` (0: the policy alone)")
    parser.add_argument("--filter-robots", default="none",
                        help="robots the safety filter avoids too, as `hrmr eval "
                        "--filter-robots` (%(default)s)")
    parser.add_argument("--filter-until", choices=UNTIL_CHOICES, default="horizon",
                        help="the safety filter's lines, as `hrmr eval --filter-until` "
                        "(%(default)s)")
    return parser


def scenario_and_controller(args: argparse.Namespace):
    """The scenario (Table II's at N = M = args.robots unless --scenario / --obstacles) and
    the controller of args.policy, on one torch thread (the tools run beside training)."""
    torch.set_num_threads(1)
    try:
        base = ScenarioConfig.builtin(args.scenario)
    except ConfigError as err:
        raise SystemExit(f"--scenario: {err}") from err
    obstacles = args.obstacles if args.obstacles is not None else (
        args.robots if args.scenario == "square_crossing" else base.num_obstacles)
    cfg = base.replace(num_robots=args.robots, num_obstacles=obstacles)
    controller = (OrcaController(cfg.robot_orca) if args.policy == "orca"
                  else load_controller(args.policy))
    if getattr(args, "safety_filter", 0):
        from policies.safety_filter import SafetyFilteredController

        try:
            controller = SafetyFilteredController(
                controller, args.safety_filter, robots=args.filter_robots,
                until_arrival=args.filter_until == "arrival")
        except ValueError as err:
            raise SystemExit(f"--safety-filter: {err}") from err
    return cfg, controller
