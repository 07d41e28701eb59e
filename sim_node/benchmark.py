"""`hrmr bench env`: batched env steps/s with random actions, side by side with VMAS.

For each batch size B: the RVO2 episode generation at reset (episodes/s, reported apart: the
obstacles' whole motion is computed there) and then `--steps` timed steps of random actions
(env steps/s = B * steps / s; finished envs stay in the batch, frozen, so every step does the
full batch's work).  VMAS's `navigation` scenario with the same number of agents is measured
the same way when `vmas` is installed (`pip install vmas`, the `bench` extra).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robots", type=int, default=5, help="robots (VMAS: agents)")
    parser.add_argument("--obstacles", type=int, default=5, help="moving obstacles")
    parser.add_argument("--envs", type=int, default=1024, help="largest batch size")
    parser.add_argument("--batch-sizes", default="1,24,256",
                        help="smaller batch sizes, comma separated (--envs is added)")
    parser.add_argument("--steps", type=int, default=100, help="timed steps per batch size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-vmas", action="store_true", help="skip the VMAS measurement")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads for VMAS (0: torch's default, the machine's cores)")


def _batch_sizes(args) -> list[int]:
    sizes = {int(x) for x in args.batch_sizes.split(",") if x.strip()}
    sizes.add(int(args.envs))
    return sorted(s for s in sizes if s >= 1)


def bench_hrmr(robots: int, obstacles: int, batch: int, steps: int, seed: int) -> dict:
    from sim_node.config import ScenarioConfig
    from sim_node.env import BatchedNavEnv

    cfg = ScenarioConfig.from_dict({"num_robots": robots, "num_obstacles": obstacles})
    env = BatchedNavEnv(cfg, batch, seed, auto_reset=False)
    start = time.perf_counter()
    env.reset(seed)
    gen_s = time.perf_counter() - start
    rng = np.random.default_rng(seed)
    actions = [env.random_actions(rng) for _ in range(steps)]
    env.step(*actions[0])  # warm-up
    start = time.perf_counter()
    for a in actions:
        env.step(*a)
    step_s = time.perf_counter() - start
    return {
        "env_steps_per_s": batch * steps / step_s,
        "step_ms": 1e3 * step_s / steps,
        "generation_episodes_per_s": batch / gen_s,
    }


def bench_vmas(robots: int, batch: int, steps: int, seed: int) -> dict:
    import torch
    import vmas

    env = vmas.make_env("navigation", num_envs=batch, device="cpu", continuous_actions=True,
                        seed=seed, n_agents=robots)
    env.reset()
    actions = [[env.get_random_action(agent) for agent in env.agents] for _ in range(steps)]
    with torch.no_grad():
        env.step(actions[0])
        start = time.perf_counter()
        for a in actions:
            env.step(a)
        step_s = time.perf_counter() - start
    return {"env_steps_per_s": batch * steps / step_s, "step_ms": 1e3 * step_s / steps}


def run(args: argparse.Namespace) -> dict:
    from hrmr_nodes.machine import machine_info, machine_line

    sizes = _batch_sizes(args)
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    vmas_missing = None
    if not args.no_vmas:
        try:
            import vmas  # noqa: F401
        except ImportError:
            vmas_missing = "vmas is not installed (pip install vmas: the `bench` extra)"
            print(f"VMAS: {vmas_missing}; measuring hrmr only")
    hrmr, vm, gen, rows = {}, {}, {}, []
    for b in sizes:
        h = bench_hrmr(args.robots, args.obstacles, b, args.steps, args.seed)
        hrmr[str(b)], gen[str(b)] = h["env_steps_per_s"], h["generation_episodes_per_s"]
        v = None
        if not args.no_vmas and vmas_missing is None:
            v = bench_vmas(args.robots, b, args.steps, args.seed)
            vm[str(b)] = v["env_steps_per_s"]
        else:
            vm[str(b)] = None
        rows.append((b, h, v))
    print(machine_line())
    print(f"robots {args.robots}, obstacles {args.obstacles}, {args.steps} random-action steps")
    print(f"{'envs':>6} {'hrmr steps/s':>14} {'hrmr ms/step':>13} {'gen ep/s':>9} "
          f"{'vmas steps/s':>14} {'ratio':>7}")
    for b, h, v in rows:
        vs = f"{v['env_steps_per_s']:14.0f}" if v else f"{'-':>14}"
        ratio = f"{h['env_steps_per_s'] / v['env_steps_per_s']:7.1f}" if v else f"{'-':>7}"
        print(f"{b:>6} {h['env_steps_per_s']:14.0f} {h['step_ms']:13.3f} "
              f"{h['generation_episodes_per_s']:9.1f} {vs} {ratio}")
    top = str(max(sizes))
    ratio = hrmr[top] / vm[top] if vm.get(top) else None
    try:
        import torch

        torch_threads = torch.get_num_threads()
    except ImportError:
        torch_threads = None
    return {
        "robots": args.robots,
        "obstacles": args.obstacles,
        "steps": args.steps,
        "batch_sizes": sizes,
        "hrmr_env_steps_per_s": hrmr,
        "hrmr_generation_episodes_per_s": gen,
        "vmas_env_steps_per_s": vm,
        f"ratio_at_{top}_envs": ratio,
        "ratio_at_max_envs": ratio,
        "vmas_scenario": "navigation (no obstacles)",
        "vmas_missing": vmas_missing,
        "torch_threads": torch_threads,
        "machine": machine_info(),
    }
