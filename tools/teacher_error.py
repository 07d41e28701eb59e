"""How far is a policy's deterministic command from the safety teacher's label, and in which
part of the command? (issue 11: what the teacher's term spends its pull on)

    .venv/bin/python tools/teacher_error.py POLICY.pt --robots N --scenario scalability
        [--steps 300] [--envs 8] [--seed 777] [--horizon 12] [--filter-robots all]

The policy drives `--envs` seeded envs deterministically (as `hrmr eval` does) for `--steps`
steps; at each step the teacher (`policies.safety_filter`, what `hrmr train --teacher-weight`
labels with) checks every active robot's mean command.  Over the robot-steps it replaces, the
tool prints the squared distance of the mean from the label per component (speed, heading
change), pre-squash (`--teacher-space raw`) and as commands (tanh, `--teacher-space command`),
and how many labels sit on the squash's edge, where a pre-squash distance says little about
the command: full speed, for one, is u = 2.65 (`policies.model.RAW_LIMIT`) however close to
v_pref the mean already is.
"""

from __future__ import annotations

import torch
from analysis_setup import policy_parser, scenario_and_controller

from policies.model import RAW_LIMIT, TorchObs, batched_forward, from_env_action, to_env_action
from policies.safety_filter import MAX_HORIZON, ROBOT_CHOICES, filter_env_commands
from policies.trainer import make_env

COMPONENTS = ("speed", "heading change")


def main() -> int:
    parser = policy_parser(__doc__, episodes=0)
    parser.add_argument("--steps", type=int, default=300, help="env steps (%(default)s)")
    parser.add_argument("--envs", type=int, default=8, help="envs side by side (%(default)s)")
    parser.add_argument("--horizon", type=int, default=12,
                        help="steps the teacher looks ahead (%(default)s)")
    parser.add_argument("--filter-robots", choices=ROBOT_CHOICES, default="all",
                        help="other robots the teacher avoids too (%(default)s)")
    args = parser.parse_args()
    if not 1 <= args.horizon <= MAX_HORIZON:
        parser.error(f"--horizon must be 1 to {MAX_HORIZON} steps, got {args.horizon}")
    if args.steps < 1 or args.envs < 1:
        parser.error("--steps and --envs must be >= 1")
    if args.policy == "orca":
        parser.error("the teacher labels a policy's mean command: give a checkpoint")
    cfg, controller = scenario_and_controller(args)
    model, max_turn = controller.model, cfg.max_turn
    headroom = model.config.speed_headroom
    env = make_env(cfg, args.envs, args.seed)
    obs = env.reset(seed=args.seed)
    means, labels, decisions = [], [], 0
    with torch.no_grad():
        for _ in range(args.steps):
            tobs = TorchObs.from_numpy(obs)
            out = batched_forward(model, tobs, deterministic=True)
            v_pref = tobs.ego[..., 3]
            speed, turn = to_env_action(out.mean, v_pref, max_turn, headroom)
            safe_speed, safe_turn, replaced = filter_env_commands(
                env, speed.numpy(), turn.numpy(), args.horizon, robots=args.filter_robots)
            label = from_env_action(torch.from_numpy(safe_speed).to(out.mean.dtype),
                                    torch.from_numpy(safe_turn).to(out.mean.dtype), v_pref,
                                    max_turn, headroom)
            taught = torch.from_numpy(replaced) & tobs.active
            decisions += int(tobs.active.sum())
            means.append(out.mean[taught])
            labels.append(label[taught])
            obs = env.step(speed.numpy(), turn.numpy(), out.target.numpy()).obs
    mean, label = torch.cat(means), torch.cat(labels)
    print(f"{args.policy} on {args.scenario}, N = {cfg.num_robots}, M = {cfg.n_obstacles}, "
          f"seed {args.seed}, {args.envs} envs x {args.steps} steps; teacher: {args.horizon} "
          f"steps, other robots: {args.filter_robots}")
    print(f"the teacher labels {len(mean)} of {decisions} robot decisions "
          f"({len(mean) / max(decisions, 1):.4f})")
    if len(mean) == 0:
        return 0
    raw = ((mean - label) ** 2).mean(0)
    command = ((torch.tanh(mean) - torch.tanh(label)) ** 2).mean(0)
    edge = (label.abs() >= torch.atanh(torch.tensor(RAW_LIMIT)) - 1e-3).double().mean(0)
    print(f"{'component':<16}{'raw |d|^2':>12}{'share':>8}{'command |d|^2':>16}{'share':>8}"
          f"{'labels on the edge':>20}")
    for c, name in enumerate(COMPONENTS):
        print(f"{name:<16}{raw[c]:>12.4f}{raw[c] / raw.sum():>8.2f}{command[c]:>16.4f}"
              f"{command[c] / command.sum():>8.2f}{edge[c]:>20.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
