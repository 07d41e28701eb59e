"""Local encoders of the learned baselines, so they share HRMR-Navi's heads, trainer and nodes.

Only the step "observation -> local encoding h_hat" differs between the methods compared in
Section V; the target encoder, the communication protocol (when there is one), the actor and
critic heads and MEPPO are the same code.  What each baseline is, exactly, is written down in
docs/baselines.md.

- `AgentRowsLSTM` (GA3C-CADRL-style): every observed agent (robots and obstacles alike) as one
  feature row, fed to an LSTM farthest first so that the nearest agent is freshest in the
  final hidden state; that state joined with the ego features is the encoding.  No graph, no
  relations between agents; used with K = 0 hops (no communication).
- `AttentionPoolEncoder` (TA-Policy-style): the ego embedding attends separately over the
  observed robots and over the observed obstacles (one soft-attention pooling per group,
  no relation between the observed agents, no learned weighting between the groups); the
  two pooled vectors and the ego embedding are concatenated.  Used with mean-aggregated
  learned communication (see `model._attend`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from sim_node.observation import OBST_DIM
from sim_node.observation import ROBOT_DIM_BASE as ROBOT_DIM

AGENT_DIM = ROBOT_DIM + 1
"""LSTM input row: [dx, dy, vx, vy, radius, distance, arrived (0 for obstacles), is_robot]."""
_DISTANCE_COL = 5


def agent_rows(robots, robots_mask, obstacles, obstacles_mask):
    """Robots and obstacles as one padded set of AGENT_DIM rows (..., R + O, AGENT_DIM)."""
    lead = obstacles.shape[:-1]
    obst = torch.cat([obstacles, torch.zeros(lead + (ROBOT_DIM - OBST_DIM,),
                                             dtype=obstacles.dtype)], dim=-1)
    rob_flag = torch.ones(robots.shape[:-1] + (1,), dtype=robots.dtype)
    obst_flag = torch.zeros(lead + (1,), dtype=obstacles.dtype)
    rows = torch.cat([torch.cat([robots, rob_flag], -1), torch.cat([obst, obst_flag], -1)], -2)
    return rows, torch.cat([robots_mask, obstacles_mask], dim=-1)


class AgentRowsLSTM(nn.Module):
    """GA3C-CADRL's variable-size input: an LSTM over the agents sorted farthest first."""

    def __init__(self, ego_dim: int, hidden: int):
        super().__init__()
        self.cell = nn.LSTMCell(AGENT_DIM, hidden)
        self.fuse = nn.Sequential(nn.Linear(ego_dim + hidden, hidden), nn.ReLU())

    def forward(self, ego, rows, mask):
        lead, m = rows.shape[:-2], rows.shape[-2]
        batch = math.prod(lead)  # explicit: a robot that observes nobody has m = 0 rows
        x = rows.reshape(batch, m, rows.shape[-1])
        present = mask.reshape(batch, m)
        # Farthest first; padding sorts before every real row and never updates the state.
        key = torch.where(present, x[..., _DISTANCE_COL], torch.full_like(x[..., 0], math.inf))
        order = torch.argsort(key, dim=-1, descending=True)
        x = torch.gather(x, 1, order.unsqueeze(-1).expand_as(x))
        present = torch.gather(present, 1, order)
        h = x.new_zeros(x.shape[0], self.cell.hidden_size)
        c = torch.zeros_like(h)
        for t in range(m):
            h_new, c_new = self.cell(x[:, t], (h, c))
            keep = present[:, t].unsqueeze(-1)
            h = torch.where(keep, h_new, h)
            c = torch.where(keep, c_new, c)
        h = h.reshape(lead + (h.shape[-1],))
        return self.fuse(torch.cat([ego, h], dim=-1))


class AttentionPoolEncoder(nn.Module):
    """TA-Policy-style: per-group soft-attention pooling from the ego embedding, concatenated."""

    def __init__(self, hidden: int):
        super().__init__()
        self.scale = 1.0 / math.sqrt(hidden)
        self.query = nn.Linear(hidden, hidden, bias=False)
        self.key_robots = nn.Linear(hidden, hidden, bias=False)
        self.key_obstacles = nn.Linear(hidden, hidden, bias=False)
        self.fuse = nn.Sequential(nn.Linear(3 * hidden, hidden), nn.ReLU())

    def _pool(self, query, key_layer, emb, mask):
        logits = (key_layer(emb) @ query.unsqueeze(-1)).squeeze(-1) * self.scale
        weights = torch.softmax(logits.masked_fill(~mask, -1e9), dim=-1) * mask.to(emb.dtype)
        return (weights.unsqueeze(-1) * emb).sum(-2)

    def forward(self, ego_emb, robot_emb, robots_mask, obst_emb, obstacles_mask):
        query = self.query(ego_emb)
        pooled_r = self._pool(query, self.key_robots, robot_emb, robots_mask)
        pooled_o = self._pool(query, self.key_obstacles, obst_emb, obstacles_mask)
        return self.fuse(torch.cat([ego_emb, pooled_r, pooled_o], dim=-1))
