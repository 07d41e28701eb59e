"""Why `policies.model.ThinInputLinear` exists: nn.Linear against it, forward + backward.

    .venv/bin/python tools/linear_grad_bench.py [--rows 153600 30720 7680]

For each row count and input width (128 outputs, one torch thread, the trainer's allocator
settings) the best of 5 forward + backward passes of nn.Linear, whose weight gradient
autograd takes as grad^T @ x, and of ThinInputLinear, which makes it take x^T @ grad.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hrmr_nodes.machine import machine_info  # noqa: E402
from policies.allocator import reuse_freed_blocks  # noqa: E402
from policies.model import ThinInputLinear  # noqa: E402


def best_ms(layer: torch.nn.Linear, x: torch.Tensor, grad: torch.Tensor, repeats: int = 5
            ) -> float:
    best = float("inf")
    for _ in range(repeats + 1):  # the first is a warm-up
        layer.zero_grad()
        start = time.perf_counter()
        layer(x).backward(grad)
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, nargs="+", default=[153600, 30720, 7680])
    parser.add_argument("--inputs", type=int, nargs="+", default=[4, 6, 7, 11, 16, 32, 128])
    args = parser.parse_args()
    torch.set_num_threads(1)
    reuse_freed_blocks()
    info = machine_info()
    print(f"machine: {info['cpu']}, {info['cores']} cores; torch {torch.__version__}, 1 thread")
    print(f"{'rows':>7} {'inputs':>6} {'nn.Linear ms':>13} {'ThinInputLinear ms':>19} {'x':>5}")
    for rows in args.rows:
        for n_in in args.inputs:
            torch.manual_seed(0)
            plain = torch.nn.Linear(n_in, 128)
            thin = ThinInputLinear(n_in, 128)
            x, grad = torch.randn(rows, n_in), torch.randn(rows, 128)
            a, b = best_ms(plain, x, grad), best_ms(thin, x, grad)
            print(f"{rows:>7} {n_in:>6} {a:>13.1f} {b:>19.1f} {a / b:>5.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
