"""The uniform mean of several policies' weights (a "model soup" of fine-tunes of one policy).

Why: fine-tunes of one checkpoint that differ in seed and in small changes to the objective
land a short way apart in weight space, each with its own small errors. Their seed-777
success rates scatter within the evaluation's noise of one another, but the mean of their
weights can be better than each of them (Wortsman et al. 2022, "Model soups"). For scal-v9's
fine-tunes it was about as good as the best of them (`policies/training/README.md`, "Runs
G46-G49"). The mean of
unrelated runs is not a policy at all: the ingredients must share their starting point.
A run started with `--init-from` records that file's sha256 (`run_config.init_from_sha256`)
and two different ones are refused; runs saved before 2026-12-24 do not record it, and for
them it is the caller's to ensure.

The result is a checkpoint without optimizer or generator state (it is no run's state and
cannot be resumed; `hrmr train --init-from` trains on from it). It keeps the first
ingredient's configurations and records every ingredient under `averaged_from`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import torch

from policies.checkpoint import CheckpointError, file_sha256, load_checkpoint
from policies.config import model_config_of


def _model_config(path: Path, data: dict) -> dict:
    """The model config as the model reads it: a field saved before it existed takes its
    legacy value."""
    try:
        return asdict(model_config_of(data["model_config"]))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad model config in checkpoint: {exc}") from exc


def _check_alike(paths: Sequence[Path], checkpoints: Sequence[dict]) -> None:
    first_path, first = paths[0], checkpoints[0]
    ref = _model_config(first_path, first)
    for path, data in zip(paths[1:], checkpoints[1:], strict=True):
        config = _model_config(path, data)
        differ = sorted(k for k in config if config[k] != ref[k])
        if differ:
            shown = ", ".join(f"{k}={config[k]!r} (not {ref[k]!r})" for k in differ)
            raise CheckpointError(f"{path}: another model config than {first_path}: {shown}")
        if data["model"].keys() != first["model"].keys():
            raise CheckpointError(f"{path}: other weight names than {first_path}")
        for name, weight in first["model"].items():
            other = data["model"][name]
            if other.shape != weight.shape or other.dtype != weight.dtype:
                raise CheckpointError(
                    f"{path}: weight {name} is {other.dtype} {tuple(other.shape)}, "
                    f"{first_path} has {weight.dtype} {tuple(weight.shape)}")
            if not weight.is_floating_point() and not torch.equal(other, weight):
                raise CheckpointError(
                    f"{path}: integer entry {name} differs from {first_path}'s; "
                    "only floating-point weights can be averaged")


def average_checkpoints(paths: Sequence[str | Path]) -> dict:
    """The mean of `paths`' weights as a checkpoint dict (see the module docstring).

    Refuses, naming the file: fewer than two inputs, one file given twice (it would weigh
    double), another model config, other weight names, shapes or dtypes, weights that are
    not finite, and runs that record different starting policies."""
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise CheckpointError("averaging needs at least two checkpoints")
    digests = [file_sha256(p) if p.is_file() else "" for p in paths]
    checkpoints = [load_checkpoint(p) for p in paths]
    seen: dict[str, Path] = {}
    for path, digest in zip(paths, digests, strict=True):
        if digest in seen:
            raise CheckpointError(f"{path}: the same file as {seen[digest]} (it would weigh "
                                  "double in the mean)")
        seen[digest] = path
    _check_alike(paths, checkpoints)
    recorded = [(p, c["run_config"].get("init_from_sha256", ""))
                for p, c in zip(paths, checkpoints, strict=True)]
    recorded = [(p, start) for p, start in recorded if start]
    for path, start in recorded[1:]:
        if start != recorded[0][1]:
            raise CheckpointError(
                f"{path}: started from another policy than {recorded[0][0]} (sha256 "
                f"{start[:12]}, not {recorded[0][1][:12]}); only fine-tunes of one policy "
                "can be averaged")
    for path, data in zip(paths, checkpoints, strict=True):
        for name, weight in data["model"].items():
            if weight.is_floating_point() and not torch.isfinite(weight).all():
                raise CheckpointError(f"{path}: weight {name} is not finite")
    first = checkpoints[0]
    mean = {}
    for name, weight in first["model"].items():
        if weight.is_floating_point():  # summed in float64 so the order of inputs is moot
            total = sum(c["model"][name].double() for c in checkpoints)
            mean[name] = (total / len(checkpoints)).to(weight.dtype)
        else:
            mean[name] = weight.clone()
    sources = [{
        "path": str(path), "sha256": digest, "seed": data["run_config"].get("seed"),
        "updates": int(data["counters"].get("update", 0)),
        "steps": int(data["counters"].get("global_step", 0)),
        "wall_s": float(data["counters"].get("wall_s", 0.0)),
        "init_from_sha256": data["run_config"].get("init_from_sha256", ""),
    } for path, digest, data in zip(paths, digests, checkpoints, strict=True)]
    log_alphas = [float(c["counters"].get("log_alpha", 0.0)) for c in checkpoints]
    return {
        "model": mean,
        "model_config": first["model_config"],
        "meppo_config": first["meppo_config"],
        "run_config": first["run_config"],
        "scenario": first["scenario"],
        # the compute behind the mean: every ingredient's steps and wall time
        "counters": {
            "update": max(s["updates"] for s in sources),
            "global_step": sum(s["steps"] for s in sources),
            "log_alpha": math.log(sum(math.exp(a) for a in log_alphas) / len(log_alphas)),
            "wall_s": sum(s["wall_s"] for s in sources),
        },
        "averaged_from": sources,
    }
