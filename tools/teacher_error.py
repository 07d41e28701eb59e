"""How far is a policy's deterministic command from the safety teacher's label, and in which
part of the command? (issue 11: what the teacher's term spends its pull on)

    .venv/bin/python tools/teacher_error.py POLICY.pt --robots N --scenario scalability
        [--steps 300] [--envs 8] [--seed 777] [--horizon 12] [--filter-robots all]
        [--grid 5x9] [--side nearest]
        [--fit-steps 0 --held-out 1 --mirror --space command --lr 1e-4]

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

import math

import torch
from analysis_setup import policy_parser, scenario_and_controller

from policies.config import TEACHER_SPACES, MEPPOConfig
from policies.meppo import stack_obs, teacher_loss
from policies.model import RAW_LIMIT, TorchObs, batched_forward, from_env_action, to_env_action
from policies.safety_filter import (
    MAX_HORIZON,
    ROBOT_CHOICES,
    SIDES,
    filter_env_commands,
    grid_name,
    parse_grid,
)
from policies.symmetry import mirror_observation, mirror_raw
from policies.trainer import make_env

COMPONENTS = ("speed", "heading change")


def label_states(model, cfg, args):
    """The deterministic run's observations (T, B, ...), the teacher's labels (T, B, N, 2)
    and which robot-steps it labelled (T, B, N)."""
    headroom, max_turn = model.config.speed_headroom, cfg.max_turn
    env = make_env(cfg, args.envs, args.seed)
    obs = env.reset(seed=args.seed)
    steps, labels, taught = [], [], []
    with torch.no_grad():
        for _ in range(args.steps):
            tobs = TorchObs.from_numpy(obs)
            out = batched_forward(model, tobs, deterministic=True)
            v_pref = tobs.ego[..., 3]
            speed, turn = to_env_action(out.mean, v_pref, max_turn, headroom)
            safe_speed, safe_turn, replaced = filter_env_commands(
                env, speed.numpy(), turn.numpy(), args.horizon, robots=args.filter_robots,
                grid=args.grid, side=args.side)
            labels.append(from_env_action(torch.from_numpy(safe_speed).to(out.mean.dtype),
                                          torch.from_numpy(safe_turn).to(out.mean.dtype),
                                          v_pref, max_turn, headroom))
            taught.append(torch.from_numpy(replaced) & tobs.active)
            steps.append(tobs)
            obs = env.step(speed.numpy(), turn.numpy(), out.target.numpy()).obs
    return stack_obs(steps), torch.stack(labels), torch.stack(taught)


def labelled_steps(obs, labels, taught, envs: slice):
    """The env-steps of `envs` in which the teacher labelled some robot, flattened."""
    def flat(x):
        return x[:, envs].reshape(-1, *x.shape[2:])
    keep = flat(taught).any(-1).nonzero().squeeze(-1)
    return obs.map(lambda x: flat(x)[keep]), flat(labels)[keep], flat(taught)[keep]


def distances(model, data) -> tuple[torch.Tensor, torch.Tensor]:
    """Per component, the mean squared distance of the mean from the label over the labelled
    robot-steps: pre-squash and as commands (tanh)."""
    obs, labels, taught = data
    with torch.no_grad():
        mean = batched_forward(model, obs, deterministic=True).mean
    return (((mean - labels) ** 2)[taught].mean(0),
            ((torch.tanh(mean) - torch.tanh(labels)) ** 2)[taught].mean(0))


def fit(model, data, args) -> None:
    """Adam on the teacher term alone over the labels of all envs but the last `--held-out`,
    those held out: whether the network can take in the teacher's rule (the held-out distance
    falls) or only the examples it was shown (the training distance alone falls)."""
    first_held = args.envs - args.held_out
    train = labelled_steps(*data, slice(0, first_held))
    held_out = labelled_steps(*data, slice(first_held, args.envs))
    if not (train[2].any() and held_out[2].any()):
        print("fit: skipped, the teacher labelled nothing in the training envs or in the "
              "held-out ones (give more --steps or --envs)")
        return
    print(f"fit: Adam (lr {args.lr}) on the teacher term alone in {args.space} space"
          f"{' with the mirrored labels (policies.symmetry)' if args.mirror else ''}, "
          f"{args.fit_steps} steps of 64 env-steps; {int(train[2].sum())} labelled robot-steps "
          f"in {first_held} envs, {int(held_out[2].sum())} held out in the last "
          f"{args.held_out}")
    print(f"{'step':>6}" + "".join(f"{f'{part} {c}':>24}" for part in ("train", "held-out")
                                   for c in ("speed", "heading")))
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    generator = torch.Generator().manual_seed(args.seed)
    for step in range(args.fit_steps + 1):
        if step % max(args.fit_steps // 5, 1) == 0:
            row = [*distances(model, train)[1].tolist(), *distances(model, held_out)[1].tolist()]
            print(f"{step:>6}" + "".join(f"{x:>24.4f}" for x in row), flush=True)
        if step == args.fit_steps:
            break
        idx = torch.randint(0, len(train[1]), (64,), generator=generator)
        model.train()
        out = batched_forward(model, train[0].map(lambda x, i=idx: x[i]), packed=True)
        taught = train[2][idx]
        loss = teacher_loss(out.mean, train[1][idx], taught, torch.ones(taught.shape), args.space)
        if args.mirror:  # the same labels in the mirrored world, the two terms averaged
            mirrored = batched_forward(model, mirror_observation(
                train[0].map(lambda x, i=idx: x[i])), packed=True)
            loss = 0.5 * (loss + teacher_loss(mirrored.mean, mirror_raw(train[1][idx]), taught,
                                              torch.ones(taught.shape), args.space))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), MEPPOConfig.max_grad_norm)
        optimizer.step()
        model.eval()


def main() -> int:
    parser = policy_parser(__doc__, episodes=None)
    parser.add_argument("--steps", type=int, default=300, help="env steps (%(default)s)")
    parser.add_argument("--envs", type=int, default=8, help="envs side by side (%(default)s)")
    parser.add_argument("--horizon", type=int, default=12,
                        help="steps the teacher looks ahead (%(default)s)")
    parser.add_argument("--filter-robots", choices=ROBOT_CHOICES, default="all",
                        help="other robots the teacher avoids too (%(default)s)")
    parser.add_argument("--grid", default="5x9", metavar="SxT",
                        help="the teacher's candidate grid, as `hrmr train --teacher-grid` "
                        "(%(default)s)")
    parser.add_argument("--side", choices=SIDES, default="nearest",
                        help="which of the safest candidates the teacher labels with, as `hrmr "
                        "train --teacher-side` (%(default)s)")
    parser.add_argument("--fit-steps", type=int, default=0,
                        help="then fit the network to the labels for this many Adam steps, the "
                        "last --held-out envs held out (default 0: no fit)")
    parser.add_argument("--held-out", type=int, default=1, metavar="K",
                        help="envs the fit never trains on, whose distance it prints "
                        "(%(default)s)")
    parser.add_argument("--mirror", action="store_true",
                        help="the fit also takes every label in the mirrored world (y -> -y in "
                        "each robot's frame, the heading change negated; policies.symmetry)")
    parser.add_argument("--space", choices=TEACHER_SPACES, default="command",
                        help="the fit's teacher space (%(default)s)")
    parser.add_argument("--lr", type=float, default=1e-4, help="the fit's step size (%(default)s)")
    args = parser.parse_args()
    if not 1 <= args.horizon <= MAX_HORIZON:
        parser.error(f"--horizon must be 1 to {MAX_HORIZON} steps, got {args.horizon}")
    try:
        args.grid = parse_grid(args.grid)
    except ValueError as error:
        parser.error(f"--grid: {error}")
    if args.steps < 1 or args.envs < 1 or args.fit_steps < 0:
        parser.error("--steps and --envs must be >= 1, --fit-steps >= 0")
    if args.fit_steps and not 1 <= args.held_out < args.envs:
        parser.error(f"--fit-steps holds the last --held-out envs out: give --held-out from 1 "
                     f"and --envs above it (got --held-out {args.held_out}, --envs {args.envs})")
    if not (args.lr > 0.0 and math.isfinite(args.lr)):
        parser.error(f"--lr must be a number > 0, got {args.lr}")
    if args.policy == "orca":
        parser.error("the teacher labels a policy's mean command: give a checkpoint")
    cfg, controller = scenario_and_controller(args)
    model = controller.model
    data = label_states(model, cfg, args)
    taught = data[2]
    decisions = int(data[0].active.sum())
    print(f"{args.policy} on {args.scenario}, N = {cfg.num_robots}, M = {cfg.n_obstacles}, "
          f"seed {args.seed}, {args.envs} envs x {args.steps} steps; teacher: {args.horizon} "
          f"steps, other robots: {args.filter_robots}, grid {grid_name(args.grid)}")
    print(f"the teacher labels {int(taught.sum())} of {decisions} robot decisions "
          f"({int(taught.sum()) / max(decisions, 1):.4f})")
    if not taught.any():
        return 0
    every = labelled_steps(*data, slice(None))
    raw, command = distances(model, every)
    on_edge = torch.atanh(torch.tensor(RAW_LIMIT)) - 1e-3
    edge = (every[1][every[2]].abs() >= on_edge).double().mean(0)
    print(f"{'component':<16}{'raw |d|^2':>12}{'share':>8}{'command |d|^2':>16}{'share':>8}"
          f"{'labels on the edge':>20}")
    for c, name in enumerate(COMPONENTS):
        print(f"{name:<16}{raw[c]:>12.4f}{raw[c] / raw.sum():>8.2f}{command[c]:>16.4f}"
              f"{command[c] / command.sum():>8.2f}{edge[c]:>20.3f}")
    if args.fit_steps:
        fit(model, data, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
