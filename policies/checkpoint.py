"""Checkpoints: a dict of tensors and plain values, written atomically, read with weights_only.

Layout (all keys required):
  format "hrmr-navi-checkpoint", version 1;
  model: state_dict; model_config / meppo_config / run_config / scenario: plain dicts;
  optimizer: Adam state_dict; counters: {update, global_step, log_alpha, wall_s};
  rng: {generator: ByteTensor (actions, minibatch order)}.
"""

from __future__ import annotations

import hashlib
import os
import pickle
from pathlib import Path

import torch

FORMAT = "hrmr-navi-checkpoint"
VERSION = 1
REQUIRED = ("model", "model_config", "meppo_config", "run_config", "scenario", "counters")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


def file_sha256(path: str | Path) -> str:
    """The sha256 of a checkpoint file's bytes: what cards, launches, experiment caches and
    `run_config.init_from_sha256` name a policy by."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_checkpoint(path: str | Path, data: dict) -> None:
    """torch.save to `path.tmp` then os.replace: a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, "version": VERSION, **data}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Load with `weights_only=True` and check the layout; CheckpointError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's own message advises loading with weights_only=False: never for a file the
        # user did not make, so it is not passed on
        raise CheckpointError(
            f"{path}: not a readable checkpoint (not a torch file, or one holding objects "
            "other than tensors and plain values, which are not unpickled here)") from exc
    except Exception as exc:  # truncated, or not a torch file
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({exc.__class__.__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''})"
        ) from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an HRMR-Navi checkpoint (format key missing)")
    if data.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {data.get('version')!r}, this code reads {VERSION}"
        )
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    return data


def load_model_state(path: str | Path, model: torch.nn.Module, state: dict) -> None:
    """load_state_dict strictly, turning missing/unexpected/shape errors into CheckpointError."""
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()
        detail = "; ".join(line.strip() for line in first[:3])
        raise CheckpointError(f"{path}: weights do not match the model config: {detail}") from exc


def widen_input_columns(state: dict, model: torch.nn.Module) -> dict:
    """`state` with first-layer weights that read fewer input columns than `model`'s (a
    checkpoint trained before the intent columns existed) padded with zero columns.

    Why: the widened model then computes exactly what the old one did, so a fine-tune with
    intents starts from the old policy and learns to use the new columns from there.
    """
    own = model.state_dict()
    out = dict(state)
    for key, value in state.items():
        target = own.get(key)
        if (target is None or value.ndim != 2 or target.ndim != 2
                or value.shape[0] != target.shape[0] or value.shape[1] >= target.shape[1]):
            continue
        wide = torch.zeros_like(target)
        wide[:, : value.shape[1]] = value
        out[key] = wide
    return out


def source_clearance_gain(checkpoint: dict) -> float | None:
    """The clearance gain `checkpoint`'s heads were trained at, or None if they read no
    clearance columns (then the widened columns are zero and no gain applies)."""
    from policies.config import model_config_of

    config = model_config_of(checkpoint["model_config"])
    return config.clearance_gain if config.clearance else None


def regain_clearance_columns(state: dict, source_gain: float | None, gain: float) -> dict:
    """`state` with the heads' clearance weights scaled by source_gain / gain.

    Why: the heads read gain x the columns, so the rescaled weights compute exactly what the
    source policy did, and a fine-tune at a new gain starts from that policy.
    """
    if source_gain is None or source_gain == gain:
        return state
    from policies.model import CLEARANCE_DIM

    out = dict(state)
    for head in ("actor", "critic"):
        key = f"{head}.0.weight"
        weight = out[key].clone()
        weight[:, -CLEARANCE_DIM:] *= source_gain / gain
        out[key] = weight
    return out
