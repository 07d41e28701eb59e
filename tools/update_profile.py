"""Where one MEPPO update epoch's time goes on this machine (issue 11's efficiency goal).

    .venv/bin/python tools/update_profile.py [--robots 12 --obstacles 10] [--profile [--shapes]]

Prints, with one torch thread and the trainer's allocator settings:
- fp32 `torch.mm` GFLOP/s at the update's shapes ((M x k)(k x n) for the hidden width, the
  thin input encoders and the 2-wide heads) between two 1024^3 products, the matmul peak
  that `hrmr bench train` measures;
- the best of `--repeats` update epochs on one rollout (8 envs x 120 steps by default,
  chunks of 480 env-steps), each from the same weights and Adam state;
- with `--profile`, torch.profiler's table of one more epoch, by self CPU time.

To time a change to the model against today's code, run this file from a `git worktree` of
each (it imports the repository it lies in) and alternate the two.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hrmr_nodes.machine import machine_info  # noqa: E402
from policies.allocator import reuse_freed_blocks  # noqa: E402
from policies.benchmark import matmul_gflops  # noqa: E402

SHAPES = [(128, 128), (256, 128), (10, 128), (128, 2)]
"""(k, n) of the update's products: hidden width, concatenated pairs, thin inputs, heads"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=12)
    parser.add_argument("--obstacles", type=int, default=10)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--chunk", type=int, default=480, help="env-steps per update chunk")
    parser.add_argument("--repeats", type=int, default=4, help="timed epochs (best reported)")
    parser.add_argument("--rows", type=int, nargs="+", default=[480, 4096, 16384],
                        help="M of the matmul shapes")
    parser.add_argument("--profile", action="store_true", help="also torch.profiler's table")
    parser.add_argument("--shapes", action="store_true",
                        help="with --profile: one row per operator and input shapes")
    args = parser.parse_args()
    torch.set_num_threads(1)
    reuse_freed_blocks()

    from policies.config import MEPPOConfig, ModelConfig, RunConfig
    from policies.meppo import update
    from policies.trainer import Trainer, collect_rollout
    from sim_node import ScenarioConfig

    info = machine_info()
    print(f"machine: {info['cpu']}, {info['cores']} cores; torch {torch.__version__}, 1 thread;"
          f" code: {Path(__file__).resolve().parents[1]}")
    print(f"matmul 1024^3: {matmul_gflops(1024, 1024, 1024, repeats=30):.1f} GFLOP/s")
    for m in args.rows:
        print(f"  M = {m:>6}: " + ", ".join(
            f"(M x {k})(x {n}) {matmul_gflops(m, k, n, repeats=30):.1f}" for k, n in SHAPES))
    # again: on a shared machine the peak moves within a run, and the shapes are read against
    # the peak on either side of them
    print(f"matmul 1024^3 again: {matmul_gflops(1024, 1024, 1024, repeats=30):.1f} GFLOP/s")

    name = "scalability" if args.robots > 5 else "square_crossing"
    scenario = ScenarioConfig.builtin(name).replace(num_robots=args.robots,
                                                    num_obstacles=args.obstacles)
    cfg = MEPPOConfig(epochs=1)
    trainer = Trainer(scenario, ModelConfig(), cfg,
                      RunConfig(num_envs=args.envs, steps_per_update=args.steps, seed=0,
                                threads=1))
    env = trainer._env_for(trainer.counts_at(0))
    data = collect_rollout(env, trainer.model, env.reset(seed=1), args.steps, trainer._max_turn,
                           trainer.generator, cfg.gamma)[0]
    weights = copy.deepcopy(trainer.model.state_dict())
    adam = copy.deepcopy(trainer.optimizer.state_dict())

    def epoch() -> float:
        trainer.model.load_state_dict(weights)
        trainer.optimizer.load_state_dict(copy.deepcopy(adam))
        start = time.perf_counter()
        update(trainer.model, trainer.optimizer, data, cfg, 0.01,
               torch.Generator().manual_seed(0), chunk=args.chunk)
        return time.perf_counter() - start

    epoch()  # warm-up
    best = min(epoch() for _ in range(args.repeats))
    print(f"update epoch at {args.robots}/{args.obstacles} ({args.envs} envs x {args.steps} "
          f"steps, chunks of {args.chunk}): best of {args.repeats} {best:.3f} s")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU], record_shapes=args.shapes) as prof:
            epoch()
        print(prof.key_averages(group_by_input_shape=args.shapes).table(
            sort_by="self_cpu_time_total", row_limit=30 if args.shapes else 15,
            max_name_column_width=32, max_shapes_column_width=60))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
