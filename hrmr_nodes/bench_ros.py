"""`hrmr bench ros`: lockstep steps/s, step latency, CPU and memory of the ROS 2 runtime itself.

Each configuration (robots N, hops K, process mode) runs `hrmr_nodes.launcher.launch` in a
fresh worker process (`python -m hrmr_nodes.bench_ros --worker ...`), so the figures are those
of the product and one run's memory does not leak into the next.  While it runs, this process
samples the worker's whole process tree from /proc: the sum of resident memory (peak RSS; also
the proportional set size, which counts shared libraries once) and the CPU time, read at the
start and end of the simulator's stepping window.

- steps/s: lockstep steps over the simulator's stepping window (first observation of the run
  to the last step; episode resets included);
- latency p50/p99: per step, the simulator's observations published -> every robot's command
  in (`SimulatorStats.step_wall_s`);
- CPU: seconds of CPU used by every process during the stepping window (and per step), plus
  the whole run's total (start-up included) from `getrusage`;
- memory: peak of the summed RSS (and PSS) of every process of the run.

Episodes must last, or resets dominate: the scenario is `scalability` with small bodies
(0.01 m) in a 5 m arena (robots keep 2-5 radio neighbours), N/2 moving obstacles, and enough
episodes to fill `--steps` (counted first with the batched core, which runs exactly the same
seeded episodes as the ROS runtime).  Without `--policy`, a randomly initialised checkpoint of
the real model with `--hops K` is written to a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from hrmr_nodes.machine import machine_info, machine_line

GOALS = {"single": 10.0, "processes": 4.0}  # steps/s for 20 robots, 2 hops (issue 5)
BENCH_SCENARIO = {
    "robot_radius": 0.01,
    "obstacle_radius": {"mean": 0.01, "std": 0.0, "low": 0.01, "high": 0.01},
    "arena_size": 5.0,
    "max_steps": 400,
    "min_separation": 0.2,
}
_RESULT_TAG = "BENCH_ROS_RESULT "
_SIM_LINE = re.compile(
    r"simulator: (?P<steps>\d+) steps in (?P<run>[\d.]+) s .*?p50 (?P<p50>[\d.]+) ms, "
    r"p99 (?P<p99>[\d.]+) ms.*?(?P<held>\d+) robot-steps held.*?"
    r"\[monotonic (?P<t0>[\d.]+)\.\.(?P<t1>[\d.]+)\]"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robots", type=int, nargs="+", default=[5, 10, 20],
                        help="robot counts N (default: 5 10 20)")
    parser.add_argument("--hops", type=int, default=2, help="communication hops K (2)")
    modes = parser.add_mutually_exclusive_group()
    modes.add_argument("--single-process", action="store_true",
                       help="only all nodes in one process (default: both modes)")
    modes.add_argument("--processes", action="store_true",
                       help="only one process per node (default: both modes)")
    parser.add_argument("--steps", type=int, default=200,
                        help="lockstep steps to time per configuration (200)")
    parser.add_argument("--policy", type=Path, default=None,
                        help="policy checkpoint (default: a random one with --hops K)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (0)")
    parser.add_argument("--step-deadline", type=float, default=2.0,
                        help="simulator's lockstep deadline [s] (2.0)")
    parser.add_argument("--hop-deadline", type=float, default=0.2,
                        help="robots' per-hop deadline [s] (0.2)")
    parser.add_argument("--timeout", type=float, default=600.0,
                        help="wall limit of one configuration [s] (600)")
    parser.add_argument("--auth", choices=["on", "off", "both"], default="on",
                        help="signed messages (on, the product's default), --insecure (off), "
                             "or both side by side, to measure what authentication costs (on)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs of each configuration, interleaved (signed and insecure "
                             "alternate); the cost is then the median's (1)")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)


# ---- the parent: one worker per configuration ----------------------------------------------
def run(args: argparse.Namespace) -> dict:
    if args.worker is not None:
        return _worker(json.loads(args.worker))
    if args.hops < 0:
        raise ValueError("--hops must be >= 0")
    if args.steps < 1:
        raise ValueError("--steps must be >= 1")
    if args.repeat < 1:
        raise ValueError("--repeat must be >= 1")
    if any(n < 1 for n in args.robots):
        raise ValueError("--robots must be >= 1")
    modes = (["single"] if args.single_process else ["processes"] if args.processes
             else ["single", "processes"])
    info = machine_info()
    print(machine_line())
    load_before = os.getloadavg()
    print(f"load average before: {_fmt_load(load_before)} "
          "(2 cores shared with other work: figures are noisy)")
    runs = []
    with tempfile.TemporaryDirectory(prefix="hrmr-bench-ros-") as tmp:
        policy = args.policy
        if policy is None:
            policy = Path(tmp) / f"random-k{args.hops}.pt"
            write_random_policy(policy, args.hops)
        hops = _policy_hops(policy)
        scenario_file = Path(tmp) / "scenario.yaml"
        for n in args.robots:
            episodes = episodes_for(n, args.steps, args.seed, policy, scenario_file)
            for mode, secure in schedule(modes, args.auth, args.repeat):
                job = {"robots": n, "mode": mode, "policy": str(policy), "seed": args.seed,
                       "episodes": episodes, "scenario_file": str(scenario_file),
                       "step_deadline": args.step_deadline, "hop_deadline": args.hop_deadline,
                       "timeout": args.timeout, "secure": secure}
                figures = measure(job)
                figures.update(robots=n, hops=hops, mode=mode, episodes=episodes,
                               auth="signed" if secure else "insecure")
                runs.append(figures)
                print(_row(figures), flush=True)
    load_after = os.getloadavg()
    print(f"load average after: {_fmt_load(load_after)}")
    result = {"benchmark": "ros", "machine": info, "hops": hops, "steps_requested": args.steps,
              "load_average_before": load_before, "load_average_after": load_after,
              "scenario": {"scenario": "scalability", **BENCH_SCENARIO}, "runs": runs,
              "goals": goals_of(runs) + auth_cost_of(runs)}
    print(format_table(runs))
    for line in result["goals"]:
        print(line)
    return result


def goals_of(runs: list[dict]) -> list[str]:
    lines = []
    for run_ in runs:
        if run_["robots"] == 20 and run_["hops"] == 2 and run_.get("steps_per_s") is not None:
            goal = GOALS[run_["mode"]]
            met = "met" if run_["steps_per_s"] >= goal else "NOT met"
            lines.append(f"goal {run_['mode']}: 20 robots, 2 hops >= {goal:g} steps/s: "
                         f"{run_['steps_per_s']:.2f} steps/s, {met}")
    return lines


def schedule(modes: list[str], auth: str, repeat: int) -> list[tuple[str, bool]]:
    """(mode, secure) in run order: with both, signed and insecure alternate which goes
    first, so a drift of the machine's load hits both alike."""
    order = {"on": [True], "off": [False], "both": [False, True]}[auth]
    return [(mode, secure) for mode in modes for r in range(repeat)
            for secure in (order if r % 2 == 0 else order[::-1])]


def auth_cost_of(runs: list[dict]) -> list[str]:
    """Signed vs insecure for each (N, mode) measured both ways, medians over the repeats:
    steps/s and CPU per step (issue 13's goal: at most 10% fewer steps/s at 20 robots,
    2 hops)."""
    import statistics

    lines = []
    for n, mode in dict.fromkeys((r["robots"], r["mode"]) for r in runs):
        def median(auth: str, key: str, n=n, mode=mode) -> float | None:
            values = [r[key] for r in runs if (r["robots"], r["mode"], r["auth"]) == (
                n, mode, auth) and r.get(key)]
            return statistics.median(values) if values else None

        base, signed = median("insecure", "steps_per_s"), median("signed", "steps_per_s")
        if base is None or signed is None:
            continue
        cpu_base, cpu_signed = median("insecure", "cpu_ms_per_step"), median(
            "signed", "cpu_ms_per_step")
        cost = 1.0 - signed / base
        count = sum(1 for r in runs if (r["robots"], r["mode"]) == (n, mode)) // 2
        line = (f"authentication cost, {n} robots {mode} (median of {count}): "
                f"{base:.2f} -> {signed:.2f} steps/s ({100 * cost:+.1f}% fewer)")
        if cpu_base and cpu_signed:
            line += (f"; CPU {cpu_base:.1f} -> {cpu_signed:.1f} ms/step "
                     f"({100 * (cpu_signed / cpu_base - 1):+.1f}%)")
        if n == 20 and runs[0]["hops"] == 2:
            line += f"; goal <= 10% fewer steps/s: {'met' if cost <= 0.10 else 'NOT met'}"
        lines.append(line)
    return lines


def write_random_policy(path: Path, hops: int) -> None:
    """A randomly initialised checkpoint of the real model with K = hops."""
    import torch

    from policies.checkpoint import save_checkpoint
    from policies.config import ModelConfig, to_dict
    from policies.model import HRMRNavi

    torch.manual_seed(0)
    cfg = ModelConfig(hops=hops)
    save_checkpoint(path, {"model": HRMRNavi(cfg).state_dict(), "model_config": to_dict(cfg),
                           "meppo_config": {}, "run_config": {}, "scenario": {},
                           "counters": {}})


def _policy_hops(path: Path) -> int:
    from policies.controller import load_model

    model, _ = load_model(path)
    return int(model.config.hops)


def bench_scenario(n: int, steps: int):
    """The benchmark's scenario for n robots; an episode lasts at most `steps` steps."""
    from sim_node.config import ScenarioConfig

    data = dict(BENCH_SCENARIO, num_robots=n, num_obstacles=n // 2,
                max_steps=min(BENCH_SCENARIO["max_steps"], steps))
    return ScenarioConfig.from_dict(data, base=ScenarioConfig.builtin("scalability")), data


def episodes_for(n: int, steps: int, seed: int, policy: Path, scenario_file: Path) -> int:
    """How many of the seeded episodes fill `steps` lockstep steps (counted with the batched
    core, deterministic actions: the episodes the ROS runtime will run); writes the scenario
    file the simulator gets."""
    import torch
    import yaml

    from policies.controller import load_controller
    from sim_node.evaluate import evaluate

    config, data = bench_scenario(n, steps)
    scenario_file.write_text(yaml.safe_dump(data))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        controller = load_controller(policy)
        total, episodes, batch = 0, 0, 4
        while total < steps and episodes < 1000:
            records = evaluate(controller, config, episodes=episodes + batch, seed=seed,
                               batch_size=episodes + batch).records
            for record in records[episodes:]:
                episodes += 1
                total += record["steps"]
                if total >= steps:
                    break
            batch *= 2
    finally:
        torch.set_num_threads(threads)
    return episodes


class TreeSampler(threading.Thread):
    """Samples a process and its descendants: summed RSS (and, every `pss_every` samples, PSS)
    and CPU seconds over time, from /proc."""

    def __init__(self, pid: int, period: float = 0.2, pss_every: int = 5):
        super().__init__(daemon=True)
        self.pid, self.period, self.pss_every = pid, period, pss_every
        self.peak_rss = 0
        self.peak_pss = 0
        self.peak_processes = 0
        # (monotonic, CPU s by node role); the tree's total is their sum
        self.role_timeline: list[tuple[float, dict[str, float]]] = []
        self._roles: dict[int, str] = {}
        self._halt = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE")
        self._tick = os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5)

    def run(self) -> None:
        count = 0
        while not self._halt.is_set():
            self.sample(with_pss=count % self.pss_every == 0)
            count += 1
            self._halt.wait(self.period)

    def _tree(self) -> list[int]:
        parents: dict[int, list[int]] = {}
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/stat") as f:
                    stat = f.read()
            except OSError:
                continue
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
            parents.setdefault(ppid, []).append(int(entry))
        tree, todo = [], [self.pid]
        while todo:
            pid = todo.pop()
            tree.append(pid)
            todo.extend(parents.get(pid, []))
        return tree

    def _role(self, pid: int) -> str:
        """'simulator', 'robots', 'recorder', ... for a node process (`node_main ROLE`), else
        'launcher' (the launch itself and anything else in the tree)."""
        if pid not in self._roles:
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    argv = f.read().split(b"\0")
            except OSError:
                argv = []
            if b"hrmr_nodes.node_main" not in argv:
                # not cached: a child read between fork and exec shows its parent's command
                return "launcher"
            at = argv.index(b"hrmr_nodes.node_main") + 1
            role = argv[at].decode() if at < len(argv) else "launcher"
            self._roles[pid] = "robots" if role == "robot" else role
        return self._roles[pid]

    def sample(self, with_pss: bool = False) -> None:
        now = time.monotonic()
        rss = pss = 0
        by_role: dict[str, float] = {}
        pids = self._tree()
        for pid in pids:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{pid}/statm") as f:
                    rss += int(f.read().split()[1]) * self._page
                used = (int(fields[11]) + int(fields[12])) / self._tick  # utime + stime
                role = self._role(pid)
                by_role[role] = by_role.get(role, 0.0) + used
                if with_pss:
                    with open(f"/proc/{pid}/smaps_rollup") as f:
                        for line in f:
                            if line.startswith("Pss:"):
                                pss += int(line.split()[1]) * 1024
                                break
            except (OSError, IndexError, ValueError):
                continue  # the process ended between the listing and the read
        self.peak_rss = max(self.peak_rss, rss)
        self.peak_pss = max(self.peak_pss, pss)
        self.peak_processes = max(self.peak_processes, len(pids))
        self.role_timeline.append((now, by_role))

    def role_cpu_between(self, t0: float, t1: float) -> dict[str, float]:
        """CPU seconds each role used between t0 and t1, read like `cpu_at` (linear between
        samples), so that the roles add up to the total (a window shorter than the sampling
        period would otherwise charge whole periods to some roles and nothing to others)."""
        start, end = self._roles_at(t0), self._roles_at(t1)
        if start is None or end is None:
            return {}
        return {role: end[role] - start.get(role, 0.0) for role in sorted(end)}

    def _roles_at(self, t: float) -> dict[str, float] | None:
        line = self.role_timeline
        if not line or t < line[0][0] or t > line[-1][0]:
            return None
        for (t0, r0), (t1, r1) in zip(line, line[1:], strict=False):
            if t0 <= t <= t1:
                share = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
                return {role: r0.get(role, 0.0) + (r1.get(role, 0.0) - r0.get(role, 0.0)) * share
                        for role in set(r0) | set(r1)}
        return dict(line[-1][1])

    def cpu_at(self, t: float) -> float | None:
        """CPU seconds of the tree at monotonic time t (linear between samples)."""
        roles = self._roles_at(t)
        return None if roles is None else sum(roles.values())


def measure(job: dict) -> dict:
    """Run one configuration in a worker process; its figures plus CPU and memory."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    worker = subprocess.Popen(
        [sys.executable, "-m", "hrmr_nodes.bench_ros", "--worker", json.dumps(job)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    sampler = TreeSampler(worker.pid)
    sampler.start()
    try:
        out, _ = worker.communicate(timeout=job["timeout"] + 60)
    except subprocess.TimeoutExpired:
        worker.kill()
        out, _ = worker.communicate()
    finally:
        sampler.stop()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    lines = (out or "").splitlines()
    tagged = [line for line in lines if line.startswith(_RESULT_TAG)]
    if not tagged:
        tail = "\n".join(lines[-15:])
        raise RuntimeError(f"bench worker for {job['robots']} robots ({job['mode']}) "
                           f"exited with {worker.returncode} without figures:\n{tail}")
    figures = json.loads(tagged[-1][len(_RESULT_TAG):])
    figures["cpu_s_total"] = round((after.ru_utime - before.ru_utime)
                                   + (after.ru_stime - before.ru_stime), 2)
    figures["peak_rss_mib"] = round(sampler.peak_rss / 2**20, 1)
    figures["peak_pss_mib"] = round(sampler.peak_pss / 2**20, 1)
    figures["processes"] = sampler.peak_processes
    window = figures.pop("window", None)
    cpu0 = cpu1 = None
    if window:
        cpu0, cpu1 = sampler.cpu_at(window[0]), sampler.cpu_at(window[1])
    if cpu0 is not None and cpu1 is not None and figures.get("steps"):
        run_s = window[1] - window[0]
        figures["cpu_s_stepping"] = round(cpu1 - cpu0, 2)
        figures["cpu_ms_per_step"] = round(1e3 * (cpu1 - cpu0) / figures["steps"], 1)
        figures["cpu_cores_used"] = round((cpu1 - cpu0) / run_s, 2) if run_s > 0 else None
        figures["cpu_ms_per_step_by_role"] = {
            role: round(1e3 * used / figures["steps"], 1)
            for role, used in sampler.role_cpu_between(*window).items()}
    else:
        figures["cpu_s_stepping"] = figures["cpu_ms_per_step"] = None
        figures["cpu_cores_used"] = None
    return figures


# ---- the worker: one launch ----------------------------------------------------------------
def _worker(job: dict) -> dict:
    from hrmr_nodes.launcher import LaunchConfig, launch

    cfg = LaunchConfig(
        policy=Path(job["policy"]), robots=job["robots"], obstacles=job["robots"] // 2,
        scenario="scalability", scenario_file=Path(job["scenario_file"]),
        episodes=job["episodes"], seed=job["seed"], single_process=job["mode"] == "single",
        step_deadline=job["step_deadline"], hop_deadline=job["hop_deadline"],
        timeout_s=job["timeout"], quiet=True, insecure=not job.get("secure", True),
    )
    result = launch(cfg)
    figures = parse_simulator_report(result.node_reports)
    figures.update(
        wall_s=round(result.wall_s, 2), failures=result.failures,
        outcomes=[r["outcome"] for r in result.records],
        robot_messages_missing=_robot_count(result.node_reports, "missing at deadline"),
        robot_messages_resent=_robot_count(result.node_reports, "resent"),
        auth_ms_per_step=_auth_ms_per_step(result.node_reports, figures.get("steps") or 0),
    )
    print(_RESULT_TAG + json.dumps(figures), flush=True)
    return figures


def parse_simulator_report(reports: list[str]) -> dict:
    for line in reports:
        match = _SIM_LINE.search(line)
        if match:
            steps, run_s = int(match["steps"]), float(match["run"])
            return {
                "steps": steps,
                "run_s": run_s,
                "steps_per_s": round(steps / run_s, 2) if run_s > 0 else None,
                "latency_p50_ms": float(match["p50"]),
                "latency_p99_ms": float(match["p99"]),
                "robot_steps_held": int(match["held"]),
                "window": [float(match["t0"]), float(match["t1"])],
            }
    return {"steps": 0, "steps_per_s": None, "latency_p50_ms": None, "latency_p99_ms": None,
            "simulator_report": reports}


def _auth_ms_per_step(reports: list[str], steps: int) -> float | None:
    """Time every node spent tagging and checking messages, per lockstep step (the nodes'
    own perf_counter sums, from their report lines)."""
    total = [float(m[1]) for line in reports if (m := re.search(r"auth ([\d.]+) ms", line))]
    return round(sum(total) / steps, 2) if total and steps else None


def _robot_count(reports: list[str], what: str) -> int:
    """The sum over the robots' report lines of the count before `what`."""
    total = 0
    for line in reports:
        match = re.search(rf"(\d+) {what}", line)
        if line.startswith("robot_") and match:
            total += int(match[1])
    return total


# ---- printing --------------------------------------------------------------------------------
def _fmt_load(load) -> str:
    return ", ".join(f"{x:.2f}" for x in load)


def _num(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _row(r: dict) -> str:
    return (f"{r['robots']:>3} robots  K={r['hops']}  {r['mode']:<9}  {r['auth']:<8}  "
            f"{_num(r.get('steps_per_s'), '7.2f')} steps/s  "
            f"p50 {_num(r.get('latency_p50_ms'), '6.1f')} ms  "
            f"p99 {_num(r.get('latency_p99_ms'), '6.1f')} ms  "
            f"CPU {_num(r.get('cpu_ms_per_step'), '6.1f')} ms/step "
            f"({_num(r.get('cpu_cores_used'), '.2f')} cores; {r['cpu_s_total']:.1f} s total)  "
            f"peak RSS {r['peak_rss_mib']:.0f} MiB (PSS {r['peak_pss_mib']:.0f})  "
            f"{r['processes']} proc  {r.get('steps', 0)} steps / {r['episodes']} ep  "
            f"held {r.get('robot_steps_held', '-')}  "
            f"auth {_num(r.get('auth_ms_per_step'), '.1f')} ms/step"
            + ("  CPU ms/step by node: " + ", ".join(
                f"{role} {ms:.1f}" for role, ms in r["cpu_ms_per_step_by_role"].items())
               if r.get("cpu_ms_per_step_by_role") else "")
            + (f"  FAILURES {r['failures']}" if r.get("failures") else ""))


def format_table(runs: list[dict]) -> str:
    head = ("| N | K | mode | auth | steps/s | p50 ms | p99 ms | CPU ms/step | CPU cores | "
            "CPU s total | peak RSS MiB | peak PSS MiB | procs | steps | held |")
    lines = [head, "|" + "---|" * 15]
    for r in runs:
        lines.append(
            f"| {r['robots']} | {r['hops']} | {r['mode']} | {r['auth']} "
            f"| {_num(r.get('steps_per_s'), '.2f')}"
            f" | {_num(r.get('latency_p50_ms'), '.1f')} | {_num(r.get('latency_p99_ms'), '.1f')}"
            f" | {_num(r.get('cpu_ms_per_step'), '.1f')} | {_num(r.get('cpu_cores_used'), '.2f')}"
            f" | {r['cpu_s_total']:.1f} | {r['peak_rss_mib']:.0f} | {r['peak_pss_mib']:.0f}"
            f" | {r['processes']} | {r.get('steps', 0)} | {r.get('robot_steps_held', '-')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hrmr_nodes.bench_ros")
    add_arguments(parser)
    args = parser.parse_args(argv)
    run(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
