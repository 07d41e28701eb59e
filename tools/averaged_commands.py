"""Several policies driving as one: their commands averaged at every step, their targets voted.

    .venv/bin/python tools/averaged_commands.py POLICY POLICY [POLICY ...] --robots N
        [--scenario scalability] [--episodes 500] [--seed 777] [--json OUT]

Why (issue 11): the fine-tunes of scal-v9 fail largely different episodes
(`tools/paired_outcomes.py`), so a team that pooled them might fail fewer.  At every step each
policy acts on the same observations (deterministic, as `hrmr eval`); the speeds and heading
changes are averaged, and each robot takes the target most policies chose (ties: the first
policy's).  The episodes are `hrmr eval`'s for the same scenario and seed, and --json writes
the same fields, so `paired_outcomes.py` compares the result with each policy's own run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.controller import load_controller  # noqa: E402
from sim_node.config import ConfigError, ScenarioConfig  # noqa: E402
from sim_node.evaluate import evaluate  # noqa: E402


class AveragedCommands:
    """The controllers' mean speed and heading change; each robot's most chosen target."""

    def __init__(self, members: list):
        self.members = members

    def reset(self, env) -> None:
        for member in self.members:
            member.reset(env)

    def act(self, env, obs):
        outs = [member.act(env, obs) for member in self.members]
        speed = np.mean([o[0] for o in outs], axis=0).astype(np.float32)
        turn = np.mean([o[1] for o in outs], axis=0).astype(np.float32)
        chosen = np.stack([o[2] for o in outs])  # (K, B, N)
        options = np.arange(int(chosen.max()) + 1)[:, None, None, None]
        votes = (chosen[None] == options).sum(axis=1).astype(np.float64)  # (T, B, N)
        votes += 0.5 * (options[:, 0] == chosen[0][None])  # ties: the first policy's
        return speed, turn, votes.argmax(axis=0).astype(np.int64)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+", help="checkpoints written by `hrmr train`")
    parser.add_argument("--robots", type=int, required=True)
    parser.add_argument("--scenario", default="scalability", help="built-in (%(default)s)")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--json", type=Path, default=None, help="write `hrmr eval --json`'s fields")
    args = parser.parse_args()
    if len(args.policies) < 2:
        parser.error("give two or more policies to average")
    torch.set_num_threads(1)
    try:
        cfg = ScenarioConfig.builtin(args.scenario).replace(num_robots=args.robots)
    except ConfigError as err:
        parser.error(f"--scenario / --robots: {err}")
    members = []
    for path in args.policies:
        try:
            members.append(load_controller(path))
        except ValueError as err:
            parser.error(str(err))
    result = evaluate(AveragedCommands(members), cfg, args.episodes, args.seed)
    metrics = dict(result.metrics, records=result.records, scenario=args.scenario,
                   robots=args.robots, obstacles=cfg.num_obstacles, seed=args.seed,
                   episodes=args.episodes, policy=args.policies)
    kinds = metrics["collision_with"]
    print(f"{len(members)} policies averaged, {args.scenario}, N = {args.robots}, seed "
          f"{args.seed}, {args.episodes} episodes: success {metrics['success_rate']:.3f}, "
          f"collisions obstacle {kinds.get('obstacle', 0.0):.3f} / parked robot "
          f"{kinds.get('parked robot', 0.0):.3f} / robot {kinds.get('robot', 0.0):.3f}, timeouts "
          f"{metrics['timeout_rate']:.3f}, extra time {metrics['extra_time_mean']:.2f} s")
    if args.json is not None:
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(metrics))
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
