"""A trained policy as a controller for `hrmr eval`: load a checkpoint, act on observations."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from policies.checkpoint import CheckpointError, load_checkpoint, load_model_state
from policies.config import model_config_of
from policies.model import HRMRNavi, TorchObs, batched_forward, to_env_action
from sim_node.observation import LocalObservation


class PolicyController:
    """Acts for all robots of a batched env with one shared HRMR-Navi model (no gradients).

    `act(env, obs)` returns numpy (B, N) arrays: speed [m/s], heading change [rad], target
    index (int64).  Deterministic: the Gaussian's mean and the most likely target.
    """

    def __init__(self, model: HRMRNavi, deterministic: bool = True, seed: int = 0):
        self.model = model.eval()
        self.deterministic = deterministic
        self.generator = torch.Generator().manual_seed(seed)
        self.max_turn: float | None = None

    def reset(self, env) -> None:
        """Read the heading-change bound of `env`'s scenario (rad)."""
        config = getattr(env, "config", None)
        self.max_turn = float(config.max_turn) if config is not None else float(np.pi / 3)

    def act(self, env, obs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.max_turn is None:
            self.reset(env)
        running = np.asarray(getattr(env, "running", np.ones(obs.num_envs, bool)), dtype=bool)
        shape = (obs.num_envs, obs.num_robots)
        speed = np.zeros(shape, np.float32)
        turn = np.zeros(shape, np.float32)
        target = np.zeros(shape, np.int64)
        if not running.any():
            return speed, turn, target
        # Finished envs are frozen: compute only the running ones (the tail of a batch).
        live = obs if running.all() else LocalObservation(
            **{f.name: getattr(obs, f.name)[running] for f in fields(LocalObservation)})
        tobs = TorchObs.from_numpy(live)
        with torch.no_grad():
            out = batched_forward(
                self.model, tobs, deterministic=self.deterministic, generator=self.generator
            )
            v, w = to_env_action(out.raw, tobs.ego[..., 3], self.max_turn,
                                 self.model.config.speed_headroom)
        speed[running] = v.numpy()
        turn[running] = w.numpy()
        target[running] = out.target.numpy()
        return speed, turn, target


def load_model(path: str | Path) -> tuple[HRMRNavi, dict]:
    """The model of a checkpoint and the checkpoint dict; CheckpointError if unusable."""
    data = load_checkpoint(path)
    try:
        config = model_config_of(data["model_config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad model_config: {exc}") from exc
    model = HRMRNavi(config)
    load_model_state(path, model, data["model"])
    return model.eval(), data


def load_controller(path: str | Path, deterministic: bool = True) -> PolicyController:
    """What `hrmr eval --policy PATH` calls; raises CheckpointError (a ValueError) naming the
    file and the problem for a missing, corrupt or mismatched checkpoint."""
    model, _ = load_model(path)
    return PolicyController(model, deterministic=deterministic)
