"""Average the weights of one run's snapshots (uniform, as in stochastic weight averaging).

    .venv/bin/python tools/average_weights.py OUT.pt SNAPSHOT.pt [SNAPSHOT.pt ...]

Why: on seed 777 one run's snapshots a few updates apart differ by up to 0.08 in success at
20 robots (policies/training/README.md, G10 and G12), as if training walked round a flat
optimum. The mean of the weights sits nearer its middle, if the snapshots lie in one basin.
The snapshots must share a model config (same run); the output is the last snapshot's
checkpoint with the averaged weights (its config, counters and optimizer state: resuming it
is resuming that snapshot's run from the average), written atomically.
"""

from __future__ import annotations

import argparse
import sys

from policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def average(paths: list[str]) -> dict:
    checkpoints = [load_checkpoint(p) for p in paths]
    last = checkpoints[-1]
    for path, c in zip(paths, checkpoints, strict=True):
        if c["model_config"] != last["model_config"]:
            raise CheckpointError(f"{path}: another model config than {paths[-1]}")
        if c["model"].keys() != last["model"].keys() or any(
                c["model"][k].shape != v.shape for k, v in last["model"].items()):
            raise CheckpointError(f"{path}: other weight names or shapes than {paths[-1]}")
    last["model"] = {
        k: (sum(c["model"][k].double() for c in checkpoints) / len(checkpoints)).to(v.dtype)
        for k, v in last["model"].items()}
    return last


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="where the averaged checkpoint goes")
    parser.add_argument("snapshots", nargs="+", help="checkpoints of one run")
    args = parser.parse_args()
    try:
        data = average(args.snapshots)
    except CheckpointError as exc:
        sys.exit(f"average_weights: {exc}")
    data.pop("format", None)
    data.pop("version", None)
    save_checkpoint(args.out, data)
    print(f"wrote {args.out}: the mean of {len(args.snapshots)} snapshots' weights")


if __name__ == "__main__":
    main()
