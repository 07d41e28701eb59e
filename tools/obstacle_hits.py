"""Where a policy's robots hit moving obstacles (issue 10's failure analysis).

    .venv/bin/python tools/obstacle_hits.py POLICY.pt --robots N [--episodes 500] [--seed 777]
        [--scenario scalability] [--obstacles M] [--safety-filter 8 --filter-robots all]

For every robot-obstacle collision of the seeded evaluation episodes (deterministic actions,
M = N obstacles on square_crossing unless --scenario / --obstacles): how far the robot was
from its selected target, whether the obstacle was ahead of it (cos > 0.3 between its
heading and the obstacle), beside or behind, and who closed the gap in the last step (the
obstacle's and the robot's speed towards each other).  With --reaction it also asks how
much the obstacle changed the robot's action: at every step with an obstacle within 0.6 m,
the action is computed again with the obstacles masked out of the observation, and the mean
heading and speed differences are printed, for obstacles ahead and closing and for the rest,
by distance.  With --attention it prints the weight the hierarchical model's Eq. 10 gives
the obstacle group (gamma; the robot group gets 1 - gamma), by the nearest obstacle's surface
gap, over every active robot that observes both groups.

It also says what came before each hit, over the 9 steps before it: whether the obstacle kept
its course (no one-step change of its velocity above 0.05 m/s), turned by more than 90 degrees
(an obstacle turns back like that when it reaches a goal and takes the next one, which no
robot can see coming) or turned less (ORCA among the obstacles), with the robot's surface gap
when it turned; and how many of the robot's last 8 heading changes swung back against the one
before (`sim_node.evaluate`'s zig-zag test).  With --safety-filter the robots act behind the
filter (`hrmr eval --safety-filter`): which of these hits the filter leaves.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from analysis_setup import policy_parser, scenario_and_controller

from sim_node.env import BatchedNavEnv
from sim_node.evaluate import zigzag
from sim_node.observation import nearest_obstacle_gap

BATCH = 100
LOOK_BACK = 9
"""steps before a hit that `_before_the_hit` reads"""
KEPT_COURSE = 0.05
"""[m/s] an obstacle whose velocity changed by no more than this in each of those steps kept
its course"""


def main() -> int:
    parser = policy_parser(__doc__, episodes=500, safety_filter=True)
    parser.add_argument("--reaction", action="store_true",
                        help="also compare each action near an obstacle with the obstacle masked")
    parser.add_argument("--attention", action="store_true",
                        help="also print the obstacle group's attention weight by the nearest "
                        "obstacle's gap (hierarchical hrmr checkpoints)")
    args = parser.parse_args()
    if (args.reaction or args.attention) and args.policy == "orca":
        parser.error("--reaction and --attention ask the policy's model: they need a checkpoint")
    if (args.reaction or args.attention) and args.safety_filter:
        parser.error("--reaction and --attention ask the policy's model, not the filter's "
                     "commands: leave out --safety-filter")
    cfg, controller = scenario_and_controller(args)
    if args.attention and not (controller.model.config.architecture == "hrmr"
                               and controller.model.config.hierarchical):
        parser.error("--attention: the checkpoint is not the hierarchical hrmr model")
    hits, reactions, attention, before = [], [], [], []
    for first in range(0, args.episodes, BATCH):
        ids = np.arange(first, min(first + BATCH, args.episodes))
        env = BatchedNavEnv(cfg, len(ids), args.seed, auto_reset=False)
        obs = env.reset(args.seed, episode_ids=ids)
        controller.reset(env)
        history: list[tuple] = []  # per step: (obstacle velocity, robot turn, robot-obstacle gap)
        while env.running.any():
            speed, turn, target = controller.act(env, obs)
            if args.reaction:
                reactions += _reactions(controller, env, obs, speed, turn)
            if args.attention:
                attention.append(_obstacle_attention(controller.model, obs, env))
            was_active, pos, theta = env.active.copy(), env.pos.copy(), env.theta.copy()
            opos_before, ovel, _ = env.obstacle_state()
            obs = env.step(speed, turn, target).obs
            opos, ovel_after, orad = env.obstacle_state()
            d_ro = np.linalg.norm(env.pos[:, :, None] - opos[:, None], axis=-1)
            gap = d_ro - cfg.robot_radius - orad[:, None]
            history = (history + [(ovel_after, env.last_turn.copy(), gap)])[-LOOK_BACK - 1:]
            hit = was_active[:, :, None] & (gap < 0)
            for b, i, o in zip(*np.nonzero(hit), strict=True):
                before.append(_before_the_hit(history, b, i, o))
                goal = env.targets[b, env.selected[b, i]]
                rel = opos[b, o] - pos[b, i]
                heading = np.array([np.cos(theta[b, i]), np.sin(theta[b, i])])
                towards = (opos_before[b, o] - pos[b, i]) / np.linalg.norm(
                    opos_before[b, o] - pos[b, i])
                robot_vel = (env.pos[b, i] - pos[b, i]) / cfg.dt
                hits.append((np.linalg.norm(goal - pos[b, i]),
                             rel @ heading / np.linalg.norm(rel),
                             -(ovel[b, o] @ towards), robot_vel @ towards))
    h = np.array(hits).reshape(-1, 4)
    behind = (f" behind the safety filter ({args.safety_filter} steps, robots "
              f"{args.filter_robots})" if args.safety_filter else "")
    print(f"{args.policy}{behind}, {cfg.scenario} N = {args.robots}, M = {cfg.num_obstacles}: "
          f"{len(h)} robot-obstacle hits in {args.episodes} episodes (seed {args.seed})")
    d, front = h[:, 0], h[:, 1]
    print(f"  distance to the selected target: < 0.3 m {int((d < 0.3).sum())}, 0.3-0.6 m "
          f"{int(((d >= 0.3) & (d < 0.6)).sum())}, >= 0.6 m {int((d >= 0.6).sum())}")
    print(f"  obstacle ahead {int((front > 0.3).sum())}, beside {int((abs(front) <= 0.3).sum())}"
          f", behind {int((front < -0.3).sum())}")
    if len(h):
        print(f"  closing speed in the last step [m/s]: obstacle {h[:, 2].mean():.3f}, robot "
              f"{h[:, 3].mean():.3f}; the robot closed more in {int((h[:, 3] > h[:, 2]).sum())}")
    if len(h):
        _print_before(np.array(before).reshape(-1, 4))
    if args.reaction:
        _print_reactions(np.array(reactions).reshape(-1, 4))
    if args.attention:
        _print_attention(np.concatenate(attention) if attention else np.zeros((0, 2)))
    return 0


def _before_the_hit(history: list[tuple], b: int, i: int, o: int) -> tuple:
    """(largest one-step velocity change of obstacle o [m/s], its turn [deg], robot i's gap
    to it when it turned [m], robot i's zig-zag steps) over the steps in `history`, whose
    last entry is the step of the hit."""
    vel = np.stack([v[b, o] for v, _, _ in history])
    change = np.linalg.norm(np.diff(vel, axis=0), axis=1)
    if len(change) == 0:
        return 0.0, 0.0, np.nan, 0
    k = int(np.argmax(change))
    a, c = vel[k], vel[k + 1]
    norms = np.linalg.norm(a) * np.linalg.norm(c)
    angle = np.degrees(np.arccos(np.clip(a @ c / norms, -1.0, 1.0))) if norms > 1e-12 else 0.0
    turns = np.array([t[b, i] for _, t, _ in history])[-LOOK_BACK:]
    zigzags = int(zigzag(turns[:-1], turns[1:]).sum())
    return float(change[k]), float(angle), float(history[k][2][b, i, o]), zigzags


def _print_before(before: np.ndarray) -> None:
    change, angle, gap, zigzags = before.T
    kept = change <= KEPT_COURSE
    back = ~kept & (angle > 90)
    print(f"  before the hit (last {LOOK_BACK} steps): the obstacle kept its course "
          f"{int(kept.sum())}, turned back (> 90 deg, a new goal) {int(back.sum())}, turned "
          f"less {int((~kept & ~back).sum())}")
    if back.any():
        print(f"    when it turned back the robot was {np.median(gap[back]):.2f} m from it "
              f"(median; {gap[back].min():.2f}-{gap[back].max():.2f})")
    print(f"  the robot's zig-zag steps among its last {LOOK_BACK - 1} heading changes: mean "
          f"{zigzags.mean():.2f}; hits after 2 or more {int((zigzags >= 2).sum())}")


def _obstacle_attention(model, obs, env) -> np.ndarray:
    """(gap to the nearest obstacle, gamma of the obstacle group) of every active robot that
    observes robots and obstacles at this step."""
    from policies.model import TorchObs, group_attention

    with torch.no_grad():
        gamma = group_attention(model, TorchObs.from_numpy(obs))[..., 1].numpy()
    both = (env.active & env.running[:, None] & obs.obstacles_mask[:, :, 0]
            & obs.robots_mask.any(-1))
    gap = nearest_obstacle_gap(obs.ego, obs.obstacles)
    return np.stack([gap[both], gamma[both]], axis=1)


def _print_attention(a: np.ndarray) -> None:
    print("  attention on the obstacle group (Eq. 10 gamma) by the nearest obstacle's gap:")
    for low, high in ((0.0, 0.1), (0.1, 0.2), (0.2, 0.4), (0.4, 0.7), (0.7, 9.0)):
        m = (a[:, 0] >= low) & (a[:, 0] < high)
        if m.any():
            print(f"    {low:.1f}-{high:.1f} m: {int(m.sum()):6d} robot-steps "
                  f"({100 * m.mean():4.1f}%), mean "
                  f"{a[m, 1].mean():.3f}, 10th percentile {np.quantile(a[m, 1], 0.1):.3f}")


def _reactions(controller, env, obs, speed, turn) -> list[tuple]:
    """(ahead and closing, |turn difference|, speed difference, distance) of robot 0 at this
    step, against the same observation with its obstacles masked."""
    nearest = obs.obstacles[:, 0, 0]  # robot frame: dx, dy, vx, vy, radius, distance
    near = obs.obstacles_mask[:, 0, 0] & (nearest[:, 5] < 0.6) & env.running
    if not near.any():
        return []
    masked = dataclasses.replace(obs, obstacles_mask=np.zeros_like(obs.obstacles_mask),
                                 obstacles=np.zeros_like(obs.obstacles))
    speed2, turn2, _ = controller.act(env, masked)
    rel_vel = nearest[:, 2:4] - obs.ego[:, 0, 0:2]
    closing = (nearest[:, 0:2] * rel_vel).sum(-1) < 0
    ahead = nearest[:, 0] > 0.3 * nearest[:, 5]
    return [(ahead[b] and closing[b], abs(turn[b, 0] - turn2[b, 0]), speed[b, 0] - speed2[b, 0],
             nearest[b, 5]) for b in np.flatnonzero(near)]


def _print_reactions(r: np.ndarray) -> None:
    print("  what the nearest obstacle changes in robot 0's action (masked out for comparison):")
    for name, chosen in (("ahead and closing", r[:, 0] == 1), ("other", r[:, 0] == 0)):
        for low, high in ((0.4, 0.6), (0.25, 0.4), (0.0, 0.25)):
            m = chosen & (r[:, 3] >= low) & (r[:, 3] < high)
            if m.any():
                print(f"    {name:18s} {low:.2f}-{high:.2f} m: {int(m.sum()):5d} steps, heading "
                      f"{np.degrees(r[m, 1].mean()):5.1f} deg, speed {r[m, 2].mean():+.3f} m/s")


if __name__ == "__main__":
    raise SystemExit(main())
