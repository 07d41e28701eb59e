"""What if a trained policy knew of its rivals sooner, never chose a contested target, or
drove faster?

    .venv/bin/python tools/policy_whatif.py POLICY.pt --robots N --scenario scalability
        [--rival-range R] [--mask-contested] [--speed-headroom H] [--episodes 200] [--seed 777]

The policy runs unchanged apart from what the options change, and the tool prints the
episodes' outcome and `tools/extra_time.py`'s team figures (makespan, target switches, lost
races):
- `--rival-range R`: the target rows' rival columns come from every robot within R
  announcing its target (`build_local_observation`'s `rival_range`), not only from those
  within the detection range (e.g. R = the 1.5 m radio range: intents heard over the
  radio).  The robot rows stay as seen.
- `--mask-contested`: a target for which a known rival is nearer than the robot is left out
  of the robot's choice, as claimed targets are (unless every target is).
- `--speed-headroom H`: the speed command scaled by H, capped at v_pref (the model option of
  that name, `policies.model.to_env_action`), with the same steering.

Only in the batched core (no ROS run), on the policy as trained: a gain here is what training
with the change could start from; no gain says the policy is not held back by it.  The first
two swap the observation builder and the target mask of this process only.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from analysis_setup import policy_parser, scenario_and_controller
from extra_time import split_extra_time, team_lines

import policies.model as model_module
import sim_node.env as env_module
from sim_node.observation import build_local_observation

RIVAL, RIVAL_DISTANCE, DISTANCE = 4, 5, 2  # target columns (sim_node/observation.py)


def widen_rivals(rival_range: float):
    """build_local_observation with the rival columns from robots within rival_range."""

    def build(*args, **kwargs):
        return build_local_observation(*args, **kwargs, rival_range=rival_range)

    return build


def mask_contested(with_targets):
    """model._with_targets that also leaves out targets a nearer known rival heads for."""

    def wrapped(model, obs, h_hat):
        state = with_targets(model, obs, h_hat)
        if state.target_rows is not None:
            raise SystemExit("--mask-contested: the policy encodes a subset of targets "
                             "(max_targets); not supported")
        t = obs.targets
        contested = (t[..., RIVAL] > 0.5) & (t[..., RIVAL_DISTANCE] < t[..., DISTANCE])
        valid = state.target_valid & ~contested
        state.target_valid = torch.where(valid.any(-1, keepdim=True), valid, state.target_valid)
        return state

    return wrapped


def main() -> int:
    parser = policy_parser(__doc__, episodes=200)
    parser.add_argument("--rival-range", type=float, default=None,
                        help="rivals from robots within this range [m] (default: as observed)")
    parser.add_argument("--mask-contested", action="store_true",
                        help="leave targets a nearer known rival heads for out of the choice")
    parser.add_argument("--speed-headroom", type=float, default=None,
                        help="scale the speed command by this, capped at v_pref (default: the "
                        "policy's own)")
    args = parser.parse_args()
    if args.speed_headroom is not None and args.speed_headroom < 1.0:
        parser.error(f"--speed-headroom must be >= 1, got {args.speed_headroom}")
    if args.policy == "orca":
        parser.error("the what-if changes a policy's target choice: it needs a checkpoint")
    cfg, controller = scenario_and_controller(args)
    if not controller.model.config.intents:
        parser.error(f"{args.policy}: the policy reads no intents (trained without --intents)")
    if args.rival_range is not None:
        env_module.build_local_observation = widen_rivals(args.rival_range)
    if args.mask_contested:
        model_module._with_targets = mask_contested(model_module._with_targets)
    model = controller.model
    if args.speed_headroom is not None:
        model.config = dataclasses.replace(model.config, speed_headroom=args.speed_headroom)
    split = split_extra_time(controller, cfg, args.episodes, args.seed)
    for line in outcome_lines(args, cfg, split, model.config.speed_headroom):
        print(line)
    return 0


def outcome_lines(args, cfg, split: dict[str, np.ndarray], headroom: float) -> list[str]:
    ok = split["ok"]
    lines = [f"{args.policy}, N = {args.robots}, rival range "
             f"{args.rival_range or cfg.detection_range} m, contested targets "
             f"{'masked' if args.mask_contested else 'choosable'}, speed headroom {headroom}: "
             f"success {ok.mean():.3f} ({int(ok.sum())} of {args.episodes} episodes, seed "
             f"{args.seed})"]
    if ok.any():
        lines.append(f"  extra time {split['extra'][ok].mean():.2f} s per robot; target "
                     f"switches per robot {split['switches'][ok].mean():.2f}")
        lines += team_lines(split)
    return lines


if __name__ == "__main__":
    raise SystemExit(main())
