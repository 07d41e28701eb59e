"""`hrmr bench train`: env steps/s of a full training iteration and one robot's decision latency.

Figures: steps/s of rollout + MEPPO update for R robots / M obstacles / B envs (default 5/5/24,
640 steps per env as in training), and the median latency in microseconds of one robot's
decentralised step (local encoding + K hops over its received messages + act).
"""

from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robots", type=int, default=5)
    parser.add_argument("--obstacles", type=int, default=5)
    parser.add_argument("--num-envs", type=int, default=24)
    parser.add_argument("--steps-per-update", type=int, default=640)
    parser.add_argument("--iterations", type=int, default=1, help="training iterations timed")
    parser.add_argument("--latency-repeats", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = cores)")


def decision_latency_us(model, obs, repeats: int) -> float:
    """Median wall time of robot 0's local encoding + hops + act (neighbour messages given)."""
    import numpy as np
    import torch

    from policies.model import TorchObs, act, communication_hop, local_encoding

    tobs = TorchObs.from_numpy(obs)
    n = obs.num_robots
    d = model.config.hidden
    msgs = tuple(torch.randn(max(n - 1, 0), d) for _ in range(3))
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            start = time.perf_counter()
            state = local_encoding(model, tobs.robot(0, 0))
            for _ in range(model.config.hops):
                state = communication_hop(model, state, msgs)
            act(model, state, deterministic=True)
            times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e6)


def run(args: argparse.Namespace) -> dict:
    import os

    import torch

    from hrmr_nodes.machine import machine_info, machine_line
    from policies.config import MEPPOConfig, ModelConfig, RunConfig
    from policies.trainer import Trainer
    from sim_node import ScenarioConfig

    threads = args.threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    scenario = ScenarioConfig.builtin("square_crossing").replace(
        num_robots=args.robots, num_obstacles=args.obstacles
    )
    run_cfg = RunConfig(
        num_envs=args.num_envs, steps_per_update=args.steps_per_update, seed=0, threads=threads
    )
    trainer = Trainer(scenario, ModelConfig(), MEPPOConfig(), run_cfg)
    trainer.train_update()  # warm-up (env construction, allocator)
    start = time.perf_counter()
    for _ in range(args.iterations):
        trainer.train_update()
    elapsed = time.perf_counter() - start
    steps = args.iterations * run_cfg.batch_steps
    env = trainer._env
    latency = decision_latency_us(trainer.model, env.reset(seed=1), args.latency_repeats)
    figures = {
        "benchmark": "train",
        "robots": args.robots,
        "obstacles": args.obstacles,
        "num_envs": args.num_envs,
        "steps_per_update": args.steps_per_update,
        "threads": threads,
        "iteration_s": elapsed / args.iterations,
        "env_steps_per_s": steps / elapsed,
        "robot_steps_per_s": steps * args.robots / elapsed,
        "decision_latency_us": latency,
        "hops": trainer.model_config.hops,
        "machine": machine_info(),
    }
    print(
        f"training iteration ({args.robots} robots, {args.obstacles} obstacles, "
        f"{args.num_envs} envs x {args.steps_per_update} steps, rollout + MEPPO update, "
        f"{threads} threads): {figures['iteration_s']:.2f} s, "
        f"{figures['env_steps_per_s']:.0f} env steps/s "
        f"({figures['robot_steps_per_s']:.0f} robot steps/s)"
    )
    print(
        f"one robot's decentralised step (local encoding + {trainer.model_config.hops} hops + "
        f"act): {latency:.0f} us median"
    )
    print(machine_line())
    return figures
