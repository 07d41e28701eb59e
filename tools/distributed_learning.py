"""Does distributed training over ROS 2 learn as well as `hrmr train`? (issue 15's learning proof)

    .venv/bin/python tools/distributed_learning.py [--groups 4] [--updates 40] [--out-dir DIR]

Both branches start from one `hrmr train` checkpoint (weights, Adam state, counters and the
MEPPO and scenario settings: a single update of 1,024 steps from `--init`), so that "the same
settings" is one file rather than two sets of flags:

- local: `hrmr train --resume START --total-steps ...`, `--updates` more updates of 4 envs x
  256 steps, a snapshot after every update;
- ROS: `hrmr launch --train --groups K` in processes mode (K simulators, K x N robot
  processes, one trainer node; the trainer keeps every announced version), `--updates`
  updates of 1,024 complete steps taken from the K groups together.

Then every branch's policy after the same number of environment steps is evaluated on the
validation seed (777, `--eval-episodes` episodes of square_crossing N/N), beside the start.
Why the start is `hrmr-navi-scal-v3` on 3/3: it was trained for another arena and radius,
so it starts at about 0.66 and measurably improves within 40k steps; from a converged policy
both branches would stay flat and the comparison would show nothing; from scratch the
3-robot task needs ~600k steps, hours over ROS on two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

HRMR = str(Path(sys.executable).with_name("hrmr"))
SCENARIO_SETS = {"reward.progress": "own", "reward.distance_coef": "0",
                 "reward.target_switch": "charged"}
"""the scenario settings of the recipe (as in the scalability and 5-robot fine-tunes)"""
LOCAL_ENVS, LOCAL_STEPS = 4, 256
"""one update = 4 x 256 = 1,024 env steps, as the trainer node's 1,024 complete steps"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init", type=Path,
                        default=ROOT / "policies/checkpoints/hrmr-navi-scal-v3.pt",
                        help="weights both branches start from (default: %(default)s)")
    parser.add_argument("--groups", type=int, default=4, help="simulator groups (%(default)s)")
    parser.add_argument("--robots", type=int, default=3, help="robots = obstacles (%(default)s)")
    parser.add_argument("--updates", type=int, default=40, help="updates per branch (%(default)s)")
    parser.add_argument("--episodes-per-group", type=int, default=2000,
                        help="ROS episodes per group at most; the run is stopped once the "
                        "trainer announces its last version (%(default)s)")
    parser.add_argument("--eval-episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=5, help="training seed (%(default)s)")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "runs/distributed_learning")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--skip-training", action="store_true",
                        help="only evaluate what an earlier run left in --out-dir")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, _stop)
    if args.groups < 1 or args.updates < 1 or args.robots < 1:
        parser.error("--groups, --updates and --robots must be >= 1")
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    step = LOCAL_ENVS * LOCAL_STEPS
    start = out / "start.pt"
    timing = {}
    if not args.skip_training:
        timing["start_s"] = _timed(_train_start, args, start)
        timing["local_s"] = _timed(_train_local, args, start, out / "local.pt")
        timing["ros_s"], ros_line = _timed_ros(args, start, out)
        (out / "ros_trainer_summary.txt").write_text(ros_line + "\n")
    final_version = 1 + args.updates
    ros_final = out / f"ros.v{final_version}.pt"
    if not ros_final.is_file():
        versions = sorted(int(p.stem.split(".v")[1]) for p in out.glob("ros.v*.pt"))
        print(f"the ROS run stopped at version {max(versions, default=1)}, before "
              f"{final_version}: raise --episodes-per-group", file=sys.stderr)
        return 1
    rows = []
    for updates in sorted({0, args.updates // 2, args.updates}):
        version = 1 + updates
        local = start if updates == 0 else out / f"local_u{version}.pt"
        ros = start if updates == 0 else out / f"ros.v{version}.pt"
        row = {"updates": updates, "env_steps": updates * step,
               "local": _evaluate(args, local, out), "ros": _evaluate(args, ros, out)}
        rows.append(row)
        print(f"after {updates:3d} updates ({updates * step:6d} env steps): hrmr train "
              f"{row['local']:.3f}, ROS {args.groups} groups {row['ros']:.3f}", flush=True)
    gap = abs(rows[-1]["local"] - rows[-1]["ros"])
    verdict = (f"at {rows[-1]['env_steps']} env steps: |ROS - local| = {gap:.3f}; goal <= 0.03: "
               f"{'met' if gap <= 0.03 else 'NOT met'} (start {rows[0]['local']:.3f})")
    print(verdict)
    result = {"tool": "distributed_learning", "groups": args.groups, "robots": args.robots,
              "init": str(args.init), "seed": args.seed, "eval_seed": 777,
              "eval_episodes": args.eval_episodes, "steps_per_update": step, "rows": rows,
              "verdict": verdict, "timing_s": timing,
              "ros_trainer": (out / "ros_trainer_summary.txt").read_text().strip()
              if (out / "ros_trainer_summary.txt").is_file() else None}
    if args.json:
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=1) + "\n")
        os.replace(tmp, args.json)
    return 0


def _stop(signum, _frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through _timed_ros's clean-up


def _timed(fn, *a) -> float:
    t0 = time.perf_counter()
    fn(*a)
    return round(time.perf_counter() - t0, 1)


def _train_flags(args) -> list[str]:
    sets = [x for k, v in SCENARIO_SETS.items() for x in ("--set", f"{k}={v}")]
    return ["--robots", str(args.robots), "--obstacles", str(args.robots), *sets,
            "--threads", "1", "--no-progress"]


def _train_start(args, start: Path) -> None:
    """One update from --init: the shared checkpoint (settings, optimiser, counters)."""
    _run([HRMR, "train", "--init-from", str(args.init), "--intents", "--gamma", "0.95",
          "--lr", "1e-4", "--num-envs", str(LOCAL_ENVS), "--steps-per-update",
          str(LOCAL_STEPS), "--total-steps", str(LOCAL_ENVS * LOCAL_STEPS),
          "--seed", str(args.seed), "--out", str(start), *_train_flags(args)])


def _train_local(args, start: Path, local: Path) -> None:
    shutil.copyfile(start, local)
    total = (1 + args.updates) * LOCAL_ENVS * LOCAL_STEPS
    _run([HRMR, "train", "--resume", str(local), "--total-steps", str(total),
          "--snapshot-every", "1", "--threads", "1", "--no-progress"])
    last = local.with_name(f"local_u{1 + args.updates}.pt")  # the run's end is no snapshot
    if not last.is_file():
        shutil.copyfile(local, last)


def _timed_ros(args, start: Path, out: Path) -> tuple[float, str]:
    """`hrmr launch --train` until the trainer announces version 1 + updates, then SIGTERM
    (an orderly stop). Why not a fixed episode count: the groups produce several times what
    the trainer can take on two cores (the surplus is dropped as stale), so the episodes
    the trainer needs are not known in advance."""
    step = LOCAL_ENVS * LOCAL_STEPS
    final = out / f"ros.v{1 + args.updates}.pt"
    params = out / "trainer_params.yaml"
    params.write_text("/trainer:\n  ros__parameters:\n    max_version_lag: 1\n"
                      f"    keep_versions: {args.updates + 10}\n")
    sets = [x for k, v in SCENARIO_SETS.items() for x in ("--set", f"{k}={v}")]
    cmd = [HRMR, "launch", "--train", "--policy", str(start), "--robots", str(args.robots),
           "--obstacles", str(args.robots), *sets, "--groups", str(args.groups),
           "--episodes", str(args.episodes_per_group), "--seed", str(args.seed),
           "--steps-per-update", str(step), "--train-output", str(out / "ros.pt"),
           "--ros-params", str(params), "--no-progress"]
    print("$", " ".join(cmd), flush=True)
    log = out / "ros_launch.log"
    t0 = time.perf_counter()
    with open(log, "wb") as sink:
        child = subprocess.Popen(cmd, cwd=ROOT, stdout=sink, stderr=subprocess.STDOUT)
        try:
            while child.poll() is None and not final.is_file():
                time.sleep(2.0)
        finally:  # also when this tool is stopped: the launch and its nodes go with it
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
                try:
                    child.wait(timeout=120)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait()
    wall = round(time.perf_counter() - t0, 1)
    line = next((x for x in log.read_text(errors="replace").splitlines()
                 if x.startswith("trainer:")), "")
    print(line, flush=True)
    return wall, line


def _evaluate(args, policy: Path, out: Path) -> float:
    report = out / f"eval_{policy.stem}.json"
    if not report.is_file():
        _run([HRMR, "eval", "--policy", str(policy), "--robots", str(args.robots),
              "--obstacles", str(args.robots), "--episodes", str(args.eval_episodes),
              "--seed", "777", "--json", str(report), "--no-progress"])
    return float(json.loads(report.read_text())["success_rate"])


def _run(cmd: list[str]) -> None:
    print("$", " ".join(cmd), flush=True)
    done = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}): {' '.join(cmd)}")


if __name__ == "__main__":
    raise SystemExit(main())
