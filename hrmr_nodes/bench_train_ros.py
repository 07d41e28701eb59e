"""`hrmr bench train-ros`: distributed training over ROS 2, throughput per simulator-group count.

For each group count K (and each policy lag), one `hrmr launch --train --groups K` in
processes mode (K simulators, K x N robot processes, one trainer), from the same checkpoint
and the same episodes per group; the figures are the trainer's own accounting: transitions/s
through the trainer while they flowed (first to last received), the share dropped (and why),
the mean update wall time, and the policy lag of the transitions it used.  The goal of issue
15 is printed beside them: K = 4 at >= 3x the transitions/s of K = 1, <= 5% dropped.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--groups", type=int, nargs="+", default=[1, 2, 4],
                        help="simulator-group counts K (default: %(default)s)")
    parser.add_argument("--robots", type=int, default=3, help="robots per group (%(default)s)")
    parser.add_argument("--obstacles", type=int, default=3, help="obstacles (%(default)s)")
    parser.add_argument("--episodes", type=int, default=4,
                        help="episodes per group (%(default)s)")
    parser.add_argument("--steps-per-update", type=int, default=64,
                        help="complete steps per update (%(default)s)")
    parser.add_argument("--lags", type=int, nargs="+", default=[1],
                        help="the trainer's max_version_lag values to run (default: "
                        "%(default)s; 0 1 compares on-policy with lag 1)")
    parser.add_argument("--policy", type=Path, default=None,
                        help="checkpoint to train from (default: the shipped 3-robot policy)")
    parser.add_argument("--unpaced", action="store_true",
                        help="simulators step on without waiting for the trainer's next "
                        "version (the launch's --unpaced; default: paced)")
    parser.add_argument("--timeout", type=float, default=600.0,
                        help="wall limit of one launch [s] (%(default)s)")


def run(args: argparse.Namespace) -> dict:
    from hrmr_nodes.launcher import LaunchConfig, launch
    from hrmr_nodes.machine import machine_info, machine_line

    if min(args.groups) < 1 or args.robots < 1 or args.episodes < 1:
        raise ValueError("--groups, --robots and --episodes must be >= 1")
    if min(args.lags) < 0:
        raise ValueError("--lags must be >= 0")
    policy = args.policy or Path(__file__).parents[1] / "policies/checkpoints/hrmr-navi-r3.pt"
    if not policy.is_file():
        raise ValueError(f"--policy {policy}: no such file")
    print(machine_line())
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores shared: figures are noisy)")
    runs = []
    with tempfile.TemporaryDirectory(prefix="hrmr-bench-train-ros-") as tmp:
        for lag in args.lags:
            params = Path(tmp) / f"lag{lag}.yaml"
            params.write_text(f"/trainer:\n  ros__parameters:\n    max_version_lag: {lag}\n")
            for k in args.groups:
                cfg = LaunchConfig(
                    policy=policy, robots=args.robots, obstacles=args.obstacles,
                    episodes=args.episodes, train=True, groups=k,
                    steps_per_update=args.steps_per_update,
                    train_output=Path(tmp) / f"k{k}_lag{lag}.pt", params_file=params,
                    paced=not args.unpaced,
                    quiet=True, timeout_s=args.timeout, log_dir=Path(tmp) / f"logs_k{k}_{lag}")
                result = launch(cfg)
                line = next((r for r in result.node_reports if r.startswith("trainer:")), "")
                row = {"groups": k, "max_version_lag": lag, "robots": args.robots,
                       "episodes": len(result.records), "failures": result.failures,
                       "wall_s": round(result.wall_s, 1), **parse_trainer_line(line)}
                runs.append(row)
                print(_row(row), flush=True)
    goals = goals_of(runs)
    print(format_table(runs))
    for text in goals:
        print(text)
    return {"benchmark": "train-ros", "machine": machine_info(), "runs": runs, "goals": goals,
            "paced": not args.unpaced,
            "robots": args.robots, "obstacles": args.obstacles,
            "episodes_per_group": args.episodes, "steps_per_update": args.steps_per_update}


def parse_trainer_line(line: str) -> dict:
    """The figures of a trainer's summary line (see TrainerNode.summary_line)."""
    def number(pattern: str, cast=float):
        match = re.search(pattern, line)
        return cast(match.group(1)) if match else None

    received = number(r"received (\d+)", int) or 0
    dropped = number(r"dropped (\d+)", int) or 0
    by_lag = re.search(r"used by policy lag (\{[^}]*\})", line)
    reasons = re.search(r"dropped \d+ (\{[^}]*\})", line)
    lags = _int_dict(by_lag.group(1)) if by_lag else {}
    used = sum(lags.values())
    return {
        "updates": number(r"trainer: (\d+) updates", int),
        "received": received, "dropped": dropped,
        "dropped_share": round(dropped / received, 4) if received else None,
        "dropped_by_reason": _int_dict(reasons.group(1)) if reasons else {},
        "transitions_per_s": number(r"([\d.]+) while they flowed"),
        # what the updates took in per second of flow (the learning throughput)
        "used_per_s": round(used / flowed, 1) if (flowed := number(
            r"while they flowed \(([\d.]+) s\)")) else None,
        "ms_per_update": number(r"(\d+) ms per update"),
        "used_by_lag": lags,
        "mean_lag": round(sum(k * v for k, v in lags.items()) / used, 3) if used else None,
        "adds_up": "(adds up)" in line and "MISMATCH" not in line,
    }


def _int_dict(text: str) -> dict:
    pairs = re.findall(r"'?([\w ]+?)'?: (\d+)", text.strip("{}"))
    return {(int(k) if k.strip().lstrip("-").isdigit() else k.strip()): int(v)
            for k, v in pairs}


def goals_of(runs: list[dict]) -> list[str]:
    lines = []
    for lag in sorted({r["max_version_lag"] for r in runs}):
        by_k = {r["groups"]: r for r in runs if r["max_version_lag"] == lag}
        if 1 in by_k and 4 in by_k and by_k[1]["transitions_per_s"] and by_k[4][
                "transitions_per_s"]:
            ratio = by_k[4]["transitions_per_s"] / by_k[1]["transitions_per_s"]
            share = by_k[4]["dropped_share"] or 0.0
            met = ratio >= 3.0 and share <= 0.05
            lines.append(f"lag {lag}: 4 groups / 1 group = {ratio:.2f}x transitions/s, "
                         f"{100 * share:.1f}% dropped at 4 groups; goal >= 3x with <= 5% "
                         f"dropped: {'met' if met else 'NOT met'}")
    return lines


_COLUMNS = [("groups", "K"), ("max_version_lag", "lag"), ("episodes", "episodes"),
            ("received", "received"), ("transitions_per_s", "transitions/s"),
            ("used_per_s", "used/s"),
            ("dropped_share", "dropped share"), ("dropped_by_reason", "dropped by reason"),
            ("updates", "updates"), ("ms_per_update", "ms/update"),
            ("used_by_lag", "used by lag"), ("adds_up", "adds up"), ("wall_s", "wall s")]


def _row(row: dict) -> str:
    return "| " + " | ".join(str(row.get(key)) for key, _ in _COLUMNS) + " |"


def format_table(runs: list[dict]) -> str:
    head = "| " + " | ".join(title for _, title in _COLUMNS) + " |"
    rule = "|" + "---|" * len(_COLUMNS)
    return "\n".join([head, rule, *(_row(r) for r in runs)])
