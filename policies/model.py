"""The HRMR-Navi network (Section IV-B, Algorithm 1) in its decentralised and batched forms.

One robot's decision is three steps, each a function of this module that the ROS robot node
calls on its own observation and the messages it hears:

    state = local_encoding(model, obs)                 # Eq. 6-10 + target encoder -> h_hat, Q/K/V
    for hop in range(model.config.hops):
        state = communication_hop(model, state, msgs)  # msgs: neighbours' (Q, K, V) of this hop
    out = act(model, state)                            # action, log-prob, entropy, value

Every tensor has arbitrary leading dimensions `...`: `()` for one robot in the robot node,
`(B, N)` (env, robot) in training.  `batched_forward` is those same functions applied to all
robots at once, with `comm_mask (B, N, N)` selecting whose messages each robot receives, so the
two forms give the same numbers (tests/test_policy_model.py proves it).

Actions: `raw (..., 2)` is the pre-squash Gaussian sample u; the robot's command is
tanh(u) mapped to speed in [0, v_pref] and heading change in [-max_turn, max_turn]
(`to_env_action`); `target (...)` int64 is the index of the chosen target row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from policies.baseline_encoders import AgentRowsLSTM, AttentionPoolEncoder, agent_rows
from policies.config import ModelConfig
from policies.safety_filter import DEFAULT_GRID
from sim_node.observation import (
    EGO_DIM,
    EGO_DIM_BASE,
    OBST_DIM,
    ROBOT_DIM,
    ROBOT_DIM_BASE,
    TARGET_DIM,
    TARGET_DIM_BASE,
    TARGET_DIM_INTENTS,
    LocalObservation,
)

_NEG = -1e9  # logit of a masked entry: exp underflows to exactly 0, never NaN


@dataclass
class TorchObs:
    """`LocalObservation` as torch tensors, leading dims `...` = () for one robot or (B, N).

    ego (..., 6); robots (..., R, 7) + robots_mask (..., R); obstacles (..., O, 6) +
    obstacles_mask (..., O); targets (..., T, 4) + targets_mask (..., T); active (...);
    comm_mask (B, N, N) only in the batched form (None for one robot).
    """

    ego: torch.Tensor
    robots: torch.Tensor
    robots_mask: torch.Tensor
    obstacles: torch.Tensor
    obstacles_mask: torch.Tensor
    targets: torch.Tensor
    targets_mask: torch.Tensor
    active: torch.Tensor
    comm_mask: torch.Tensor | None = None

    @staticmethod
    def from_numpy(obs: LocalObservation) -> TorchObs:
        """The batched (B, N) form of a numpy observation (no copy where possible)."""
        t = torch.from_numpy
        return TorchObs(
            ego=t(np.ascontiguousarray(obs.ego, dtype=np.float32)),
            robots=t(np.ascontiguousarray(obs.robots, dtype=np.float32)),
            robots_mask=t(np.ascontiguousarray(obs.robots_mask, dtype=bool)),
            obstacles=t(np.ascontiguousarray(obs.obstacles, dtype=np.float32)),
            obstacles_mask=t(np.ascontiguousarray(obs.obstacles_mask, dtype=bool)),
            targets=t(np.ascontiguousarray(obs.targets, dtype=np.float32)),
            targets_mask=t(np.ascontiguousarray(obs.targets_mask, dtype=bool)),
            active=t(np.ascontiguousarray(obs.active, dtype=bool)),
            comm_mask=t(np.ascontiguousarray(obs.comm_mask, dtype=bool)),
        )

    def robot(self, env: int, robot: int) -> TorchObs:
        """One robot's own observation (leading dims ()), as its robot node would hold it."""
        return TorchObs(
            ego=self.ego[env, robot],
            robots=self.robots[env, robot],
            robots_mask=self.robots_mask[env, robot],
            obstacles=self.obstacles[env, robot],
            obstacles_mask=self.obstacles_mask[env, robot],
            targets=self.targets[env, robot],
            targets_mask=self.targets_mask[env, robot],
            active=self.active[env, robot],
        )

    def map(self, fn) -> TorchObs:
        """Apply `fn` to every tensor (e.g. indexing a minibatch along dim 0)."""
        return TorchObs(**{k: (None if v is None else fn(v)) for k, v in self.__dict__.items()})


@dataclass
class RobotState:
    """A robot's state between the steps of one decision (leading dims `...`).

    h_hat: local encoding (Eq. 9); h: current embedding (h_hat before hop 0, then updated);
    q, k, v: the message this robot sends in hop `hop` (None after the last hop);
    target_enc: pooled target encoding; target_emb (..., T, D) + target_valid (..., T): the
    per-target embeddings and which rows may be chosen; target_rows (..., T) the observation
    row of each (None: all rows, in order; see `nearest_target_rows`).
    """

    h_hat: torch.Tensor
    h: torch.Tensor
    q: torch.Tensor | None
    k: torch.Tensor | None
    v: torch.Tensor | None
    target_enc: torch.Tensor
    target_emb: torch.Tensor
    target_valid: torch.Tensor
    hop: int = 0
    target_rows: torch.Tensor | None = None
    clearance: torch.Tensor | None = None
    """(..., CLEARANCE_DIM) what the heads read beside h (`ModelConfig.clearance`), else None"""

    def message(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(Q, K, V) this robot sends to its in-range neighbours in the current hop."""
        if self.q is None:
            raise RuntimeError("no message: all communication hops are done")
        return self.q, self.k, self.v


@dataclass
class PolicyOutput:
    """act(): raw (..., 2) pre-squash action, target (...) int64, log_prob, entropy, value (...)."""

    raw: torch.Tensor
    target: torch.Tensor
    log_prob: torch.Tensor
    entropy: torch.Tensor
    value: torch.Tensor
    speed_entropy: torch.Tensor
    """the speed component's share of `entropy` (MEPPO can weight it on its own)"""
    mean: torch.Tensor | None = None
    """(..., 2) the Gaussian's mean, pre-squash: the deterministic action (the safety
    teacher's term pulls it)"""


THIN_INPUT = 32
"""below this many input features a linear layer is a `ThinInputLinear`"""


class ThinInputLinear(nn.Linear):
    """nn.Linear whose weight gradient autograd takes as x^T @ grad, not grad^T @ x.

    F.linear multiplies by the transposed view W^T, and for that layout autograd computes
    the weight gradient as grad^T @ x, an (out x rows) @ (rows x in) product that MKL runs
    several times slower than x^T @ grad when `in` is a handful of columns
    (`tools/linear_grad_bench.py`: forward + backward 2.5-4.8x faster with 4-11 inputs,
    alike from 16 up).  Those are the first layers of f_ego, f_r, f_o and the
    target encoder, run on every observation row (torch.profiler put the target rows' at 5%
    of a 20/10 update).  A contiguous copy of W^T (in x out, a few hundred numbers) makes
    autograd take the fast form.  The forward is the same product: a seed-777 evaluation of
    hrmr-navi-scal-v6 gives bit-for-bit the same records.  Same parameters and state-dict
    keys as nn.Linear, so checkpoints load either way.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() < 2:
            return super().forward(x)
        w_t = self.weight.t().contiguous()
        flat = x.reshape(-1, x.shape[-1])
        y = torch.addmm(self.bias, flat, w_t) if self.bias is not None else flat @ w_t
        return y.view(*x.shape[:-1], self.out_features)


def _linear(n_in: int, n_out: int, bias: bool = True) -> nn.Linear:
    return (ThinInputLinear if n_in < THIN_INPUT else nn.Linear)(n_in, n_out, bias=bias)


def _mlp(sizes: list[int], last_act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(_linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim restricted to `mask`; all-False rows give all-zero weights."""
    weights = torch.softmax(logits.masked_fill(~mask, _NEG), dim=-1)
    return weights * mask.to(weights.dtype)


class RelationalGCN(nn.Module):
    """Eq. 6-8: R = softmax(A W_theta W_phi^T A^T / sqrt(D)), H <- relu(R H W^l + H), L layers.

    Input A (..., M, D) with row 0 the ego embedding, mask (..., M) (row 0 always True);
    output the first row of H^L (..., D), the group embedding.  With L = 0 (ablation) the
    group embedding is the masked mean of A's rows.  The 1/sqrt(D) scale keeps the relation
    logits of 128-d embeddings from saturating (the paper writes the unscaled product).
    """

    def __init__(self, hidden: int, layers: int):
        super().__init__()
        self.scale = 1.0 / math.sqrt(hidden)
        self.w_theta = nn.Linear(hidden, hidden, bias=False)
        self.w_phi = nn.Linear(hidden, hidden, bias=False)
        self.layers = nn.ModuleList(nn.Linear(hidden, hidden, bias=False) for _ in range(layers))
        self._relation_cache: tuple[tuple, torch.Tensor] | None = None

    def relation_weight(self) -> torch.Tensor:
        """W_theta^T W_phi (D x D), so that the logits A W_theta^T W_phi A^T take one product
        over A's rows instead of two (a sixth of a decision's FLOPs at k = 8).

        Without a gradient to take it is kept while both weights are unchanged (their version
        counters and storage): a robot's single decision would otherwise pay D^3 for it."""
        wt, wp = self.w_theta.weight, self.w_phi.weight
        if torch.is_grad_enabled() and (wt.requires_grad or wp.requires_grad):
            return wt.t() @ wp
        key = (wt._version, wp._version, wt.data_ptr(), wp.data_ptr(), wt.dtype)
        if self._relation_cache is None or self._relation_cache[0] != key:
            with torch.no_grad():
                self._relation_cache = (key, wt.t() @ wp)
        return self._relation_cache[1]

    def forward(self, a: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if not self.layers:
            w = mask.to(a.dtype).unsqueeze(-1)
            return (a * w).sum(-2) / w.sum(-2).clamp(min=1.0)
        logits = (a @ self.relation_weight()) @ a.transpose(-1, -2) * self.scale
        relation = masked_softmax(logits, mask.unsqueeze(-2))
        h = a
        *inner, last = self.layers
        for layer in inner:
            h = torch.relu(relation @ layer(h) + h)
        # Only row 0 of the last layer is used, and W^L has no bias: (R H) W = R (H W), so
        # the last layer mixes first and multiplies one row, not all M of them (at k = 8 that
        # was 13% of a decision's FLOPs).
        mixed = (relation[..., :1, :] @ h).squeeze(-2)
        return torch.relu(last(mixed) + h[..., 0, :])


class HRMRNavi(nn.Module):
    """The hierarchical relational graph network with attention communication and two heads.

    Use through the module functions `local_encoding`, `communication_hop`, `act` and
    `batched_forward`; the module only owns the parameters.
    """

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        d = config.hidden
        if config.architecture == "lstm":
            self.lstm = AgentRowsLSTM(ego_columns(config), d)
        else:
            self.f_ego = _mlp([ego_columns(config), d])
            self.f_r = _mlp([ROBOT_DIM if config.intents else ROBOT_DIM_BASE, d])
            self.f_o = _mlp([OBST_DIM + (CLOSING_DIM if config.obstacle_closing else 0), d])
            if config.architecture == "ta":
                self.pool = AttentionPoolEncoder(d)
            elif config.hierarchical:
                self.gcn_robots = RelationalGCN(d, config.gcn_layers)
                self.gcn_obstacles = RelationalGCN(d, config.gcn_layers)
                self.group_query = nn.Linear(d, d, bias=False)  # W_q (Eq. 10)
                self.group_key = nn.Linear(d, d, bias=False)  # W_k (Eq. 10)
            else:
                self.gcn_all = RelationalGCN(d, config.gcn_layers)
        # first target MLP: per-target embedding
        self.target_row = _mlp([target_columns(config), d, d])
        self.target_pool = _mlp([d, d])  # second target MLP: over the pooled embeddings
        hops = config.hops
        self.w_q = nn.ModuleList(nn.Linear(d, d, bias=False) for _ in range(hops))
        self.w_k = nn.ModuleList(nn.Linear(d, d, bias=False) for _ in range(hops))
        self.w_v = nn.ModuleList(nn.Linear(d, d, bias=False) for _ in range(hops))
        self.w_out = nn.ModuleList(nn.Linear(d, d) for _ in range(hops))
        # h <- MLP([h, V', target encoding]); with K = 0 one MLP fuses [h_hat, 0, targets].
        self.update = nn.ModuleList(_mlp([3 * d, d, d]) for _ in range(max(hops, 1)))
        heads_in = d + (CLEARANCE_DIM if config.clearance else 0)
        self.critic = _mlp([heads_in, d, 1], last_act=False)
        self.actor = _mlp([heads_in, d, 4], last_act=False)  # mean (2) and log-std (2) of u
        self.target_query = nn.Linear(d, d, bias=False)


def _messages(model: HRMRNavi, h: torch.Tensor, hop: int):
    if hop >= model.config.hops:
        return None, None, None
    return model.w_q[hop](h), model.w_k[hop](h), model.w_v[hop](h)


def target_columns(config) -> int:
    """How many leading target columns a model of `config` reads."""
    if not config.intents:
        return TARGET_DIM_BASE
    return TARGET_DIM if config.own_intent else TARGET_DIM_INTENTS


def ego_columns(config: ModelConfig) -> int:
    """How many leading ego columns a model of `config` reads."""
    return EGO_DIM if config.last_turn else EGO_DIM_BASE


LAST_TURN_GAIN = 8.0
"""the `last_turn` column enters f_ego times this.  Why: a fine-tune widens f_ego with a zero
column, and Adam moves a weight by about the step size per update whatever its input's
scale, so the output moves with the input's scale: new columns at gain 1 reached a mean |w|
of 0.003-0.008 in 32 updates against 0.05 for the columns beside them (runs G38-G39,
policies/training/README.md).  Times 8 was not enough either: run G52's 32 updates left the
column at a mean |w| of 0.0012 (0.01 with the gain) against 0.20-0.23 for the other ego
columns."""


def _ego_input(model: HRMRNavi, ego: torch.Tensor) -> torch.Tensor:
    """What f_ego (or the LSTM) reads of the model's ego columns."""
    if not model.config.last_turn:
        return ego
    return torch.cat([ego[..., :EGO_DIM_BASE], ego[..., EGO_DIM_BASE:] * LAST_TURN_GAIN], -1)


def model_columns(model: HRMRNavi, obs: TorchObs) -> TorchObs:
    """What this model reads of an observation: without `intents`, the robot and target
    columns as they were before intents existed (older checkpoints keep working), without
    `own_intent` those before it; without `last_turn` the ego columns before it; with
    `max_observed` k, only the first (nearest) k robot and obstacle rows."""
    cfg = model.config
    k = cfg.max_observed or None
    target_cols = target_columns(cfg)
    ego_cols = ego_columns(cfg)
    if (cfg.intents and target_cols == obs.targets.shape[-1] and ego_cols == obs.ego.shape[-1]
            and (k is None or (obs.robots.shape[-2] <= k and obs.obstacles.shape[-2] <= k))):
        return obs
    robot_cols = ROBOT_DIM if cfg.intents else ROBOT_DIM_BASE
    return TorchObs(obs.ego[..., :ego_cols], obs.robots[..., :k, :robot_cols],
                    obs.robots_mask[..., :k],
                    obs.obstacles[..., :k, :], obs.obstacles_mask[..., :k],
                    obs.targets[..., :target_cols], obs.targets_mask, obs.active, obs.comm_mask)


def local_encoding(model: HRMRNavi, obs: TorchObs, packed: bool = False) -> RobotState:
    """Steps 1-5 of Algorithm 1 for one robot (or all, leading dims `...`): obs -> h_hat, Q/K/V.

    Only the robot's own observation is used (its frame, its sensing range).  `packed`: the
    hierarchical model's group GCNs run on each robot's observed rows only
    (`_packed_group`), the same numbers up to float summation order.
    """
    cfg = model.config
    obs = model_columns(model, obs)
    if cfg.architecture == "lstm":
        rows, rows_mask = agent_rows(obs.robots, obs.robots_mask, obs.obstacles,
                                     obs.obstacles_mask)
        h_hat = model.lstm(_ego_input(model, obs.ego), rows, rows_mask)
        return _with_targets(model, obs, h_hat)
    ego = model.f_ego(_ego_input(model, obs.ego))  # W_theta x_i, (..., D)
    if cfg.architecture == "hrmr" and cfg.hierarchical:
        h_hat, _ = _hierarchical(model, obs, ego, packed=packed)
        return _with_targets(model, obs, h_hat)
    rob = model.f_r(obs.robots)
    obst = _obstacle_rows(model, obs.ego, obs.obstacles, obs.obstacles_mask)
    if cfg.architecture == "ta":
        h_hat = model.pool(ego, rob, obs.robots_mask, obst, obs.obstacles_mask)
    else:
        ones = torch.ones(obs.ego.shape[:-1] + (1,), dtype=torch.bool)
        a = torch.cat([ego.unsqueeze(-2), rob, obst], dim=-2)
        mask = torch.cat([ones, obs.robots_mask, obs.obstacles_mask], dim=-1)
        h_hat = model.gcn_all(a, mask)
    return _with_targets(model, obs, h_hat)


def _hierarchical(model: HRMRNavi, obs: TorchObs, ego: torch.Tensor, packed: bool = False
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 6-10: a relational GCN per group (robots, obstacles), then the groups weighted by
    the ego's attention: (h_hat (..., D), gamma (..., 2), the robot and obstacle weights).
    `packed` (and the observed rows first, as the simulator gives them): each robot-step's
    groups on its observed rows only (`_packed_group`)."""
    if packed and _rows_are_prefixes(obs):
        flat_ego = obs.ego.flatten(0, -2)
        flat_robots = obs.robots.flatten(0, -3)
        flat_obstacles = obs.obstacles.flatten(0, -3)

        def obstacle_rows(idx: torch.Tensor, c: int) -> torch.Tensor:
            observed = torch.ones(len(idx), c, dtype=torch.bool)
            return _obstacle_rows(model, flat_ego[idx], flat_obstacles[idx, :c], observed)

        h_r = _packed_group(model.gcn_robots, ego, obs.robots_mask,
                            lambda idx, c: model.f_r(flat_robots[idx, :c]))
        h_o = _packed_group(model.gcn_obstacles, ego, obs.obstacles_mask, obstacle_rows)
    else:
        ego_row = ego.unsqueeze(-2)
        ones = torch.ones(obs.ego.shape[:-1] + (1,), dtype=torch.bool)
        rob = model.f_r(obs.robots)
        obst = _obstacle_rows(model, obs.ego, obs.obstacles, obs.obstacles_mask)
        h_r = model.gcn_robots(torch.cat([ego_row, rob], dim=-2),
                               torch.cat([ones, obs.robots_mask], dim=-1))
        h_o = model.gcn_obstacles(torch.cat([ego_row, obst], dim=-2),
                                  torch.cat([ones, obs.obstacles_mask], dim=-1))
    groups = torch.stack([h_r, h_o], dim=-2)  # (..., 2, D)
    present = torch.stack([obs.robots_mask.any(-1), obs.obstacles_mask.any(-1)], dim=-1)
    present = present | ~present.any(-1, keepdim=True)  # nothing observed: both groups
    query = model.group_query(ego)
    logits = (model.group_key(groups) @ query.unsqueeze(-1)).squeeze(-1)
    gamma = masked_softmax(logits / math.sqrt(model.config.hidden), present)  # Eq. 10
    return (gamma.unsqueeze(-1) * groups).sum(-2), gamma  # Eq. 9


def _rows_are_prefixes(obs: TorchObs) -> bool:
    """Whether every robot's observed robot and obstacle rows come first (the simulator sorts
    them nearest first and pads after them), as `_packed_group` needs."""
    return all(not bool((mask[..., 1:] & ~mask[..., :-1]).any())
               for mask in (obs.robots_mask, obs.obstacles_mask))


def _packed_group(gcn: RelationalGCN, ego: torch.Tensor, mask: torch.Tensor,
                  encode_rows) -> torch.Tensor:
    """`gcn` over [ego, observed rows] of every robot-step (leading dims `...`), the robot-
    steps grouped by how many rows they observe and each group run on exactly that many:
    padded rows are masked out of every softmax, so dropping them changes only the summation
    order.  Why: the update encodes k = 8 row slots per group while a robot at 20/10 observes
    3.7 robots and 2.1 obstacles on average, so most of its rows' matmuls were on padding.
    `encode_rows(idx, c)` gives the row embeddings (len(idx), c, D) of flat robot-steps
    `idx`, all of which observe c rows."""
    lead = ego.shape[:-1]
    flat_ego = ego.reshape(-1, ego.shape[-1])
    if flat_ego.shape[0] == 0:  # nothing to encode: an empty (..., D), as the padded path gives
        return ego
    counts = mask.reshape(flat_ego.shape[0], -1).sum(-1)
    order = torch.argsort(counts, stable=True)
    sizes = torch.bincount(counts, minlength=mask.shape[-1] + 1).tolist()
    parts, start = [], 0
    for c, size in enumerate(sizes):
        if size == 0:
            continue
        idx = order[start:start + size]
        start += size
        a = flat_ego[idx].unsqueeze(-2)
        if c:
            a = torch.cat([a, encode_rows(idx, c)], dim=-2)
        parts.append(gcn(a, torch.ones(a.shape[:-1], dtype=torch.bool)))
    out = torch.cat(parts) if len(parts) > 1 else parts[0]
    return out[torch.argsort(order)].reshape(*lead, -1)


def group_attention(model: HRMRNavi, obs: TorchObs) -> torch.Tensor:
    """gamma (..., 2) of Eq. 10, the weights a robot gives its robot and obstacle groups:
    what failure analysis asks of a hierarchical model (`tools/obstacle_hits.py
    --attention`)."""
    if model.config.architecture != "hrmr" or not model.config.hierarchical:
        raise ValueError("group attention exists only in the hierarchical hrmr model")
    obs = model_columns(model, obs)
    _, gamma = _hierarchical(model, obs, model.f_ego(_ego_input(model, obs.ego)))
    return gamma


CLOSING_DIM = 6
CLOSING_HORIZON_S = 4.0
"""the time to the closest approach is clipped to this horizon"""


def obstacle_closing_features(ego: torch.Tensor, obstacles: torch.Tensor,
                              mask: torch.Tensor) -> torch.Tensor:
    """Per obstacle row (..., O, CLOSING_DIM): [relative vx, vy, closing speed, time to the
    closest approach, surface gap at it, surface gap now], all from the robot's own
    observation (its frame), zero on padded rows.  The closest approach is that of both
    keeping their current velocities, within CLOSING_HORIZON_S.  Units are the robot's own:
    speeds in v_pref, times in s, gaps in s at v_pref.  Why not m and m/s: a first layer's
    Adam step moves a weight by about the step size whatever the input's scale, so columns
    of 0.1-0.3 (m/s at v_pref 0.2) learn several times slower than these; zero-widened from
    a trained policy, such columns' weights grew to a mean |w| of 0.0012 in 40 updates (run G9)."""
    p = obstacles[..., 0:2]
    rel_v = obstacles[..., 2:4] - ego[..., None, 0:2]
    radii = obstacles[..., 4] + ego[..., None, 2]
    dist = obstacles[..., 5]
    v_pref = ego[..., None, 3].clamp(min=1e-3)
    approach = -(p * rel_v).sum(-1)  # > 0 while closing in
    closing = approach / dist.clamp(min=1e-6)
    t_ca = (approach / (rel_v * rel_v).sum(-1).clamp(min=1e-9)).clamp(0.0, CLOSING_HORIZON_S)
    gap_ca = torch.linalg.vector_norm(p + rel_v * t_ca.unsqueeze(-1), dim=-1) - radii
    feats = torch.cat([rel_v / v_pref.unsqueeze(-1),
                       torch.stack([closing / v_pref, t_ca, gap_ca / v_pref,
                                    (dist - radii) / v_pref], dim=-1)], dim=-1)
    return feats * mask.unsqueeze(-1).to(feats.dtype)


CLEARANCE_TURNS = DEFAULT_GRID[1]
"""heading changes of the fan, evenly from -CLEARANCE_MAX_TURN to +CLEARANCE_MAX_TURN: the
safety filter's default grid, whose choice the fan's columns are meant to inform"""
CLEARANCE_MAX_TURN = math.radians(60.0)
"""the fan's widest heading change: the scenarios' max_turn"""
CLEARANCE_HORIZON_S = 3.0
"""a command clear this long counts as clear: the safety teacher's 12 steps of 0.25 s"""
CLEARANCE_DIM = 2 * (CLEARANCE_TURNS + 1)


def clearance_features(obs: TorchObs) -> torch.Tensor:
    """(..., CLEARANCE_DIM): for each command of a fan (CLEARANCE_TURNS heading changes at
    v_pref, then a stop), how soon the robot driving it straight on first touches an observed
    obstacle moving straight on at its current velocity: 1 - t / CLEARANCE_HORIZON_S (0: clear
    for the whole horizon, 1: touching now); then the same against the observed robots.  From
    the robot's own observation (its frame: x along its heading), in closed form: the first
    root of |p + w t| = r_i + r_j.  Why 0 for clear: most commands are clear most of the time,
    so the columns are zero there, change nothing where nothing is near, and their first-layer
    weights get gradients only from the encounters (as 1 for clear they learned about a third
    as fast: mean |w| 0.0004 after 6 updates at step size 1e-4, against 0.0006 after 3)."""
    ego = obs.ego
    angles = torch.linspace(-CLEARANCE_MAX_TURN, CLEARANCE_MAX_TURN, CLEARANCE_TURNS,
                            dtype=ego.dtype)
    stop = torch.zeros(1, 2, dtype=ego.dtype)
    fan = torch.cat([torch.stack([angles.cos(), angles.sin()], -1), stop])
    commands = fan * ego[..., None, 3:4]  # (..., K, 2) [m/s]
    groups = [(obs.obstacles, obs.obstacles_mask), (obs.robots, obs.robots_mask)]
    return torch.cat([_first_contact(ego, rows, mask, commands) for rows, mask in groups], -1)


def _first_contact(ego: torch.Tensor, rows: torch.Tensor, mask: torch.Tensor,
                   commands: torch.Tensor) -> torch.Tensor:
    """(..., K): how soon (1 - t / CLEARANCE_HORIZON_S) the earliest first contact over the
    rows (..., R, >= 5: dx, dy, vx, vy, radius) of each command (..., K, 2) comes."""
    p = rows[..., None, 0:2]  # (..., R, 1, 2)
    w = rows[..., None, 2:4] - commands.unsqueeze(-3)  # (..., R, K, 2)
    reach = (rows[..., 4] + ego[..., None, 2])[..., None]  # (..., R, 1)
    a = (w * w).sum(-1)
    b = (p * w).sum(-1)  # half the quadratic's b
    c = (p * p).sum(-1) - reach * reach
    disc = b * b - a * c
    meets = (b < 0.0) & (disc >= 0.0) & (a > 1e-12)
    root = (-b - disc.clamp(min=0.0).sqrt()) / a.clamp(min=1e-12)
    t = torch.where(meets, root, torch.full_like(root, CLEARANCE_HORIZON_S))
    t = torch.where(c <= 0.0, torch.zeros_like(t), t)  # touching already
    t = t.clamp(0.0, CLEARANCE_HORIZON_S)
    t = torch.where(mask[..., None], t, torch.full_like(t, CLEARANCE_HORIZON_S))
    if t.shape[-2] == 0:
        return torch.zeros(commands.shape[:-1], dtype=ego.dtype)
    return 1.0 - t.amin(-2) / CLEARANCE_HORIZON_S


def _obstacle_rows(model: HRMRNavi, ego: torch.Tensor, obstacles: torch.Tensor,
                   mask: torch.Tensor) -> torch.Tensor:
    """f_o of the obstacle rows (raw ego (..., 6), rows (..., O, 6), mask (..., O)), with the
    closing features when the model reads them."""
    if model.config.obstacle_closing:
        obstacles = torch.cat([obstacles, obstacle_closing_features(ego, obstacles, mask)],
                              dim=-1)
    return model.f_o(obstacles)


def _with_targets(model: HRMRNavi, obs: TorchObs, h_hat: torch.Tensor) -> RobotState:
    """Target encoder (shared by every architecture) and the first hop's message."""
    cfg = model.config
    rows = nearest_target_rows(obs.targets, obs.targets_mask, cfg.max_targets,
                               cfg.mask_claimed_targets)
    targets, tmask = obs.targets, obs.targets_mask
    if rows is not None:
        targets = targets.gather(-2, rows.unsqueeze(-1).expand(*rows.shape, targets.shape[-1]))
        tmask = tmask.gather(-1, rows)
    if bool(tmask.all()):  # every target is known (as the simulator gives them): no weights
        # the MLP up to its last ReLU, which _ReluMean applies
        target_emb, pooled = _ReluMean.apply(model.target_row[:-1](targets))  # (..., T, D)
    else:
        target_emb = model.target_row(targets)  # (..., T, D)
        w = tmask.to(target_emb.dtype).unsqueeze(-1)
        pooled = (target_emb * w).sum(-2) / w.sum(-2).clamp(min=1.0)
    target_enc = model.target_pool(pooled)
    valid = tmask
    if cfg.mask_claimed_targets:
        unclaimed = tmask & (targets[..., 3] < 0.5)
        valid = torch.where(unclaimed.any(-1, keepdim=True), unclaimed, tmask)
    valid = valid | ~valid.any(-1, keepdim=True)  # no rows at all: keep the softmax finite
    q, k, v = _messages(model, h_hat, 0)
    clearance = clearance_features(obs) * cfg.clearance_gain if cfg.clearance else None
    return RobotState(h_hat, h_hat, q, k, v, target_enc, target_emb, valid, hop=0,
                      target_rows=rows, clearance=clearance)


def nearest_target_rows(targets: torch.Tensor, mask: torch.Tensor, k: int,
                        claimed_last: bool) -> torch.Tensor | None:
    """The k target rows a robot encodes (..., k), or None when it encodes them all (k = 0 or
    at most k rows).  Order: observed before unobserved, then (with `claimed_last`) unclaimed
    before claimed, then nearest first; ties keep the row order, so the rollout and the
    update pick the same rows from the same observation.  Unclaimed first because a claimed
    target is chosen only when no unclaimed one is observed: cutting a far free target for a
    near claimed one would leave the robot nothing to head for."""
    if not k or targets.shape[-2] <= k:
        return None
    rank = (~mask).to(torch.int64) * 2
    if claimed_last:
        rank = rank + (targets[..., 3] >= 0.5).to(torch.int64)
    by_distance = torch.sort(targets[..., 2], dim=-1, stable=True).indices
    by_rank = torch.sort(rank.gather(-1, by_distance), dim=-1, stable=True).indices
    return by_distance.gather(-1, by_rank)[..., :k]


def _mean_weights(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Equal weights over the received messages (all zero when none was received)."""
    heard = mask.to(dtype)
    return heard / heard.sum(-1, keepdim=True).clamp(min=1)


def _attend(model, hop, k_own, q_nb, v_nb, mask):
    """w_ij = softmax_j(Q_j . K_i / sqrt(d_k)) over received messages; V' = W_out sum_j w_ij V_j.

    k_own (..., D); q_nb, v_nb (..., M, D); mask (..., M).  No message: V' = W_out 0.
    """
    d = k_own.shape[-1]
    if model.config.architecture == "ta":  # learned messages, mean-aggregated (no attention)
        w = _mean_weights(mask, v_nb.dtype)
    else:
        logits = (q_nb @ k_own.unsqueeze(-1)).squeeze(-1) / math.sqrt(d)
        w = masked_softmax(logits, mask)
    return model.w_out[hop]((w.unsqueeze(-1) * v_nb).sum(-2))


def _update(model: HRMRNavi, state: RobotState, v_agg: torch.Tensor) -> RobotState:
    hop = state.hop
    h = model.update[hop](torch.cat([state.h, v_agg, state.target_enc], dim=-1))
    q, k, v = _messages(model, h, hop + 1)
    return RobotState(
        state.h_hat, h, q, k, v, state.target_enc, state.target_emb, state.target_valid, hop + 1,
        target_rows=state.target_rows, clearance=state.clearance,
    )


def communication_hop(
    model: HRMRNavi,
    state: RobotState,
    messages: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
) -> RobotState:
    """One hop for one robot: its state + the (Q, K, V) it received, each (M, D), M >= 0.

    Returns the new state, whose `message()` is what it sends in the next hop.
    """
    q_nb, _k_nb, v_nb = messages
    mask = torch.ones(q_nb.shape[:-1], dtype=torch.bool)
    return _update(model, state, _attend(model, state.hop, state.k, q_nb, v_nb, mask))


def batched_hop(model: HRMRNavi, state: RobotState, comm_mask: torch.Tensor) -> RobotState:
    """`communication_hop` for all robots of B envs: state (B, N, ...), comm_mask (B, N, N),
    [i, j] = robot i hears robot j.  The same sums as `_attend` over each robot's received
    messages, as two (N x D) @ (D x N) products: broadcasting every robot's copy of the
    team's messages made a (B, N, N, D) tensor, whose size grows as N^2 per env."""
    d = state.k.shape[-1]
    if model.config.architecture == "ta":
        w = _mean_weights(comm_mask, state.v.dtype)
    else:
        logits = state.k @ state.q.transpose(-1, -2) / math.sqrt(d)  # [i, j] = K_i . Q_j
        w = masked_softmax(logits, comm_mask)
    return _update(model, state, model.w_out[state.hop](w @ state.v))


def finish_hops(model: HRMRNavi, state: RobotState) -> RobotState:
    """With K = 0 hops: fuse [h_hat, 0, target encoding] into h (no messages)."""
    if model.config.hops == 0 and state.hop == 0:
        return _update(model, state, torch.zeros_like(state.h))
    return state


def _log1m_tanh_sq(u: torch.Tensor) -> torch.Tensor:
    """log(1 - tanh(u)^2), numerically stable."""
    return 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))


def act(
    model: HRMRNavi,
    state: RobotState,
    deterministic: bool = False,
    action: tuple[torch.Tensor, torch.Tensor] | None = None,
    generator: torch.Generator | None = None,
) -> PolicyOutput:
    """Heads on the final embedding h: sample (or score `action` = (raw, target)) and value.

    log_prob is that of the squashed action (tanh correction included) plus the target's.
    entropy is that of the action the robot executes (`squashed_entropy`) plus the
    categorical's: MEPPO must pay for randomness that changes the command, and a saturated
    speed component (tanh flat) changes nothing however wide the Gaussian.
    """
    cfg = model.config
    state = finish_hops(model, state)
    h = state.h
    heads_in = h if state.clearance is None else torch.cat([h, state.clearance], dim=-1)
    value = model.critic(heads_in).squeeze(-1)
    head = model.actor(heads_in)
    mean = head[..., :2]
    log_std = head[..., 2:].clamp(cfg.log_std_min, cfg.log_std_max)
    std = log_std.exp()
    query = model.target_query(h)
    t_logits = _TargetScores.apply(state.target_emb, query) / math.sqrt(cfg.hidden)
    t_logits = t_logits.masked_fill(~state.target_valid, _NEG)
    t_logp_all = torch.log_softmax(t_logits, dim=-1)
    rows = state.target_rows
    if action is not None:
        raw, target = action
        choice = target if rows is None else _row_position(rows, target)
    elif deterministic:
        raw, choice = mean, t_logits.argmax(-1)
    else:
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        raw = mean + std * noise
        probs = t_logp_all.exp().reshape(-1, t_logp_all.shape[-1])
        choice = torch.multinomial(probs, 1, generator=generator).reshape(mean.shape[:-1])
    if action is None:
        target = choice if rows is None else rows.gather(-1, choice.unsqueeze(-1)).squeeze(-1)
    z = (raw - mean) / std
    gauss_logp = (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_prob = gauss_logp - _log1m_tanh_sq(raw).sum(-1)
    log_prob = log_prob + t_logp_all.gather(-1, choice.unsqueeze(-1)).squeeze(-1)
    p = t_logp_all.exp()
    cat_entropy = -(p * t_logp_all).sum(-1)
    parts = squashed_entropy(mean, log_std, z.detach(), per_component=True)
    entropy = parts.sum(-1) + cat_entropy
    return PolicyOutput(raw, target, log_prob, entropy, value, speed_entropy=parts[..., 0],
                        mean=mean)


class _ReluMean(torch.autograd.Function):
    """z (..., T, D) -> (relu(z), its mean over T): the target rows' last activation and
    their pooled encoding in one node, so that the backward sums the two gradients that
    reach the rows and applies the ReLU's mask in two passes over them.  Autograd's own took
    seven passes over those chunk x N x T x D floats: the mean's gradient spread to every
    row, added to the scores' gradient, then the mask.  (What it and the other target-row
    changes gained together: `hrmr bench train` before and after, docs/results.md,
    "Benchmarks".)"""

    @staticmethod
    def forward(ctx, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        emb = torch.relu(z)
        ctx.save_for_backward(emb)
        ctx.set_materialize_grads(False)
        return emb, emb.mean(-2)

    @staticmethod
    def backward(ctx, grad_emb: torch.Tensor | None, grad_pooled: torch.Tensor | None):
        (emb,) = ctx.saved_tensors
        if grad_emb is None and grad_pooled is None:
            return None
        rows = emb.shape[-2]
        if grad_pooled is None:
            grad = grad_emb
        elif grad_emb is None:
            grad = (grad_pooled / rows).unsqueeze(-2).expand_as(emb)
        else:
            grad = torch.add(grad_emb, grad_pooled.unsqueeze(-2), alpha=1.0 / rows)
        return torch.ops.aten.threshold_backward(grad, emb, 0.0)


class _TargetScores(torch.autograd.Function):
    """emb (..., T, D) @ query (..., D) -> (..., T), the target logits before scaling.

    The same product as `(emb @ query.unsqueeze(-1)).squeeze(-1)`, with the gradient of emb
    taken as a broadcast product g x query: autograd's own is a batched matmul of inner size
    1, a memory-bound pass that ran at a fraction of the speed (torch.profiler put it at 6%
    of a 20/10 update)."""

    @staticmethod
    def forward(ctx, emb: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(emb, query)
        return (emb @ query.unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        emb, query = ctx.saved_tensors
        grad_emb = grad.unsqueeze(-1) * query.unsqueeze(-2) if ctx.needs_input_grad[0] else None
        grad_query = ((grad.unsqueeze(-2) @ emb).squeeze(-2)
                      if ctx.needs_input_grad[1] else None)
        return grad_emb, grad_query


def _row_position(rows: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Where the observation row `target` sits among the encoded `rows` (scoring a stored
    action): a row outside them was not chosen by this model from this observation."""
    match = rows == target.unsqueeze(-1)
    if not bool(match.any(-1).all()):
        raise ValueError("an action's target is not among the model's max_targets encoded "
                         "target rows for that observation (was it chosen from another one?)")
    return match.to(torch.int8).argmax(-1)


def squashed_entropy(mean: torch.Tensor, log_std: torch.Tensor, z: torch.Tensor,
                     per_component: bool = False) -> torch.Tensor:
    """Entropy of a = tanh(u), u ~ N(mean, std^2), estimated at the sample u = mean + std z.

    H(a) = H(u) + E[log |da/du|] = sum(log std + log sqrt(2 pi e)) + E[sum log(1 - tanh(u)^2)]
    (the estimator SAC uses, with the Gaussian part exact).  `z` is the sample's standard
    normal noise, detached: the gradient reaches mean and std through the reparameterised
    u, so maximising it moves the mean out of saturation as well as widening the Gaussian.
    In the update z is recovered from the stored action, so the value equals the rollout's.
    Measured in the normalised action box [-1, 1]^2 (unit-free; the physical command's
    entropy differs by the constant log(v_pref / 2 * max_turn)).  `per_component`: the
    (speed, heading) terms of the sum, last dimension kept.
    """
    u = mean + log_std.exp() * z
    parts = log_std + 0.5 * math.log(2 * math.pi * math.e) + _log1m_tanh_sq(u)
    return parts if per_component else parts.sum(-1)


def batched_forward(
    model: HRMRNavi,
    obs: TorchObs,
    deterministic: bool = False,
    action: tuple[torch.Tensor, torch.Tensor] | None = None,
    generator: torch.Generator | None = None,
    packed: bool = False,
) -> PolicyOutput:
    """All robots of B envs at once (leading dims (B, N)): the decentralised functions batched.
    `packed`: see `local_encoding` (the update's large batches gain from it)."""
    state = local_encoding(model, obs, packed=packed)
    for _ in range(model.config.hops):
        state = batched_hop(model, state, obs.comm_mask)
    return act(model, state, deterministic, action, generator)


def to_env_action(
    raw: torch.Tensor, v_pref: torch.Tensor, max_turn: float, speed_headroom: float = 1.0,
    straight_through: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Squash u: speed = min((tanh u0 + 1)/2 * speed_headroom, 1) * v_pref [m/s], heading =
    tanh u1 * max_turn [rad].

    Why the headroom (ModelConfig.speed_headroom): with 1, tanh reaches v_pref only as
    u0 -> infinity and its slope vanishes on the way, so PPO leaves the speed mean where the
    gradient fades (measured: `hrmr-navi-v6` at u0 about 1.6, 0.96 v_pref in free space);
    with headroom > 1, v_pref is reached at a finite u0 and held above it.
    straight_through: the clipped speed's gradient is the unclipped one's, for a loss that
    must be able to slow a robot driving at v_pref (`policies.gap_loss`).
    """
    a = torch.tanh(raw)
    share = (a[..., 0] + 1.0) * 0.5
    if speed_headroom != 1.0:
        unclipped = share * speed_headroom
        share = unclipped.clamp(max=1.0)
        if straight_through:
            share = unclipped + (share - unclipped).detach()
    return share * v_pref, a[..., 1] * max_turn


RAW_LIMIT = 0.99
"""|tanh u| that `from_env_action` aims at for a command on the range's edge (u about 2.65):
the exact edge is at u = infinity"""


def from_env_action(
    speed: torch.Tensor, turn: torch.Tensor, v_pref: torch.Tensor, max_turn: float,
    speed_headroom: float = 1.0,
) -> torch.Tensor:
    """The pre-squash u (..., 2) that `to_env_action` maps to (speed, turn); v_pref itself
    maps to the smallest u that reaches it (with headroom > 1 every u above gives it too)."""
    share = (speed / v_pref).clamp(0.0, 1.0) / speed_headroom
    a = torch.stack([2.0 * share - 1.0, turn / max_turn], dim=-1)
    return torch.atanh(a.clamp(-RAW_LIMIT, RAW_LIMIT))
