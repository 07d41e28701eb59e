"""Can a robot that sees only the obstacles' current velocities avoid the hits that end Table VI's
episodes? (issue 11: are the obstacle hits of scal-v7 avoidable at all?)

    .venv/bin/python tools/reactive_shield.py POLICY.pt --robots N --scenario scalability
        [--episodes 500] [--seed 777] [--horizon 8] [--margin 0.0] [--prediction constant]
        [--until horizon|arrival|both] [--grid 5x9]

A reactive filter sits after the policy.  At every step each active robot's action is checked:
the robot is moved straight on at the action's new heading and speed for `--horizon` steps,
each obstacle it can see (within the detection range) straight on at its current velocity
(`--prediction constant`, what the robot observes) or along its true future path
(`--prediction true`, which no robot knows: obstacles never see the robots, so the simulator
has it in advance).  If that line touches an obstacle (gap below `--margin`), the action is
replaced by the one of a grid of speeds and heading changes that touches nothing for the
longest (contact first; among equals, the margin), nearest the policy's velocity among
those.  The policy still chooses the targets.

`--until arrival` ends each line where it brings the robot onto a free target (there the env
parks it, and what the line would meet beyond is never met); `both` prints a row for each.

The episodes are the same with and without the filter (seeded evaluation), so the printed
rows compare outcome by outcome: if the filter removes most obstacle hits, they were avoidable
by a robot with only what the policy observes (and a fixed, hand-written rule), so the
policy, not the scenario, is what falls short.
"""

from __future__ import annotations

from analysis_setup import policy_parser, scenario_and_controller

from policies.config import UNTIL_CHOICES
from policies.safety_filter import (
    MAX_HORIZON,
    PREDICTIONS,
    ROBOT_CHOICES,
    SafetyFilteredController,
    grid_name,
    parse_grid,
)
from sim_node.evaluate import evaluate


def _summary(metrics: dict) -> dict[str, float]:
    """The evaluation's rates, with its collision shares by kind."""
    kinds = metrics["collision_with"]
    return {"success": metrics["success_rate"], "timeout": metrics["timeout_rate"],
            **{k: kinds.get(k, 0.0) for k in ("obstacle", "robot", "parked robot")},
            "extra time [s]": metrics["extra_time_mean"]}


def main() -> int:
    parser = policy_parser(__doc__, episodes=500)
    parser.add_argument("--horizon", type=int, default=8, help="steps looked ahead (%(default)s)")
    parser.add_argument("--margin", type=float, default=0.0,
                        help="gap below which a predicted pass counts as a touch [m]")
    parser.add_argument("--prediction", choices=PREDICTIONS, default="constant",
                        help="obstacles ahead: at their current velocity (what a robot sees) "
                        "or along their true future path (%(default)s)")
    parser.add_argument("--filter-robots", choices=ROBOT_CHOICES, default="none",
                        help="other robots the filter avoids too: none, those parked on their "
                        "targets, or all (moving ones at current velocity) (%(default)s)")
    parser.add_argument("--until", choices=(*UNTIL_CHOICES, "both"), default="horizon",
                        help="hold each line over the whole horizon, or only until it brings "
                        "the robot onto a free target, or a row for each (%(default)s)")
    parser.add_argument("--grid", default="5x9", metavar="SxT",
                        help="the filter's candidates: speeds from 0 to v_pref by (odd) heading "
                        "changes, as `hrmr train --teacher-grid` (%(default)s)")
    args = parser.parse_args()
    try:
        args.grid = parse_grid(args.grid)
    except ValueError as error:
        parser.error(f"--grid: {error}")
    if not 1 <= args.horizon <= MAX_HORIZON:
        parser.error(f"--horizon must be 1 to {MAX_HORIZON} steps (the simulator's obstacle "
                     f"rows ahead), got {args.horizon}")
    cfg, controller = scenario_and_controller(args)
    plain = evaluate(controller, cfg, args.episodes, args.seed).metrics
    untils = UNTIL_CHOICES if args.until == "both" else (args.until,)
    rows, shields = [("policy", plain)], {}
    for until in untils:
        shield = SafetyFilteredController(controller, args.horizon, args.margin,
                                          true_paths=args.prediction == "true",
                                          robots=args.filter_robots,
                                          until_arrival=until == "arrival", grid=args.grid)
        name = "policy + filter" + (" (until arrival)" if until == "arrival" else "")
        rows.append((name, evaluate(shield, cfg, args.episodes, args.seed).metrics))
        shields[name] = shield
    print(f"{args.policy} on {args.scenario}, N = {cfg.num_robots}, M = {cfg.n_obstacles}, "
          f"seed {args.seed}, {args.episodes} episodes; filter: {args.prediction} velocity, "
          f"{args.horizon} steps, margin {args.margin} m, other robots: {args.filter_robots}, "
          f"grid {grid_name(args.grid)}")
    print(f"{'':<32}" + "".join(f"{k:>15}" for k in _summary(plain)))
    for name, metrics in rows:
        print(f"{name:<32}" + "".join(f"{v:>15.3f}" for v in _summary(metrics).values()))
    for name, shield in shields.items():
        print(f"{name}: replaced {shield.replaced} of {shield.decisions} robot decisions "
              f"({shield.replaced / max(shield.decisions, 1):.4f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
