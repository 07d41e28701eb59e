"""Ship a trained policy: a slim copy of a `hrmr train` checkpoint plus its card.

    .venv/bin/python tools/ship_policy.py runs/r3o3/policy.pt hrmr-navi-r3 \
        --command "hrmr train ..." --eval runs/r3o3/eval.json [--eval more.json ...] \
        [--log runs/r3o3/policy.csv] [--table docs/results/table2.json:hrmr]

--card-only rewrites only the card (e.g. to add the tables' results after `hrmr experiments`),
leaving the shipped weights, and so their sha256, as they are.

The slim copy keeps the weights and every configuration and counter (so it still loads with
`hrmr eval`, `hrmr launch` and `--resume`-free inspection) but not the optimizer state.  The
card (`NAME.json`) records the training command(s), seed, steps, wall time and the
evaluations given, each with the command that produced it.  Both are written atomically.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from policies.checkpoint import file_sha256, load_checkpoint, save_checkpoint  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("name", help="file stem under policies/checkpoints/")
    parser.add_argument("--command", action="append", required=True,
                        help="the exact training command(s), in order (repeat for resumes)")
    parser.add_argument("--eval", type=Path, action="append", default=[],
                        help="`hrmr eval --json` outputs of this checkpoint")
    parser.add_argument("--eval-command", action="append", default=[],
                        help="the command of each --eval, in the same order")
    parser.add_argument("--log", type=Path, default=None,
                        help="the run's training CSV, shipped as NAME.csv (Fig. 4)")
    parser.add_argument("--table", action="append", default=[], metavar="JSON:METHOD",
                        help="add this method's cells of a `hrmr experiments` raw table")
    parser.add_argument("--note", action="append", default=[], help="a line for the card")
    parser.add_argument("--machine", default=None,
                        help="what the run trained on (default: this machine, where the run "
                             "is assumed to have trained, with the run's threads)")
    parser.add_argument("--card-only", action="store_true",
                        help="keep the shipped .pt, rewrite the card only")
    args = parser.parse_args()
    data = load_checkpoint(args.checkpoint)
    out_dir = ROOT / "policies" / "checkpoints"
    out = out_dir / f"{args.name}.pt"
    if not args.card_only:
        slim = {k: v for k, v in data.items()
                if k not in ("optimizer", "rng", "format", "version")}
        save_checkpoint(out, slim)
    if args.log is not None:
        csv_out = out_dir / f"{args.name}.csv"
        tmp = csv_out.with_name(csv_out.name + ".tmp")
        tmp.write_bytes(args.log.read_bytes())
        tmp.replace(csv_out)
    evaluations = []
    for i, path in enumerate(args.eval):
        result = json.loads(path.read_text())
        result.pop("records", None)
        command = args.eval_command[i] if i < len(args.eval_command) else None
        evaluations.append({"command": command, "result": result})
    for spec in args.table:
        path, _, method = spec.rpartition(":")
        table = json.loads(Path(path).read_text())
        if method not in table["results"]:
            parser.error(f"--table {spec}: no method {method!r} in {path}")
        for column, metrics in zip(table["columns"], table["results"][method], strict=True):
            evaluations.append({"command": f"{table['command']} ({column['header']})",
                                "scenario": column["scenario"], "result": metrics})
    card = {
        "policy": out.name,
        "sha256": file_sha256(out),
        "trained_with": args.command,
        **_training_figures(data),
        "machine": args.machine or _this_machine(data["run_config"]),
        "model_config": data["model_config"],
        "meppo_config": data["meppo_config"],
        "run_config": data["run_config"],
        "scenario": data["scenario"],
        "evaluations": evaluations,
        "note": ["evaluation seeds differ from the training seed; nothing was tuned on them",
                 *args.note],
    }
    card_path = out_dir / f"{args.name}.json"
    tmp = card_path.with_name(card_path.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=2) + "\n")
    tmp.replace(card_path)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and {card_path}")
    return 0


def _training_figures(data: dict) -> dict:
    """Seed, steps, updates and wall time; for a mean of weights (`hrmr average`), each
    ingredient's seed and updates, and the steps and wall time of all of them together."""
    counters = data["counters"]
    figures = {
        "seed": data["run_config"].get("seed"),
        "steps": counters.get("global_step"),
        "updates": counters.get("update"),
        "wall_time_s": round(float(counters.get("wall_s", 0.0)), 1),
    }
    sources = data.get("averaged_from")
    if sources:
        figures["seed"] = [s["seed"] for s in sources]
        figures["updates"] = [s["updates"] for s in sources]
        figures["averaged_from"] = sources
    return figures


def _this_machine(run_config: dict) -> str:
    """This machine in the card's words: CPU, cores, memory, torch and the run's threads."""
    import torch

    from hrmr_nodes.machine import machine_info

    info = machine_info()
    return (f"{info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB, CPU only "
            f"(torch {torch.__version__.split('+')[0]}, {run_config.get('threads', 1)} "
            "thread(s) per process)")


if __name__ == "__main__":
    raise SystemExit(main())
