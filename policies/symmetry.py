"""The navigation problem's mirror symmetry, for augmenting what the network is fitted to.

Every observation is in the observing robot's own frame (`sim_node.observation`), and nothing
in the scenario prefers left to right: the arena is square, episodes are drawn symmetrically,
the obstacles never see the robots.  So the world mirrored across any line is an equally likely
world, and in each robot's frame the mirror is y -> -y: every lateral offset, lateral velocity
and heading change changes sign, and every distance, radius, flag and count stays.  The right
command in the mirrored world is the mirrored command: the same speed, the opposite heading
change (`to_env_action`: heading = tanh(u1) * max_turn, and tanh is odd).

Why (issue 11): fitted to the safety teacher's labels, the network learns the encounters it is
shown and not the rule (`tools/teacher_error.py --fit-steps`: the held-out heading error
rises).  The mirrored labels are a second, exact set of encounters at no simulation cost, and
they tie each encounter to its mirror image.
"""

from __future__ import annotations

import dataclasses

import torch

from policies.model import TorchObs

EGO_LATERAL = (1, 6)
"""ego columns that change sign: vy, last_turn (`sim_node.observation` layouts)"""
ROBOT_LATERAL = (1, 3, 8)
"""observed-robot columns: dy, vy, intent_dy"""
OBSTACLE_LATERAL = (1, 3)
"""obstacle columns: dy, vy"""
TARGET_LATERAL = (1,)
"""target columns: dy"""


def _flip(x: torch.Tensor, columns: tuple[int, ...]) -> torch.Tensor:
    """x with the given last-axis columns negated (those it has: older models read fewer)."""
    sign = torch.ones(x.shape[-1], dtype=x.dtype)
    sign[[c for c in columns if c < x.shape[-1]]] = -1.0
    return x * sign


def mirror_observation(obs: TorchObs) -> TorchObs:
    """The observation of the mirrored world: the masks, the communication graph and the row
    order (by distance) are the same; the lateral columns change sign."""
    return dataclasses.replace(
        obs, ego=_flip(obs.ego, EGO_LATERAL), robots=_flip(obs.robots, ROBOT_LATERAL),
        obstacles=_flip(obs.obstacles, OBSTACLE_LATERAL),
        targets=_flip(obs.targets, TARGET_LATERAL))


def mirror_raw(raw: torch.Tensor) -> torch.Tensor:
    """(..., 2) pre-squash commands [speed, heading change] of the mirrored world."""
    return raw * torch.tensor([1.0, -1.0], dtype=raw.dtype)
