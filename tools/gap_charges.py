"""Whom the predicted-gap term charges in a policy's evaluation episodes: its own command, and
the command straight at its target, in the crowd and for the last robot driving alone (issue
11: the term's runs time out at 20 robots, and their last robots hardly head for their targets).

    .venv/bin/python tools/gap_charges.py POLICY.pt --robots N [--scenario scalability] \\
        [--episodes 100] [--seed 777] [--margin 0.05] [--horizon 12]

Over the seeded evaluation episodes (deterministic actions, as `hrmr eval`), at every step of
every driving robot, on its own observation: whether the term (`policies.gap_loss`, parked
robots avoided, lines held until arrival, so that nothing beyond a target counts) charges
the policy's deterministic command, and whether it would charge the command straight at its
selected target (v_pref, the heading change towards it clipped at the step's limit); for the
charged commands, how many rows are charged (what `--gap-reduce max` changes); and how many
obstacles are in view.
Apart: the robot-steps with other robots driving ("crowd"), those of the last robot driving
alone in its episode, and those of the last robots of the timed-out episodes.  Why: if the
straight command is charged where the policy's is not, the policy goes round because the
term asks it to, not because it lost its way.
"""

from __future__ import annotations

import numpy as np
import torch
from analysis_setup import policy_parser, scenario_and_controller

from policies.gap_loss import GapKinematics, predicted_gaps
from policies.model import TorchObs, batched_forward, from_env_action
from policies.safety_filter import MAX_HORIZON
from sim_node.env import BatchedNavEnv

GROUPS = ("crowd", "alone", "alone, timed out")


def straight_command(obs: TorchObs, target: torch.Tensor, max_turn: float,
                     speed_headroom: float) -> torch.Tensor:
    """(B, N, 2) the pre-squash command that drives at v_pref towards the selected target's
    row, turning as far towards it as one step allows."""
    index = target[..., None, None].expand(-1, -1, 1, obs.targets.shape[-1])
    row = torch.gather(obs.targets, 2, index)[..., 0, :]
    turn = torch.atan2(row[..., 1], row[..., 0]).clamp(-max_turn, max_turn)
    v_pref = obs.ego[..., 3]
    return from_env_action(v_pref, turn, v_pref, max_turn, speed_headroom)


def charges(controller, cfg, episodes: int, seed: int, margin: float,
            horizon: int) -> dict[str, dict[str, float]]:
    """Per group: robot-steps, the shares whose own and straight commands are charged, the
    mean number of rows charged on a charged own command, and the mean obstacles in view."""
    model = controller.model
    kin = GapKinematics(cfg.dt, cfg.max_turn, model.config.speed_headroom, cfg.d_min)
    env = BatchedNavEnv(cfg, episodes, seed, auto_reset=False)
    obs = env.reset(seed, episode_ids=np.arange(episodes))
    controller.reset(env)
    columns: dict[str, list[np.ndarray]] = {k: [] for k in (
        "episode", "alone", "own", "straight", "rows", "seen")}
    while env.running.any():
        tobs = TorchObs.from_numpy(obs)
        with torch.no_grad():
            out = batched_forward(model, tobs, deterministic=True)
            charged = {}
            for name, command in (("own", out.mean), ("straight", straight_command(
                    tobs, out.target, cfg.max_turn, model.config.speed_headroom))):
                gap, mask = predicted_gaps(command, tobs, kin, horizon, "parked", True)
                charged[name] = ((gap < margin) & mask).numpy()
        driving = env.active & env.running[:, None]
        b, i = np.nonzero(driving)
        columns["episode"].append(b)
        columns["alone"].append(driving.sum(axis=1)[b] == 1)
        columns["own"].append(charged["own"][b, i].any(-1))
        columns["straight"].append(charged["straight"][b, i].any(-1))
        columns["rows"].append(charged["own"][b, i].sum(-1))
        columns["seen"].append(tobs.obstacles_mask.numpy()[b, i].sum(-1))
        speed, turn, target = controller.act(env, obs)
        obs = env.step(speed, turn, target).obs
    c = {k: np.concatenate(v) for k, v in columns.items()}
    timed_out = np.isin(c["episode"], np.nonzero(env.outcome == 3)[0])
    result = {}
    groups = (~c["alone"], c["alone"], c["alone"] & timed_out)
    for name, where in zip(GROUPS, groups, strict=True):
        own = c["own"][where]
        result[name] = {
            "robot_steps": float(where.sum()),
            "own_charged": float(own.mean()) if where.any() else float("nan"),
            "straight_charged": float(c["straight"][where].mean()) if where.any() else
            float("nan"),
            "rows_when_charged": float(c["rows"][where][own].mean()) if own.any() else
            float("nan"),
            "obstacles_in_view": float(c["seen"][where].mean()) if where.any() else
            float("nan"),
        }
    result["episodes"] = {"timed_out": float((env.outcome == 3).sum()),
                          "episodes": float(episodes)}
    return result


def main() -> int:
    parser = policy_parser(__doc__, episodes=100)
    parser.set_defaults(scenario="scalability")
    parser.add_argument("--margin", type=float, default=0.05,
                        help="surface gap [m] below which a command is charged (%(default)s)")
    parser.add_argument("--horizon", type=int, default=12,
                        help="steps the lines are held (%(default)s)")
    args = parser.parse_args()
    if args.policy == "orca":
        parser.error("the term charges a network's commands: give a checkpoint, not orca")
    if not args.margin >= 0.0:
        parser.error(f"--margin must be >= 0 [m], got {args.margin}")
    if not 1 <= args.horizon <= MAX_HORIZON:
        parser.error(f"--horizon must be 1 to {MAX_HORIZON} steps, got {args.horizon}")
    cfg, controller = scenario_and_controller(args)
    result = charges(controller, cfg, args.episodes, args.seed, args.margin, args.horizon)
    ep = result["episodes"]
    print(f"{args.policy}, {args.scenario}, N = {args.robots}, seed {args.seed}: "
          f"{int(ep['timed_out'])} of {int(ep['episodes'])} episodes timed out; the term at "
          f"{args.margin} m over {args.horizon} steps, lines until arrival, parked robots:")
    for name in GROUPS:
        r = result[name]
        print(f"  {name:17s} {int(r['robot_steps']):7d} robot-steps: own command charged "
              f"{r['own_charged']:.3f}, straight at its target {r['straight_charged']:.3f}; "
              f"rows on a charged own command {r['rows_when_charged']:.2f}; obstacles in view "
              f"{r['obstacles_in_view']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
