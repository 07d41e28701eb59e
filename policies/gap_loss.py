"""The predicted-gap term: a differentiable penalty on a deterministic command that would
bring the robot within a margin of what it sees, if both kept their velocities.

Why (issue 11): behind the safety filter scal-v9 hits 8 obstacles in 500 episodes at 20
robots, against 25 alone (`tools/obstacle_hits.py --safety-filter 8 --filter-robots all`,
seed 777), and none of the 8 is an obstacle that kept its course, against 12 of the 25. So the
network loses encounters that a constant-velocity check of its own command, on its own
observation, wins.  The safety teacher (`MEPPOConfig.teacher_weight`) hands the network the
filter's choice from a grid of 45 commands: a label that jumps between grid cells, which the
network fits on the states it was trained on and not on new ones (`tools/teacher_error.py`).
This term instead takes the gradient of the predicted gap itself: it moves the Gaussian's mean
away from a predicted contact along the direction that opens the gap, by as little as it
takes, with no grid and no label.

All from the local observation (`sim_node.observation`), in the robot's own frame: the robot
at the origin, heading along x, its command (speed, heading change) held as a straight line
(the safety filter's model of it, `policies.safety_filter`); each obstacle, and with
`robots` the parked or all other robots, straight on at its observed velocity.  The smallest
surface gap over 1..horizon steps has a closed form (the closest approach of two straight
lines), so the term costs a few elementwise passes over the observed rows.  ROS-free.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policies.config import GAP_DECAY_CHOICES, GAP_REDUCE_CHOICES
from policies.model import TorchObs, to_env_action

_EGO_RADIUS, _EGO_V_PREF = 2, 3
_ROW_ARRIVED = 6
"""robot rows: [dx, dy, vx, vy, radius, distance, arrived, ...]"""
_TARGET_CLAIMED = 3
"""target rows: [dx, dy, distance, claimed, ...]"""


@dataclass(frozen=True)
class GapKinematics:
    """What the term needs of the scenario and the model: the step, the heading-change limit
    and the model's speed headroom (`policies.model.to_env_action`)."""

    dt: float
    max_turn: float
    speed_headroom: float = 1.0
    goal_distance: float = 0.0
    """d_min: a robot that comes this close to a free target claims it and stops; 0 = the
    line is held over the whole horizon whatever it passes (`until_arrival` needs > 0)"""


def command_velocity(mean: torch.Tensor, v_pref: torch.Tensor,
                     kin: GapKinematics) -> torch.Tensor:
    """(..., 2) the velocity in the robot's frame of the deterministic command `mean` (the
    Gaussian's pre-squash mean), as `to_env_action` executes it, the clip at v_pref passed
    straight through in the gradient, or a robot driving at v_pref could not be taught to
    slow down."""
    speed, turn = to_env_action(mean, v_pref, kin.max_turn, kin.speed_headroom,
                                straight_through=True)
    return torch.stack([speed * torch.cos(turn), speed * torch.sin(turn)], dim=-1)


def _rows(obs: TorchObs, robots: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                torch.Tensor]:
    """Positions (..., R, 2), velocities (..., R, 2), radii (..., R) and mask (..., R) of the
    rows the term avoids: every observed obstacle, then the chosen robots (a parked robot
    stands still whatever its row says)."""
    pos, vel = [obs.obstacles[..., 0:2]], [obs.obstacles[..., 2:4]]
    rad, mask = [obs.obstacles[..., 4]], [obs.obstacles_mask]
    if robots != "none" and obs.robots.shape[-2]:
        parked = obs.robots[..., _ROW_ARRIVED] > 0.5
        chosen = obs.robots_mask & (parked if robots == "parked" else torch.ones_like(parked))
        pos.append(obs.robots[..., 0:2])
        vel.append(obs.robots[..., 2:4] * (~parked).unsqueeze(-1).to(obs.robots.dtype))
        rad.append(obs.robots[..., 4])
        mask.append(chosen)
    return (torch.cat(pos, -2), torch.cat(vel, -2), torch.cat(rad, -1), torch.cat(mask, -1))


def arrival_time(own: torch.Tensor, obs: TorchObs, kin: GapKinematics,
                 horizon: int) -> torch.Tensor:
    """(...) the first step time t in [dt, horizon dt] at which the robot, driving at `own`
    (..., 2), is within goal_distance of a free target (it then claims it and stands, out of
    reach of the obstacles: the env counts hits of active robots only); horizon dt where it
    reaches none.  Steps are discrete: the robot is tested after each dt, so the entry time
    into the disc is rounded up to the next step, unless it leaves the disc within that step."""
    q = obs.targets[..., 0:2]
    free = obs.targets_mask & (obs.targets[..., _TARGET_CLAIMED] < 0.5)
    v = own.unsqueeze(-2)
    vv = (v * v).sum(-1).clamp(min=1e-12)
    qv = (q * v).sum(-1)
    disc = qv * qv - vv * ((q * q).sum(-1) - kin.goal_distance ** 2)
    root = torch.sqrt(disc.clamp(min=0.0))
    enter, leave = (qv - root) / vv, (qv + root) / vv
    step = torch.ceil(enter.clamp(min=kin.dt * 1e-3) / kin.dt - 1e-6) * kin.dt
    hit = free & (disc > 0) & (step <= leave) & (step <= horizon * kin.dt)
    end = torch.where(hit, step, torch.full_like(step, horizon * kin.dt))
    if end.shape[-1] == 0:
        return torch.full(own.shape[:-1], horizon * kin.dt, dtype=own.dtype)
    return end.min(-1).values.clamp(min=kin.dt)


def predicted_gaps(mean: torch.Tensor, obs: TorchObs, kin: GapKinematics, horizon: int,
                   robots: str = "parked", until_arrival: bool = False,
                   with_time: bool = False) -> tuple[torch.Tensor, ...]:
    """(..., R) the smallest surface gap to each avoided row over steps 1..horizon if the
    robot holds its command and the row its velocity, and the (..., R) mask of real rows.
    until_arrival: only up to the step at which the command brings the robot onto a free
    target (`arrival_time`): a robot that parks there cannot hit what passes later, so
    a command that ends on a target beside an obstacle's path is not charged for the part of
    the line beyond it (which the robot never drives).

    The closest approach of p + w t (p the row's position, w its velocity less the robot's) is
    at t* = -p.w / |w|^2, clipped to [dt, horizon dt].  t* is held fixed in the gradient: at an
    inner minimum the gap's derivative in t is 0, so the gradient is the same; so is the
    arrival time.  with_time: also the (..., R) time t* of each closest approach [s]."""
    pos, vel, rad, mask = _rows(obs, robots)
    own = command_velocity(mean, obs.ego[..., _EGO_V_PREF], kin).unsqueeze(-2)
    rel = vel - own
    with torch.no_grad():
        speed_sq = (rel * rel).sum(-1).clamp(min=1e-12)
        t_end = torch.full_like(speed_sq, horizon * kin.dt)
        if until_arrival:
            if kin.goal_distance <= 0.0:
                raise ValueError("until_arrival needs GapKinematics.goal_distance > 0")
            t_end = arrival_time(own.squeeze(-2), obs, kin, horizon).unsqueeze(-1).expand_as(
                speed_sq)
        t_star = torch.minimum(torch.maximum(-(pos * rel).sum(-1) / speed_sq,
                                             torch.full_like(speed_sq, kin.dt)), t_end)
    closest = pos + rel * t_star.unsqueeze(-1)
    distance = torch.sqrt((closest * closest).sum(-1) + 1e-12)
    gap = distance - obs.ego[..., _EGO_RADIUS].unsqueeze(-1) - rad
    return (gap, mask, t_star) if with_time else (gap, mask)


def gap_loss(mean: torch.Tensor, obs: TorchObs, valid: torch.Tensor, kin: GapKinematics,
             horizon: int, margin: float, robots: str = "parked",
             until_arrival: bool = False, reduce: str = "sum",
             decay: str = "none") -> torch.Tensor:
    """Sum over the valid robot-steps of how far each predicted gap falls below `margin`
    (summed over the rows, or with reduce="max" only the largest), over the valid
    robot-steps: like the teacher's term, its size is the share of dangerous robot-steps
    times the shortfall, so it never outweighs the surrogate on the many safe steps.  A hinge,
    not a square: a predicted contact 1 cm deep is pushed as hard as one 10 cm deep, the
    direction being what the term is for.  decay="linear": each row's shortfall is weighted
    by 1 - (t* - dt) / (horizon dt), from 1 for a contact one step ahead down to 1/horizon at
    the horizon's end, so that a crossing that could still be avoided later weighs less than
    one that cannot."""
    gap, mask, t_star = predicted_gaps(mean, obs, kin, horizon, robots, until_arrival,
                                       with_time=True)
    short = torch.relu(margin - gap) * mask.to(gap.dtype)
    if decay == "linear":
        short = short * (1.0 - (t_star - kin.dt) / (horizon * kin.dt))
    elif decay not in GAP_DECAY_CHOICES:
        raise ValueError(f"decay must be one of {GAP_DECAY_CHOICES}, got {decay!r}")
    if reduce == "sum":
        per_step = short.sum(-1)
    elif reduce == "max":
        per_step = (short.max(-1).values if short.shape[-1]
                    else short.new_zeros(short.shape[:-1]))
    else:
        raise ValueError(f"reduce must be one of {GAP_REDUCE_CHOICES}, got {reduce!r}")
    w = valid.to(gap.dtype)
    return (per_step * w).sum() / w.sum().clamp(min=1.0)
