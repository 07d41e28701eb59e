"""How much does a `--clearance` policy use its clearance columns? (issue 11: whether a run
measured what the columns can do, or only the start of learning to read them)

    .venv/bin/python tools/clearance_use.py POLICY.pt [POLICY.pt ...] --robots 20
        --scenario scalability [--steps 100] [--envs 4] [--seed 99] [--within 2.1]

Per checkpoint: the mean |w| of the heads' first-layer weights on the clearance columns, as
stored and times the gain the heads read them at (`--clearance-gain`: what moves the output),
beside the mean |w| of the columns they sit next to (the embedding h).  Then each policy drives
`--envs` seeded envs deterministically for `--steps` steps, and over the robot-decisions where
some command of the fan would touch something within `--within` s, the tool prints how far the
command (tanh units, per component) and the value move when the clearance weights are set to
zero: near 0, the policy decides as if it had no columns.
"""

from __future__ import annotations

import copy
import math

import torch
from analysis_setup import policy_parser, scenario_and_controller

from policies.model import (
    CLEARANCE_DIM,
    CLEARANCE_HORIZON_S,
    TorchObs,
    batched_forward,
    clearance_features,
    to_env_action,
)
from policies.trainer import make_env

HEADS = ("actor", "critic")


def column_weights(model) -> dict[str, float]:
    """Mean |w| of the heads' clearance columns (stored, and times the gain) and of the rest."""
    gain = model.config.clearance_gain
    weights = [getattr(model, h)[0].weight.detach().abs() for h in HEADS]
    columns = torch.cat([w[:, -CLEARANCE_DIM:].flatten() for w in weights])
    rest = torch.cat([w[:, :-CLEARANCE_DIM].flatten() for w in weights])
    return {"gain": gain, "columns": float(columns.mean()),
            "effective": float(columns.mean()) * gain, "rest": float(rest.mean())}


def without_columns(model):
    """A copy of `model` whose heads ignore the clearance columns (their weights zero)."""
    blind = copy.deepcopy(model)
    with torch.no_grad():
        for head in HEADS:
            getattr(blind, head)[0].weight[:, -CLEARANCE_DIM:] = 0.0
    return blind


def column_effect(model, cfg, args) -> tuple[float, torch.Tensor, float]:
    """Over the deterministic run's robot-decisions near something: their share, and the mean
    |change| of the command (speed, heading; tanh units) and of the value without the columns."""
    blind = without_columns(model)
    env = make_env(cfg, args.envs, args.seed)
    obs = env.reset(seed=args.seed)
    threshold = 1.0 - args.within / CLEARANCE_HORIZON_S
    near = decisions = 0
    command = torch.zeros(2, dtype=torch.float64)
    value = 0.0
    with torch.no_grad():
        for _ in range(args.steps):
            tobs = TorchObs.from_numpy(obs)
            out = batched_forward(model, tobs, deterministic=True)
            base = batched_forward(blind, tobs, deterministic=True)
            close = (clearance_features(tobs) > threshold).any(-1) & tobs.active
            decisions += int(tobs.active.sum())
            near += int(close.sum())
            command += (out.mean.tanh() - base.mean.tanh()).abs()[close].double().sum(0)
            value += float((out.value - base.value).abs()[close].sum())
            speed, turn = to_env_action(out.mean, tobs.ego[..., 3], cfg.max_turn,
                                        model.config.speed_headroom)
            obs = env.step(speed.numpy(), turn.numpy(), out.target.numpy()).obs
    return near / max(decisions, 1), command / max(near, 1), value / max(near, 1)


def main() -> int:
    parser = policy_parser(__doc__, episodes=None)
    parser.add_argument("more", nargs="*", metavar="POLICY.pt", help="further checkpoints")
    parser.add_argument("--steps", type=int, default=100, help="env steps (%(default)s)")
    parser.add_argument("--envs", type=int, default=4, help="envs side by side (%(default)s)")
    parser.add_argument("--within", type=float, default=2.1,
                        help="a decision counts as near something when some command of the fan "
                        "touches it within this many seconds (%(default)s)")
    parser.set_defaults(seed=99)
    args = parser.parse_args()
    if args.steps < 1 or args.envs < 1:
        parser.error("--steps and --envs must be >= 1")
    if not (math.isfinite(args.within) and 0.0 < args.within <= CLEARANCE_HORIZON_S):
        parser.error(f"--within must be in (0, {CLEARANCE_HORIZON_S:g}] s, got {args.within}")
    print(f"{'policy':<44}{'gain':>6}{'|w| columns':>13}{'x gain':>9}{'|w| rest':>10}"
          f"{'near':>7}{'d speed':>9}{'d heading':>11}{'d value':>9}")
    for policy in [args.policy, *args.more]:
        if policy == "orca":
            parser.error("orca has no clearance columns: give checkpoints")
        args.policy = policy
        cfg, controller = scenario_and_controller(args)
        model = controller.model
        if not model.config.clearance:
            parser.error(f"{policy}: trained without --clearance, it has no columns to measure")
        w = column_weights(model)
        share, command, value = column_effect(model, cfg, args)
        print(f"{policy:<44}{w['gain']:>6g}{w['columns']:>13.4f}{w['effective']:>9.4f}"
              f"{w['rest']:>10.4f}{share:>7.3f}{command[0]:>9.4f}{command[1]:>11.4f}"
              f"{value:>9.4f}", flush=True)
    print(f"(N = {cfg.num_robots}, M = {cfg.n_obstacles}, {args.scenario}, seed {args.seed}, "
          f"{args.envs} envs x {args.steps} steps; near: some command touches something within "
          f"{args.within:g} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
