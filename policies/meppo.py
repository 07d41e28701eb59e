"""MEPPO and PPO2 (Section IV-D, Eq. 13-19) as small pure functions plus the rollout store.

Shapes: rollout storage is (T, B, N, ...) = (step, env, robot, ...); `b_` is the batch
flattened to (T*B, N, ...) (all robots of one env-step stay together, because communication
couples them); `mb_` a minibatch of it.  A robot's transition at step t counts only if the
robot was active in obs_t (`valid`); `done` ends the robot's return (arrival, collision,
episode end).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from policies.config import MEPPOConfig
from policies.distributed import Workers
from policies.gap_loss import GapKinematics, gap_loss
from policies.model import HRMRNavi, TorchObs, batched_forward
from policies.symmetry import mirror_observation, mirror_raw
from sim_node.observation import nearest_obstacle_gap

SINGLE = Workers()


def augment_rewards(
    reward_ex: torch.Tensor, entropy: torch.Tensor, alpha: float, algo: str,
    valid: torch.Tensor | None = None, workers: Workers = SINGLE,
) -> torch.Tensor:
    """Eq. 17: r = r_ex + alpha * H(pi(.|s_t)) for MEPPO; PPO2 keeps r_ex.

    With `valid` given, H is centred on its mean over the rollout's valid entries.  Why: the
    zero of a continuous action's entropy is a choice of units (the squashed action's is
    mostly negative), and as a per-step reward its constant part is a living cost (or bonus)
    that a robot escapes by ending its episode: a collision then saves alpha * H / (1 - gamma),
    more than the collision penalty.  Centring keeps what max-ent RL wants (states where the
    policy can stay random pay more) and drops that incentive."""
    if algo != "meppo":
        return reward_ex
    if valid is not None:
        w = valid.to(entropy.dtype)
        mean = workers.total((entropy * w).sum()) / max(workers.total(w.sum()), 1.0)
        entropy = entropy - mean
    return reward_ex + alpha * entropy


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    last_value: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 15-16 over (T, ...) arrays: advantages and returns (= advantages + values).

    dones[t] True: transition t ends the return (no bootstrap from t+1); last_value (...) is
    V(s_T), the value of the observation after the last stored step.
    """
    t_len = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(t_len)):
        live = 1.0 - dones[t].to(rewards.dtype)
        delta = rewards[t] + gamma * next_value * live - values[t]
        last = delta + gamma * lam * live * last
        adv[t] = last
        next_value = values[t]
    return adv, adv + values


def clipped_surrogate(ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """Eq. 18-19: min(ratio * A, f(rho, A)), f = (1 + rho) A if A > 0 else (1 - rho) A."""
    f = torch.where(adv > 0, (1.0 + clip) * adv, (1.0 - clip) * adv)
    return torch.minimum(ratio * adv, f)


def ppo_loss(
    new_log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    values: torch.Tensor,
    entropy: torch.Tensor,
    valid: torch.Tensor,
    clip: float,
    value_coef: float,
    alpha: float,
) -> dict[str, torch.Tensor]:
    """Loss to minimise = -(surrogate + alpha H) + value_coef * (V - R)^2, means over `valid`
    (0/1, or each entry's weight: `sample_weights`).

    Both algorithms carry the entropy term in the loss (Eq. 18); MEPPO also has it in the
    reward (`augment_rewards`).  Returns loss and its parts (policy, value, entropy, clip
    fraction, approximate KL), all scalars.
    """
    w = valid.to(new_log_prob.dtype)
    count = w.sum().clamp(min=1.0)

    def mean(x):
        return (x * w).sum() / count

    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()
    policy = mean(clipped_surrogate(ratio, advantages, clip))
    value = mean((values - returns) ** 2)  # Eq. 14
    ent = mean(entropy)
    loss = -(policy + alpha * ent) + value_coef * value
    with torch.no_grad():
        clip_frac = mean(((ratio - 1.0).abs() > clip).to(w.dtype))
        approx_kl = mean((ratio - 1.0) - log_ratio)
    return {
        "loss": loss,
        "policy": policy,
        "value": value,
        "entropy": ent,
        "clip_frac": clip_frac,
        "approx_kl": approx_kl,
    }


COMPONENT_COLUMNS = {"speed": slice(0, 1), "heading": slice(1, 2)}
"""the columns of u (and of a teacher label) that `teacher_loss` keeps for each part"""


def teacher_loss(mean: torch.Tensor, teacher_raw: torch.Tensor, taught: torch.Tensor,
                 valid: torch.Tensor, space: str = "raw", components: str = "both",
                 ) -> torch.Tensor:
    """Sum over the taught robot-steps of |mean - teacher|^2, over the valid ones: its size
    is the taught share times the distance, so rare dangerous states do not outweigh the
    surrogate however few they are.  space "raw": pre-squash u; "command": tanh u, where a
    label on the squash's edge costs what the command differs, not what u does
    (`MEPPOConfig.teacher_space`).  components: the parts of the command pulled, "both",
    "speed" (column 0) or "heading" (column 1) (`MEPPOConfig.teacher_components`)."""
    if space == "command":
        mean, teacher_raw = torch.tanh(mean), torch.tanh(teacher_raw)
    sq = (mean - teacher_raw) ** 2
    if components != "both":
        sq = sq[..., COMPONENT_COLUMNS[components]]
    err = sq.sum(-1) * (taught & valid.bool()).to(mean.dtype)
    return err.sum() / valid.to(mean.dtype).sum().clamp(min=1.0)


def mirrored_teacher_loss(model, obs: TorchObs, idx: torch.Tensor, teacher_raw: torch.Tensor,
                          taught: torch.Tensor, valid: torch.Tensor, space: str,
                          components: str = "both") -> torch.Tensor:
    """`teacher_loss` of the env-steps `idx` in the mirrored world (`policies.symmetry`):
    the mirrored observations against the mirrored labels, on the same scale as the plain term
    (over all of idx's valid robot-steps).  Only the env-steps with a label are run forward
    again: the rest add nothing to the sum."""
    labelled = idx[taught[idx].any(-1)]
    if len(labelled) == 0:
        return torch.zeros(())
    out = batched_forward(model, mirror_observation(obs.map(lambda x: x[labelled])),
                          deterministic=True, packed=True)
    share = valid[labelled].to(out.mean.dtype).sum() / valid[idx].to(out.mean.dtype).sum().clamp(
        min=1.0)
    return share * teacher_loss(out.mean, mirror_raw(teacher_raw[labelled]), taught[labelled],
                                valid[labelled], space, components)


def objective_entropy(out, speed_weight: float) -> torch.Tensor:
    """The entropy MEPPO maximises for a PolicyOutput: its whole entropy with the speed
    component weighted by `speed_weight` (MEPPOConfig.speed_entropy_weight)."""
    if speed_weight == 1.0:
        return out.entropy
    return out.entropy - (1.0 - speed_weight) * out.speed_entropy


def update_log_alpha(log_alpha: float, entropy: float, target: float, lr: float) -> float:
    """One gradient step on J(alpha) = alpha (H - H_target) w.r.t. log alpha (SAC-style).

    Entropy above its target lowers alpha; below it raises alpha.
    """
    return log_alpha - lr * float(np.exp(log_alpha)) * (entropy - target)


def normalize(x: torch.Tensor, valid: torch.Tensor, workers: Workers = SINGLE) -> torch.Tensor:
    """Standardise `x` over its valid entries (invalid entries are left as they come out),
    over every worker's share of the minibatch."""
    w = valid.to(x.dtype)
    count = max(workers.total(w.sum()), 1.0)
    mean = workers.total((x * w).sum()) / count
    var = workers.total((((x - mean) * w) ** 2).sum()) / count
    return (x - mean) / (var**0.5 + 1e-8)


@dataclass
class Rollout:
    """One rollout: obs (T, B, N, ...) tensors plus per-robot (T, B, N) arrays.

    raw (T, B, N, 2), target, log_prob, value, entropy, reward (extrinsic), done, valid;
    last_value (B, N) = V(obs after the last step).
    """

    obs: TorchObs
    raw: torch.Tensor
    target: torch.Tensor
    log_prob: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor
    valid: torch.Tensor
    last_value: torch.Tensor
    bootstrap: torch.Tensor | None = None
    """(T, B, N) gamma * V(s_final) of robots cut off by the step limit (added to the reward)."""
    teacher_raw: torch.Tensor | None = None
    """(T, B, N, 2) the safety teacher's command, pre-squash (`MEPPOConfig.teacher_weight`)"""
    teacher_mask: torch.Tensor | None = None
    """(T, B, N) bool: the robot-steps the teacher labelled (its filter replaced the mean)"""
    teacher_valid: torch.Tensor | None = None
    """(T, B, N) the robot-steps the teacher's term averages over, where they are more than
    PPO's `valid` (`MEPPOConfig.teacher_envs`); None: `valid`"""


def sample_weights(obs: TorchObs, valid: torch.Tensor, cfg: MEPPOConfig) -> torch.Tensor:
    """Each robot-step's weight in the update's means: 0 if invalid, 1 + near_obstacle_weight
    if its nearest observed obstacle's surface gap is below near_obstacle_gap, else 1.

    Observed obstacles are sorted nearest first (`sim_node.observation`), so row 0 is the
    nearest; a padded row (mask False) is no obstacle.
    """
    w = valid.to(torch.float32)
    if cfg.near_obstacle_weight == 0.0 or obs.obstacles.shape[-2] == 0:
        return w
    gap = nearest_obstacle_gap(obs.ego, obs.obstacles)
    near = obs.obstacles_mask[..., 0] & (gap < cfg.near_obstacle_gap)
    return w * (1.0 + cfg.near_obstacle_weight * near.to(torch.float32))


def stack_obs(steps: list[TorchObs]) -> TorchObs:
    """(B, N, ...) observations of T steps -> one TorchObs with leading (T, B, N)."""
    fields = steps[0].__dict__.keys()
    return TorchObs(**{k: torch.stack([getattr(s, k) for s in steps]) for k in fields})


def update(
    model: HRMRNavi,
    optimizer: torch.optim.Optimizer,
    rollout: Rollout,
    cfg: MEPPOConfig,
    alpha: float,
    generator: torch.Generator,
    chunk: int = 0,
    workers: Workers = SINGLE,
    kinematics: GapKinematics | None = None,
) -> dict[str, float]:
    """GAE on the (augmented) rewards, then `cfg.epochs` x `cfg.minibatches` Adam steps.

    `chunk` > 0 runs each minibatch's forward/backward over at most `chunk` env-steps at a
    time and accumulates the gradient, each chunk's loss weighted by its share of the
    minibatch's valid entries: the same Adam step (up to float summation order), with
    activations small enough for the allocator to reuse (a training minibatch's are ~60 MB
    each, beyond glibc's mmap threshold, so every one was a fresh mmap and a quarter of the
    update went to page faults; measured by `hrmr bench train --update-chunk`).
    With `workers`, this process holds one worker's share of the rollout (every worker the
    same number of env-steps); the update is that of the union (`policies.distributed`).
    Returns the mean of each loss part over the minibatches plus the mean reward terms.
    """
    rewards = augment_rewards(rollout.reward, rollout.entropy, alpha, cfg.algo,
                              rollout.valid if cfg.center_entropy_bonus else None, workers)
    if rollout.bootstrap is not None:
        rewards = rewards + rollout.bootstrap
    adv, ret = compute_gae(
        rewards, rollout.value, rollout.done, rollout.last_value, cfg.gamma, cfg.gae_lambda
    )
    t_len, b = rollout.reward.shape[:2]

    def flat(x):
        return x.reshape(t_len * b, *x.shape[2:])

    b_obs = rollout.obs.map(flat)
    b_raw, b_target, b_logp = flat(rollout.raw), flat(rollout.target), flat(rollout.log_prob)
    b_adv, b_ret, b_valid = flat(adv), flat(ret), flat(rollout.valid)
    b_weight = sample_weights(b_obs, b_valid, cfg)
    teach = cfg.teacher_weight > 0.0 and rollout.teacher_mask is not None
    if teach:
        b_teacher, b_taught = flat(rollout.teacher_raw), flat(rollout.teacher_mask)
        t_valid = rollout.valid if rollout.teacher_valid is None else rollout.teacher_valid
        b_teacher_valid = flat(t_valid)
    gap = cfg.gap_weight > 0.0
    if gap and kinematics is None:
        raise ValueError("gap_weight > 0 needs the scenario's kinematics (dt, max_turn)")
    total = t_len * b
    mb_size = max(1, total // cfg.minibatches)
    step = chunk if chunk > 0 else mb_size
    sums: dict[str, float] = {}
    count = 0
    model.train()
    for _ in range(cfg.epochs):
        order = torch.randperm(total, generator=generator)
        for start in range(0, total - mb_size + 1, mb_size):
            idx = order[start : start + mb_size]
            mb_valid = b_valid[idx]
            mb_adv = b_adv[idx]
            if cfg.normalize_advantages:
                mb_adv = normalize(mb_adv, mb_valid, workers)
            mb_weight = b_weight[idx]
            mb_count = max(workers.total(mb_weight.sum()), 1.0)
            optimizer.zero_grad()
            mb_parts: dict[str, float] = {}
            for c in range(0, mb_size, step):
                cidx = idx[c : c + step]
                c_weight = mb_weight[c : c + step]
                weight = float(c_weight.sum()) / mb_count
                if weight == 0.0:
                    continue
                c_obs = b_obs.map(lambda x, i=cidx: x[i])
                out = batched_forward(model, c_obs, action=(b_raw[cidx], b_target[cidx]),
                                      packed=True)
                parts = ppo_loss(
                    out.log_prob,
                    b_logp[cidx],
                    mb_adv[c : c + step],
                    b_ret[cidx],
                    out.value,
                    objective_entropy(out, cfg.speed_entropy_weight),
                    c_weight,
                    cfg.clip,
                    cfg.value_coef,
                    alpha,
                )
                if teach:
                    parts["teacher"] = teacher_loss(out.mean, b_teacher[cidx], b_taught[cidx],
                                                    b_teacher_valid[cidx], cfg.teacher_space,
                                                    cfg.teacher_components)
                    if cfg.teacher_mirror:
                        parts["teacher"] = 0.5 * (parts["teacher"] + mirrored_teacher_loss(
                            model, b_obs, cidx, b_teacher, b_taught, b_teacher_valid,
                            cfg.teacher_space, cfg.teacher_components))
                    parts["loss"] = parts["loss"] + cfg.teacher_weight * parts["teacher"]
                if gap:
                    parts["gap"] = gap_loss(out.mean, c_obs, b_valid[cidx], kinematics,
                                            cfg.gap_horizon, cfg.gap_margin, cfg.gap_robots,
                                            cfg.gap_until == "arrival", cfg.gap_reduce,
                                            cfg.gap_decay)
                    parts["loss"] = parts["loss"] + cfg.gap_weight * parts["gap"]
                (parts["loss"] * weight).backward()
                for k, v in parts.items():
                    mb_parts[k] = mb_parts.get(k, 0.0) + weight * float(v.detach())
            workers.sum_gradients(model.parameters())
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
            optimizer.step()
            for k in _PARTS:
                sums[k] = sums.get(k, 0.0) + mb_parts.get(k, 0.0)
            count += 1
    model.eval()
    totals = workers.sum_(torch.tensor([sums.get(k, 0.0) for k in _PARTS], dtype=torch.float64))
    stats = {k: float(v) / max(count, 1) for k, v in zip(_PARTS, totals, strict=True)}
    w = rollout.valid.double()
    valid_count = max(workers.total(w.sum()), 1.0)
    stats["reward_ex"] = workers.total((rollout.reward * w).sum()) / valid_count
    stats["rollout_entropy"] = workers.total((rollout.entropy * w).sum()) / valid_count
    if teach:  # the share of the robot-steps it averages over that the safety teacher labelled
        t_w = t_valid.double()
        stats["taught"] = workers.total((rollout.teacher_mask & t_valid.bool()).double()
                                        .sum()) / max(workers.total(t_w.sum()), 1.0)
    return stats


_PARTS = ("loss", "policy", "value", "entropy", "clip_frac", "approx_kl", "teacher", "gap")
