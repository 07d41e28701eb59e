"""How fast a policy's robots drive, and why (issue 10's extra-time analysis).

    .venv/bin/python tools/speed_profile.py POLICY.pt --robots N [--episodes 100] [--seed 777]

Over the seeded evaluation episodes (deterministic actions, M = N obstacles,
square_crossing) it prints the commanded speed as a share of v_pref, overall and by distance
to the selected target and to the nearest obstacle, and the actor's pre-squash speed mean
and standard deviation (percentiles): a mean held well inside tanh's range is a policy that
chose not to drive at full speed, however little the scene asks it to slow down.
"""

from __future__ import annotations

import numpy as np
from analysis_setup import policy_parser, scenario_and_controller

from sim_node.env import BatchedNavEnv


def main() -> int:
    parser = policy_parser(__doc__, episodes=100)
    args = parser.parse_args()
    if args.policy == "orca":
        parser.error("the speed profile reads the actor's output: it needs a checkpoint")
    cfg, controller = scenario_and_controller(args)
    heads: list[np.ndarray] = []
    controller.model.actor.register_forward_hook(
        lambda _m, _i, out: heads.append(out.detach().reshape(-1, 4).numpy()))
    env = BatchedNavEnv(cfg, args.episodes, args.seed, auto_reset=False)
    obs = env.reset(args.seed, episode_ids=np.arange(args.episodes))
    controller.reset(env)
    rows = []
    while env.running.any():
        speed, turn, target = controller.act(env, obs)
        goal = env.targets[np.arange(args.episodes)[:, None], env.selected]
        to_goal = np.linalg.norm(goal - env.pos, axis=-1)
        opos, _, orad = env.obstacle_state()
        gap = (np.linalg.norm(env.pos[:, :, None] - opos[:, None], axis=-1)
               - orad[:, None]).min(-1) if opos.shape[1] else np.full(to_goal.shape, np.inf)
        active = env.active.copy()
        rows.append(np.stack([to_goal[active], gap[active], speed[active] / cfg.v_pref], -1))
        obs = env.step(speed, turn, target).obs
    r = np.concatenate(rows)
    print(f"{args.policy}, N = {args.robots}, {args.episodes} episodes (seed {args.seed}): "
          f"{len(r)} robot-steps, speed {r[:, 2].mean():.3f} v_pref on average, "
          f"{(r[:, 2] >= 0.95).mean():.1%} of steps at >= 0.95 v_pref")
    for name, col, edges in (("to the target", 0, (0, 0.3, 0.6, 1.2, np.inf)),
                             ("obstacle gap", 1, (0, 0.3, 0.6, np.inf))):
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            m = (r[:, col] >= lo) & (r[:, col] < hi)
            if m.any():
                print(f"  {name} {lo}-{hi} m: {int(m.sum())} steps, speed "
                      f"{r[m, 2].mean():.3f} v_pref")
    h = np.concatenate(heads)
    mean, std = h[:, 0], np.exp(np.clip(h[:, 2], controller.model.config.log_std_min,
                                        controller.model.config.log_std_max))
    pct = (10, 50, 90)
    print(f"  pre-squash speed mean, percentiles {pct}: {np.percentile(mean, pct).round(2)}"
          f" (tanh 0.74 -> 0.82 v_pref, 2 -> 0.98); std {np.percentile(std, pct).round(3)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
