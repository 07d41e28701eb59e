"""How many of the safety teacher's labels and of the predicted-gap term's charges come from
the part of a command's line beyond a free target (issue 11: `--teacher-until`, `--gap-until`).

    .venv/bin/python tools/line_until.py POLICY.pt --robots N [--scenario scalability]
        [--envs 4] [--steps 200] [--seed 11]

One sampled rollout of the policy (as `hrmr train` collects it: the teacher never changes what
is executed), labelled twice by the teacher (12 steps, all robots, as scal-v9's recipe): with
every line held over the whole horizon and held only until it brings the robot onto a free
target, where the env parks it.  Then, on the same stored observations, the robot-steps where
the gap term (12 steps, margin 0.05 m, parked robots) charges the policy's mean, both ways.
"""

from __future__ import annotations

import torch
from analysis_setup import policy_parser, scenario_and_controller

from policies.gap_loss import GapKinematics, predicted_gaps
from policies.model import batched_forward
from policies.trainer import collect_rollout
from sim_node.env import BatchedNavEnv

HORIZON, MARGIN = 12, 0.05


def counts(model, cfg, envs: int, steps: int, seed: int) -> dict[str, int]:
    """valid robot-steps, teacher labels and gap charges, each over the whole horizon and
    until arrival."""
    def rollout(until_arrival: bool):
        env = BatchedNavEnv(cfg, envs, seed=seed)
        return collect_rollout(env, model, env.reset(seed=seed), steps, cfg.max_turn,
                               torch.Generator().manual_seed(seed), teacher_horizon=HORIZON,
                               teacher_robots="all", teacher_until_arrival=until_arrival)[0]

    whole, until = rollout(False), rollout(True)
    if not torch.equal(whole.raw, until.raw):
        raise RuntimeError("the two rollouts differ: the teacher changed what was executed")
    valid = whole.valid.bool()
    out = {"valid": int(valid.sum()),
           "labels_horizon": int((whole.teacher_mask & valid).sum()),
           "labels_arrival": int((until.teacher_mask & valid).sum()),
           "labels_arrival_only": int((until.teacher_mask & ~whole.teacher_mask & valid).sum())}
    kin = GapKinematics(cfg.dt, cfg.max_turn, model.config.speed_headroom, cfg.d_min)
    charged = {False: 0, True: 0}
    with torch.no_grad():
        for t in range(whole.raw.shape[0]):
            obs = whole.obs.map(lambda x, t=t: x[t])
            mean = batched_forward(model, obs).mean
            for flag in charged:
                gap, mask = predicted_gaps(mean, obs, kin, HORIZON, "parked", flag)
                charged[flag] += int((((gap < MARGIN) & mask).any(-1) & valid[t]).sum())
    out["charged_horizon"], out["charged_arrival"] = charged[False], charged[True]
    return out


def main() -> int:
    parser = policy_parser(__doc__, episodes=None)
    parser.set_defaults(scenario="scalability", seed=11)
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    if args.envs < 1 or args.steps < 1:
        parser.error("--envs and --steps must be >= 1")
    if args.policy == "orca":
        parser.error("the teacher labels and the gap term read the policy's network: it needs "
                     "a checkpoint")
    cfg, controller = scenario_and_controller(args)
    c = counts(controller.model, cfg, args.envs, args.steps, args.seed)
    print(f"{args.policy}, {args.scenario}, N = {args.robots}: {c['valid']} valid robot-steps "
          f"({args.envs} envs x {args.steps} steps, seed {args.seed})")
    for what, key in (("teacher labels", "labels"), ("gap-term charges", "charged")):
        whole, until = c[f"{key}_horizon"], c[f"{key}_arrival"]
        print(f"  {what}: {whole} over the whole horizon, {until} until arrival "
              f"({1 - until / max(whole, 1):.0%} fewer)")
    print(f"  labelled until arrival only: {c['labels_arrival_only']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
