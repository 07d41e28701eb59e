"""One Adam step on the default model's parameters: the per-tensor loop (torch's default on
the CPU, what the trainer uses) against the fused kernel, one thread, in one process.

    .venv/bin/python tools/adam_step_bench.py [--steps 200]

A MEPPO update makes epochs x minibatches (16) of these steps; the figures say what the
fused kernel would save per update, and that both move the weights alike (largest
difference after all the steps, float32).  The trainer keeps the loop: with the fused kernel
a resumed run no longer continues bit for bit (`test_resume_continues_exactly` fails: equal
weights, moments and gradients, yet every weight tensor differs in its last bits after the
next update), for about 2% of a 5/5 update (docs/results.md, "Benchmarks").
"""

from __future__ import annotations

import argparse
import time

import torch

from hrmr_nodes.machine import machine_line
from policies.allocator import reuse_freed_blocks
from policies.config import ModelConfig
from policies.model import HRMRNavi


def time_steps(params: list[torch.Tensor], grads: list[torch.Tensor], fused: bool | None,
               steps: int) -> tuple[float, list[torch.Tensor]]:
    """Mean ms per step after 5 untimed ones, and the weights the steps end on."""
    weights = [torch.nn.Parameter(p.detach().clone()) for p in params]
    for w, g in zip(weights, grads, strict=True):
        w.grad = g
    optimizer = torch.optim.Adam(weights, lr=1e-3, fused=fused)
    for _ in range(5):
        optimizer.step()
    start = time.perf_counter()
    for _ in range(steps):
        optimizer.step()
    return (time.perf_counter() - start) / steps * 1e3, weights


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="timed steps per variant")
    args = parser.parse_args()
    torch.set_num_threads(1)
    reuse_freed_blocks()
    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig(intents=True, obstacle_closing=True))
    params = list(model.parameters())
    grads = [torch.randn_like(p) * 1e-2 for p in params]
    print(machine_line())
    print(f"torch {torch.__version__}, 1 thread; {sum(p.numel() for p in params):,} parameters "
          f"in {len(params)} tensors")
    loop_ms, loop_w = time_steps(params, grads, None, args.steps)
    fused_ms, fused_w = time_steps(params, grads, True, args.steps)
    diff = max((a - b).abs().max().item() for a, b in zip(loop_w, fused_w, strict=True))
    print(f"  per-tensor loop {loop_ms:.2f} ms/step, fused {fused_ms:.2f} ms/step "
          f"({loop_ms / fused_ms:.1f}x); 16 steps per update: {16 * (loop_ms - fused_ms):.0f} ms "
          f"saved; largest weight difference after {args.steps + 5} steps {diff:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
