"""`hrmr bench train`: where a training iteration's time goes, at several team sizes.

For each robots/obstacles size (default 5/5 on `square_crossing`, 12/10 and 20/10 on
`scalability`, the sizes of Tables II and VI), one MEPPO iteration of B envs x T steps is
timed in its two halves:
- the rollout (batched env steps with sampled actions) and the update (MEPPO epochs over the
  rollout), as env-steps/s and robot-steps/s, and overall;
- FLOPs of one robot's decision (local encoding + K hops over its neighbours' messages + act,
  counted by `torch.utils.flop_counter`), and the update's FLOPs (counted on a second,
  untimed update of the same rollout) divided by its time: the update's achieved GFLOP/s;
- beside them, the GFLOP/s of a plain fp32 matmul on this machine with the same threads,
  measured in the same run: the peak the update is compared with (issue 11).
Each size's iteration runs `--repeats` times, the sizes taking turns, and the best of each is
reported with the median beside it: with one timing per size, sizes one after the other, two
runs of one configuration gave 20/10 : 5/5 ratios 0.08 apart.
Also the median latency of one robot's decision at the first size, and the update at the
training's own size (5/5, 24 envs x 640 steps) on the old path (one forward/backward per
minibatch) beside today's chunked one, from the same weights: at that size the old path's
activations were fresh mmaps and page faults took a quarter of the update.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

DEFAULT_SIZES = ["5/5", "12/10", "20/10"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", nargs="+", default=DEFAULT_SIZES, metavar="N/M",
                        help="robots/obstacles per size (default: 5/5 12/10 20/10; 5 robots "
                             "or fewer on square_crossing, more on scalability)")
    parser.add_argument("--num-envs", type=int, default=24, help="envs B (24, as training)")
    parser.add_argument("--steps-per-update", type=int, default=64,
                        help="steps T per env and iteration (64; training uses 640: the rates "
                             "are per step, a longer rollout only takes longer)")
    parser.add_argument("--max-observed", type=int, default=8, metavar="K",
                        help="model option: encode at most K robots and K obstacles (8, the "
                             "model's default; 0: all in range, the old path)")
    parser.add_argument("--max-targets", type=int, default=0, metavar="K",
                        help="model option: encode at most K target rows (0: every target, "
                             "the model's default)")
    parser.add_argument("--repeats", type=int, default=3, metavar="R",
                        help="timed iterations per size, the sizes taking turns; the best of "
                             "each is reported, the median beside it (3: with one timing per "
                             "size, two runs gave 20/10 : 5/5 ratios 0.08 apart)")
    parser.add_argument("--latency-repeats", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (1, as training; 0: every core)")
    parser.add_argument("--update-chunk", type=int, default=480, metavar="ENV_STEPS",
                        help="env-steps per forward/backward pass of the update, >= 1 (as "
                             "`hrmr train --update-chunk`; the old path is a whole minibatch)")
    parser.add_argument("--compare-training", action="store_true",
                        help="also time `hrmr train` itself at 5/5 (24 envs x 640 steps, two "
                             "updates each, the second counts): the old path (one process, "
                             "whole minibatches) beside today's (chunks, one worker per core); "
                             "about 5 minutes, with the cores otherwise idle")
    parser.add_argument("--baseline-checkout", type=Path, default=None, metavar="DIR",
                        help="with --compare-training: also time `hrmr train` from the code in "
                             "DIR (e.g. `git worktree add DIR c5228ed`, main on the day issue 11 "
                             "was filed: k = all, one process, whole minibatches, obstacles "
                             "stepped to the limit at reset), run with the same settings, and "
                             "give today's speed-up over it")
    parser.add_argument("--compare-allocator", action="store_true",
                        help="also time one update epoch at 20/10 with glibc's default mmap "
                             "threshold beside policies.allocator's (fresh processes; a few "
                             "minutes)")
    parser.add_argument("--compare-steps", type=int, default=640, metavar="T",
                        help="steps per env of the old-vs-chunked update comparison at 5/5 "
                             "(640, as training; 0 = skip it)")


def _parse_size(text: str) -> tuple[int, int]:
    try:
        robots, obstacles = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--sizes: {text!r} is not ROBOTS/OBSTACLES, e.g. 12/10") from None
    if robots < 1 or obstacles < 0:
        raise ValueError(f"--sizes: {text!r} needs >= 1 robot and >= 0 obstacles")
    return robots, obstacles


def matmul_gflops(m: int, k: int, n: int, repeats: int = 20) -> float:
    """Best-of GFLOP/s of an fp32 (m x k)(k x n) product with the current torch threads."""
    import torch

    a, b = torch.randn(m, k), torch.randn(k, n)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - start)
    return 2 * m * k * n / best / 1e9


def matmul_peak_gflops(threads: int, size: int = 1024, repeats: int = 20) -> float:
    """Best-of GFLOP/s of an fp32 size x size matmul with `threads` torch threads."""
    import torch

    torch.set_num_threads(threads)
    return matmul_gflops(size, size, size, repeats)


def _decision(model, tobs, n: int):
    """One robot's decentralised step; its neighbours' messages given."""
    import torch

    from policies.model import act, communication_hop, local_encoding

    d = model.config.hidden
    msgs = tuple(torch.randn(max(n - 1, 0), d) for _ in range(3))
    state = local_encoding(model, tobs.robot(0, 0))
    for _ in range(model.config.hops):
        state = communication_hop(model, state, msgs)
    return act(model, state, deterministic=True)


def decision_flops(model, obs) -> int:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from policies.model import TorchObs

    tobs = TorchObs.from_numpy(obs)
    with torch.no_grad():
        # once uncounted: the D x D products the weights give (RelationalGCN.relation_weight)
        # are computed once per policy, not per decision
        _decision(model, tobs, obs.num_robots)
        with FlopCounterMode(display=False) as counter:
            _decision(model, tobs, obs.num_robots)
    return int(counter.get_total_flops())


def decision_latency_us(model, obs, repeats: int) -> float:
    """Median wall time of robot 0's local encoding + hops + act (neighbour messages given)."""
    import numpy as np
    import torch

    from policies.model import TorchObs

    tobs = TorchObs.from_numpy(obs)
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            start = time.perf_counter()
            _decision(model, tobs, obs.num_robots)
            times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e6)


def _in_range(data, k: int) -> dict:
    """Over the rollout's active robot-steps: robots and obstacles within detection range
    (mean, p99) and the share of decisions that k leaves something out of (what k = 8, the
    model's default, was chosen by)."""
    import numpy as np

    active = data.obs.active.numpy()
    robots = data.obs.robots_mask.numpy().sum(-1)[active]
    obstacles = data.obs.obstacles_mask.numpy().sum(-1)[active]
    cut = float(np.mean((robots > k) | (obstacles > k))) if k and robots.size else 0.0
    return {"robots_in_range_mean": float(robots.mean()) if robots.size else 0.0,
            "robots_in_range_p99": float(np.percentile(robots, 99)) if robots.size else 0.0,
            "obstacles_in_range_mean": float(obstacles.mean()) if obstacles.size else 0.0,
            "obstacles_in_range_p99": (float(np.percentile(obstacles, 99))
                                       if obstacles.size else 0.0),
            "share_cut_at_k": cut}


class _Size:
    """One size's trainer and env, warmed up, and the timings of its repeats."""

    def __init__(self, robots: int, obstacles: int, args: argparse.Namespace):
        from policies.config import MEPPOConfig, ModelConfig, RunConfig
        from policies.trainer import Trainer
        from sim_node import ScenarioConfig

        self.robots, self.obstacles = robots, obstacles
        self.scenario = "square_crossing" if robots <= 5 else "scalability"
        scenario = ScenarioConfig.builtin(self.scenario).replace(
            num_robots=robots, num_obstacles=obstacles)
        self.run_cfg = RunConfig(num_envs=args.num_envs, steps_per_update=args.steps_per_update,
                                 seed=0, threads=args.threads, update_chunk=args.update_chunk)
        model_cfg = ModelConfig(max_observed=args.max_observed, max_targets=args.max_targets)
        self.trainer = Trainer(scenario, model_cfg, MEPPOConfig(), self.run_cfg)
        self.env = self.trainer._env_for(self.trainer.counts_at(0))
        self.rollout_s: list[float] = []
        self.update_s: list[float] = []
        self.data = None
        self.trainer.apply_update(self._rollout(), self.run_cfg.batch_steps)  # warm-up

    def _rollout(self):
        from policies.trainer import collect_rollout

        t = self.trainer
        obs = self.env.reset(seed=1 + t.update_index)
        return collect_rollout(self.env, t.model, obs, self.run_cfg.steps_per_update,
                               t._max_turn, t.generator, t.meppo_config.gamma)[0]

    def time_iteration(self) -> None:
        """One more training iteration, its rollout and update timed apart."""
        start = time.perf_counter()
        self.data = self._rollout()
        self.rollout_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        self.trainer.apply_update(self.data, self.run_cfg.batch_steps)
        self.update_s.append(time.perf_counter() - start)

    def figures(self, args: argparse.Namespace) -> dict:
        """Best-of-repeats rates (whatever else runs on the machine only slows a run down), the
        medians beside them, and FLOPs counted on an untimed update of the last rollout."""
        import numpy as np
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as counter:
            self.trainer.apply_update(self.data, self.run_cfg.batch_steps)
        update_flops = int(counter.get_total_flops())
        steps = self.run_cfg.batch_steps
        rollout_s, update_s = min(self.rollout_s), min(self.update_s)
        median_total = float(np.median(np.add(self.rollout_s, self.update_s)))
        obs = self.env.reset(seed=1)
        return {
            "robots": self.robots, "obstacles": self.obstacles, "scenario": self.scenario,
            "env_steps": steps, "repeats": len(self.update_s),
            "rollout_s": rollout_s, "update_s": update_s,
            "rollout_s_each": self.rollout_s, "update_s_each": self.update_s,
            "rollout_env_steps_per_s": steps / rollout_s,
            "update_env_steps_per_s": steps / update_s,
            "env_steps_per_s": steps / (rollout_s + update_s),
            "robot_steps_per_s": steps * self.robots / (rollout_s + update_s),
            "robot_steps_per_s_median": steps * self.robots / median_total,
            "decision_flops": decision_flops(self.trainer.model, obs),
            "update_flops": update_flops,
            "update_gflops_per_s": update_flops / update_s / 1e9,
            "update_gflops_per_s_median": update_flops / float(np.median(self.update_s)) / 1e9,
            **_in_range(self.data, args.max_observed),
            "_model": self.trainer.model, "_obs": obs,
        }


def measure_sizes(sizes: list[tuple[int, int]], args: argparse.Namespace,
                  peaks: list[float]) -> list[dict]:
    """Every size's iteration `--repeats` times, the sizes taking turns, with a short matmul
    peak before each (appended to `peaks`).  Why turns and best-of: a slow spell of the
    machine then slows every size's median alike instead of one size's only timing, and the
    best of each is the code's own speed."""
    runs = [_Size(robots, obstacles, args) for robots, obstacles in sizes]
    for _ in range(args.repeats):
        for run in runs:
            peaks.append(matmul_peak_gflops(args.threads, repeats=5))
            run.time_iteration()
    return [run.figures(args) for run in runs]


def _fresh_process_updates(robots: int, obstacles: int, steps: int, args: argparse.Namespace,
                           variants: dict[str, tuple[int, dict]]) -> dict:
    """One update epoch of one rollout at this size, per variant (its chunk, its extra
    environment variables) in a fresh process as a training run is (the allocator's state
    depends on what the process did before), from the same weights, Adam state and generator;
    the variants alternate twice.  Per variant the best wall time with its system time and
    page faults, and the parameters it ends with."""
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import torch

    from policies.config import MEPPOConfig, ModelConfig, RunConfig, to_dict
    from policies.trainer import Trainer, collect_rollout
    from sim_node import ScenarioConfig

    name = "square_crossing" if robots <= 5 else "scalability"
    scenario = ScenarioConfig.builtin(name).replace(num_robots=robots, num_obstacles=obstacles)
    run_cfg = RunConfig(num_envs=args.num_envs, steps_per_update=steps, seed=0,
                        threads=args.threads)
    model_cfg = ModelConfig(max_observed=args.max_observed, max_targets=args.max_targets)
    trainer = Trainer(scenario, model_cfg, MEPPOConfig(epochs=1), run_cfg)
    env = trainer._env_for(trainer.counts_at(0))
    start = time.perf_counter()
    data = collect_rollout(env, trainer.model, env.reset(seed=1), steps, trainer._max_turn,
                           trainer.generator, trainer.meppo_config.gamma)[0]
    rollout_s = time.perf_counter() - start
    fields = {k: v for k, v in data.__dict__.items() if k != "obs" and v is not None}
    runs: dict[str, list] = {v: [] for v in variants}
    params = {}
    with tempfile.TemporaryDirectory() as tmp:
        job = Path(tmp) / "job.pt"
        torch.save({"model_config": to_dict(model_cfg), "weights": trainer.model.state_dict(),
                    "adam": trainer.optimizer.state_dict(), "obs": data.obs.__dict__,
                    "rollout": fields, "threads": args.threads}, job)
        for _ in range(2):
            for k, (variant, (chunk, extra_env)) in enumerate(variants.items()):
                out = Path(tmp) / f"params_{k}.pt"
                done = subprocess.run(
                    [sys.executable, "-m", "policies.benchmark", "--update-worker", str(job),
                     str(chunk), str(out)], capture_output=True, text=True, timeout=3600,
                    env={**os.environ, **extra_env})
                if done.returncode != 0:
                    raise RuntimeError(f"update worker ({variant}) failed:\n"
                                       f"{done.stderr[-2000:]}")
                runs[variant].append(tuple(float(x) for x in done.stdout.split()[-3:]))
                params[variant] = torch.load(out, weights_only=True)
    result = {"robots": robots, "obstacles": obstacles, "num_envs": args.num_envs,
              "steps_per_update": steps, "rollout_s": rollout_s,
              "env_steps": run_cfg.batch_steps, "params": params}
    for variant, timed in runs.items():
        wall, sys_s, faults = min(timed)
        result[variant] = {"chunk": variants[variant][0], "epoch_s": wall, "sys_s": sys_s,
                           "page_faults": int(faults)}
    return result


def chunk_comparison(args: argparse.Namespace) -> dict:
    """One update epoch at 5/5 and training size, whole minibatches (the old path) against
    chunks of `--update-chunk` (`_fresh_process_updates`); the largest parameter difference
    between the two results; and the iteration's overall rate (this rollout + every epoch) on
    each path."""
    from policies.config import MEPPOConfig

    epochs = MEPPOConfig().epochs
    result = _fresh_process_updates(5, 5, args.compare_steps, args, {
        "old_path": (0, {}), "chunked": (args.update_chunk, {})})
    params = result.pop("params")
    result["epochs"] = epochs
    result["max_param_diff"] = float((params["old_path"] - params["chunked"]).abs().max())
    for path in ("old_path", "chunked"):
        result[path]["env_steps_per_s"] = result["env_steps"] / (
            result["rollout_s"] + epochs * result[path]["epoch_s"])
    return result


def allocator_comparison(args: argparse.Namespace) -> dict:
    """One update epoch at 20/10 (the bench's envs x steps, chunks of `--update-chunk`) with
    glibc's default mmap threshold against `policies.allocator`'s, each in fresh processes:
    the robot-steps/s of the epoch, its system time and page faults; the parameters must come
    out the same (the allocator changes where memory lives, not what is computed)."""
    from policies.allocator import OPT_OUT

    result = _fresh_process_updates(20, 10, args.steps_per_update, args, {
        "glibc_default": (args.update_chunk, {OPT_OUT: "1"}),
        "reuse_freed_blocks": (args.update_chunk, {})})
    params = result.pop("params")
    result["max_param_diff"] = float(
        (params["glibc_default"] - params["reuse_freed_blocks"]).abs().max())
    for variant in ("glibc_default", "reuse_freed_blocks"):
        result[variant]["robot_steps_per_s"] = (
            result["env_steps"] * result["robots"] / result[variant]["epoch_s"])
    return result


def _epoch_figures(p: dict) -> str:
    """An update epoch's system time and page faults, for a printed line."""
    return f"system {p['sys_s']:.2f} s, {p['page_faults']:,} page faults"


def _print_allocator_comparison(c: dict) -> None:
    variants = [f"{name} {c[key]['robot_steps_per_s']:.0f} robot-steps/s "
                f"({c[key]['epoch_s']:.2f} s, {_epoch_figures(c[key])})" for name, key in (
                    ("glibc's mmap threshold", "glibc_default"),
                    ("freed blocks kept (policies.allocator)", "reuse_freed_blocks"))]
    speedup = c["glibc_default"]["epoch_s"] / c["reuse_freed_blocks"]["epoch_s"]
    print(f"update at 20/10 ({c['num_envs']} envs x {c['steps_per_update']} steps, chunks of "
          f"{c['glibc_default']['chunk']}, one epoch, fresh processes, best of 2): "
          f"{'; '.join(variants)}: {speedup:.2f}x; parameters differ by at most "
          f"{c['max_param_diff']:.1e}", flush=True)


def _update_worker(job_path: str, chunk: int, out_path: str) -> None:
    """A fresh process: the saved update, twice from the same state (the second is what a
    training run's later iterations see); prints wall s, system s and page faults of the
    second and saves the parameters it ends with."""
    import resource

    import torch

    from policies.allocator import reuse_freed_blocks
    from policies.config import MEPPOConfig, model_config_of
    from policies.meppo import Rollout, update
    from policies.model import HRMRNavi, TorchObs

    reuse_freed_blocks()  # as the Trainer does, unless the variant opted out
    job = torch.load(job_path, weights_only=True)
    torch.set_num_threads(int(job["threads"]))
    model = HRMRNavi(model_config_of(job["model_config"]))
    optimizer = torch.optim.Adam(model.parameters())
    rollout = Rollout(obs=TorchObs(**job["obs"]), **job["rollout"])
    cfg = MEPPOConfig(epochs=1)
    for _ in range(2):
        model.load_state_dict(job["weights"])
        optimizer.load_state_dict(job["adam"])
        before = resource.getrusage(resource.RUSAGE_SELF)
        start = time.perf_counter()
        update(model, optimizer, rollout, cfg, 0.01, torch.Generator().manual_seed(0),
               chunk=chunk)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_SELF)
    torch.save(torch.cat([p.detach().flatten() for p in model.parameters()]), out_path)
    print(wall, after.ru_stime - before.ru_stime, after.ru_minflt - before.ru_minflt)


def _checkout_label(path: Path) -> str:
    """`path` and the commit it holds (for the printed row), or just the path."""
    import subprocess

    done = subprocess.run(["git", "-C", str(path), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True)
    return f"{path} at {done.stdout.strip()}" if done.returncode == 0 else str(path)


def training_comparison(args: argparse.Namespace) -> dict:
    """`hrmr train` at 5/5 for two updates, old path then today's, each in its own process
    tree: env-steps/s of each one's second update (its CSV), and their ratio.  With
    `--baseline-checkout`, the old code itself runs first, from that directory."""
    import csv
    import os
    import subprocess
    import sys
    import tempfile

    workers = max(1, os.cpu_count() or 1)
    here = Path(__file__).resolve().parent.parent
    paths = {}
    baseline = None
    if args.baseline_checkout is not None:
        root = args.baseline_checkout.resolve()
        baseline = f"the code in {_checkout_label(root)} (1 process)"
        paths[baseline] = (root, [])
    paths["old path (1 process, whole minibatches)"] = (here, ["--update-chunk", "0"])
    paths[f"chunks of {args.update_chunk}, {workers} workers"] = (
        here, ["--update-chunk", str(args.update_chunk), "--workers", str(workers)])
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (root, flags) in paths.items():
            out = Path(tmp) / f"{len(rates)}.pt"
            env = {**os.environ, "PYTHONPATH": str(root)}
            done = subprocess.run(
                [sys.executable, "-m", "hrmr_nodes.cli", "train", "--robots", "5",
                 "--obstacles", "5", "--intents", "--total-steps", str(2 * 24 * 640),
                 "--threads", str(args.threads), "--no-progress", "--out", str(out), *flags],
                capture_output=True, text=True, timeout=3600, cwd=root, env=env)
            if done.returncode != 0:
                raise RuntimeError(f"hrmr train ({name}) failed:\n{done.stderr[-2000:]}")
            with open(out.with_suffix(".csv")) as f:
                rates[name] = float(list(csv.DictReader(f))[-1]["steps_per_s"])
    *_, (new, new_rate) = rates.items()
    reference = baseline or next(iter(rates))
    print("hrmr train at 5/5 (24 envs x 640 steps, second update), env-steps/s: " + "; ".join(
        f"{name} {rate:.0f}" for name, rate in rates.items())
        + f": {new_rate / rates[reference]:.2f}x over {reference.split(' (')[0]} "
        "(issue 11's goal: >= 2x)", flush=True)
    return {"env_steps_per_s": rates, "speedup": new_rate / rates[reference],
            "speedup_over": reference, "workers": workers}


def _print_chunk_comparison(c: dict) -> None:
    old, new = c["old_path"], c["chunked"]

    def path(p):
        return f"{p['epoch_s']:.2f} s ({_epoch_figures(p)})"

    print(f"update at training size (5/5, {c['num_envs']} envs x {c['steps_per_update']} "
          f"steps, one epoch, fresh processes, best of 2): whole minibatches (old path) "
          f"{path(old)}; chunks of {new['chunk']} {path(new)}: "
          f"{old['epoch_s'] / new['epoch_s']:.2f}x; parameters afterwards differ by at most "
          f"{c['max_param_diff']:.1e}")
    gain = new["env_steps_per_s"] / old["env_steps_per_s"]
    print(f"one training iteration at that size (rollout {c['rollout_s']:.1f} s + "
          f"{c['epochs']} epochs): {old['env_steps_per_s']:.0f} env-steps/s old path, "
          f"{new['env_steps_per_s']:.0f} chunked: {gain:.2f}x (issue 11's goal: >= 2x)",
          flush=True)


def run(args: argparse.Namespace) -> dict:
    import torch

    from hrmr_nodes.machine import machine_info, machine_line, torch_threads

    args.threads = torch_threads(args.threads)
    if args.num_envs < 1 or args.steps_per_update < 1 or args.repeats < 1:
        raise ValueError("--num-envs, --steps-per-update and --repeats must be >= 1")
    if args.update_chunk < 1 or args.compare_steps < 0:
        raise ValueError("--update-chunk must be >= 1 and --compare-steps >= 0")
    if args.baseline_checkout is not None and not args.compare_training:
        raise ValueError("--baseline-checkout times `hrmr train`: give --compare-training too")
    if args.baseline_checkout is not None and not (
            args.baseline_checkout / "hrmr_nodes" / "cli.py").is_file():
        raise ValueError(f"--baseline-checkout {args.baseline_checkout}: no hrmr_nodes/cli.py "
                         "there (a checkout of this repository, e.g. `git worktree add`)")
    sizes = [_parse_size(text) for text in args.sizes]
    torch.set_num_threads(args.threads)
    print(machine_line())
    peak_before = matmul_peak_gflops(args.threads)
    print(f"matmul peak (fp32 1024 x 1024, {args.threads} thread(s)): {peak_before:.1f} "
          f"GFLOP/s; measured again before each timed iteration and at the end, the highest "
          f"is the peak; each size's iteration {args.repeats} times, the sizes taking turns",
          flush=True)
    peaks = [peak_before]
    rows = measure_sizes(sizes, args, peaks)
    peaks.append(matmul_peak_gflops(args.threads))
    peak = max(peaks)
    print(f"{'robots/obst':>11} {'rollout':>9} {'update':>9} {'overall':>9} {'robot':>9} "
          f"{'MFLOP per':>10} {'update':>8} {'of peak':>8}  (best of {args.repeats}; "
          f"median in brackets)")
    print(f"{'':>11} {'env st/s':>9} {'env st/s':>9} {'env st/s':>9} {'steps/s':>9} "
          f"{'decision':>10} {'GFLOP/s':>8} {'':>8}")
    for row in rows:
        row["update_share_of_peak"] = row["update_gflops_per_s"] / peak
        print(f"{row['robots']:>6}/{row['obstacles']:<4} {row['rollout_env_steps_per_s']:>9.0f} "
              f"{row['update_env_steps_per_s']:>9.0f} {row['env_steps_per_s']:>9.0f} "
              f"{row['robot_steps_per_s']:>9.0f} {row['decision_flops'] / 1e6:>10.2f} "
              f"{row['update_gflops_per_s']:>8.1f} {100 * row['update_share_of_peak']:>7.0f}%  "
              f"(robot-steps/s {row['robot_steps_per_s_median']:.0f}, update "
              f"{row['update_gflops_per_s_median']:.1f} GFLOP/s; update s "
              + "/".join(f"{t:.1f}" for t in row["update_s_each"])
              + f") in range: robots mean {row['robots_in_range_mean']:.2f} p99 "
              f"{row['robots_in_range_p99']:.0f}, obstacles mean "
              f"{row['obstacles_in_range_mean']:.2f} p99 "
              f"{row['obstacles_in_range_p99']:.0f}; decisions cut at k = "
              f"{args.max_observed or 'all'}: {100 * row['share_cut_at_k']:.1f}%", flush=True)
    shared = ("; the machine was shared: compare this run's sizes with each other only"
              if min(peaks) < 0.85 * peak else "")
    print(f"matmul peak over the run: {min(peaks):.1f}-{peak:.1f} GFLOP/s ({len(peaks)} "
          f"measurements{shared}); update share of the peak ({peak:.1f}): " + ", ".join(
              f"{r['robots']}/{r['obstacles']} {100 * r['update_share_of_peak']:.0f}%"
              for r in rows))
    first = rows[0]
    latency = decision_latency_us(first.pop("_model"), first.pop("_obs"), args.latency_repeats)
    for row in rows[1:]:
        row.pop("_model"), row.pop("_obs")
    print(f"one robot's decentralised step at {first['robots']}/{first['obstacles']} (local "
          f"encoding + hops + act): {latency:.0f} us median")
    by_size = {(r["robots"], r["obstacles"]): r for r in rows}
    if (5, 5) in by_size and (20, 10) in by_size:
        big, small = by_size[(20, 10)], by_size[(5, 5)]
        ratio = big["robot_steps_per_s"] / small["robot_steps_per_s"]
        median_ratio = big["robot_steps_per_s_median"] / small["robot_steps_per_s_median"]
        print(f"robot-steps/s at 20/10 over 5/5: {ratio:.2f} best of {args.repeats}, "
              f"{median_ratio:.2f} of the medians (issue 11's goal: >= 0.7)")
    print(f"update efficiency goal (issue 11): >= 50% of the matmul peak; "
          f"{args.num_envs} envs x {args.steps_per_update} steps per iteration")
    comparison = chunk_comparison(args) if args.compare_steps else None
    if comparison:
        _print_chunk_comparison(comparison)
    allocator = allocator_comparison(args) if args.compare_allocator else None
    if allocator:
        _print_allocator_comparison(allocator)
    training = training_comparison(args) if args.compare_training else None
    return {"benchmark": "train", "chunk_comparison": comparison, "training": training,
            "allocator_comparison": allocator,
            "update_chunk": args.update_chunk, "threads": args.threads, "num_envs": args.num_envs,
            "steps_per_update": args.steps_per_update, "max_observed": args.max_observed,
            "max_targets": args.max_targets,
            "matmul_peak_gflops": peak, "matmul_peaks_gflops": peaks, "repeats": args.repeats,
            "decision_latency_us": latency, "sizes": rows,
            "machine": machine_info()}


if __name__ == "__main__":
    import sys

    if len(sys.argv) == 5 and sys.argv[1] == "--update-worker":
        _update_worker(sys.argv[2], int(sys.argv[3]), sys.argv[4])
    else:
        raise SystemExit("usage: hrmr bench train (this module's main is its update worker)")
