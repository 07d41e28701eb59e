"""What the policy-analysis tools (`extra_time`, `obstacle_hits`, `speed_profile`) share: the
command line and the seeded square_crossing evaluation set-up, so that each tool reads the
same episodes for the same flags."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.controller import load_controller  # noqa: E402
from sim_node.config import ConfigError, ScenarioConfig  # noqa: E402
from sim_node.orca_baseline import OrcaController  # noqa: E402


def policy_parser(doc: str, episodes: int | None) -> argparse.ArgumentParser:
    """POLICY --robots N [--episodes] [--seed 777], described by the tool's docstring;
    episodes=None: no --episodes (a tool that runs env steps, which argparse then refuses)."""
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
    if args.policy == "orca":
        return cfg, OrcaController(cfg.robot_orca)
    return cfg, load_controller(args.policy)
