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
from sim_node.config import ScenarioConfig  # noqa: E402
from sim_node.orca_baseline import OrcaController  # noqa: E402


def policy_parser(doc: str, episodes: int) -> argparse.ArgumentParser:
    """POLICY --robots N [--episodes] [--seed 777], described by the tool's docstring."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("policy", help="checkpoint, or `orca` for the ORCA baseline")
    parser.add_argument("--robots", type=int, required=True)
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--seed", type=int, default=777)
    return parser


def scenario_and_controller(args: argparse.Namespace):
    """Table II's scenario at N = M = args.robots and the controller of args.policy, on one
    torch thread (the tools run beside training)."""
    torch.set_num_threads(1)
    cfg = ScenarioConfig.builtin("square_crossing").replace(
        num_robots=args.robots, num_obstacles=args.robots)
    if args.policy == "orca":
        return cfg, OrcaController(cfg.robot_orca)
    return cfg, load_controller(args.policy)
