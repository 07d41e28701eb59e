"""`hrmr bench train` (issue 11): per size, rollout and update rates, FLOPs, matmul peak."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow(minutes=2)
def test_bench_train_reports_each_size(tmp_path: Path) -> None:
    out = tmp_path / "train.json"
    done = subprocess.run(
        [sys.executable, "-m", "hrmr_nodes.cli", "bench", "train", "--sizes", "2/1", "6/3",
         "--num-envs", "2", "--steps-per-update", "4", "--latency-repeats", "5", "--repeats", "2",
         "--compare-steps", "8", "--update-chunk", "1", "--max-observed", "0",
         "--compare-allocator",
         "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    figures = json.loads(out.read_text())
    assert figures["matmul_peak_gflops"] > 1.0
    small, large = figures["sizes"]
    assert (small["robots"], large["robots"], large["scenario"]) == (2, 6, "scalability")
    for row in (small, large):
        assert row["env_steps"] == 2 * 4
        assert row["robot_steps_per_s"] == pytest.approx(row["env_steps_per_s"] * row["robots"])
        assert row["env_steps_per_s"] < min(row["rollout_env_steps_per_s"],
                                            row["update_env_steps_per_s"])
        assert row["update_flops"] > 0 and row["update_gflops_per_s"] > 0
        assert 0.0 <= row["obstacles_in_range_mean"] <= row["obstacles"]
        # each size timed twice, sizes taking turns; the best is reported, the median beside it
        assert len(row["update_s_each"]) == len(row["rollout_s_each"]) == 2
        assert row["update_s"] == min(row["update_s_each"])
        assert row["robot_steps_per_s"] >= row["robot_steps_per_s_median"] > 0
    # a peak at the start, before each of the 2 x 2 timed iterations, and at the end
    assert len(figures["matmul_peaks_gflops"]) == 6
    assert figures["matmul_peak_gflops"] == max(figures["matmul_peaks_gflops"])
    # everything in range is encoded: a robot's decision costs more in a bigger team
    assert large["decision_flops"] > small["decision_flops"] > 0
    assert "matmul peak" in done.stdout and "MFLOP per" in done.stdout
    # the old path and the chunked update run side by side and end with the same weights
    comparison = figures["chunk_comparison"]
    assert comparison["old_path"]["chunk"] == 0 and comparison["chunked"]["chunk"] == 1
    assert comparison["max_param_diff"] < 1e-5
    assert comparison["old_path"]["epoch_s"] > 0 and comparison["chunked"]["epoch_s"] > 0
    assert "whole minibatches (old path)" in done.stdout
    # the allocator changes where the update's memory lives, not what it computes
    allocator = figures["allocator_comparison"]
    assert allocator["robots"] == 20 and allocator["max_param_diff"] < 1e-6
    assert allocator["glibc_default"]["robot_steps_per_s"] > 0
    assert "freed blocks kept" in done.stdout

    bad = subprocess.run([sys.executable, "-m", "hrmr_nodes.cli", "bench", "train", "--sizes",
                          "5x5"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--sizes: '5x5' is not ROBOTS/OBSTACLES" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "hrmr_nodes.cli", "bench", "train", "--repeats",
                          "0"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--repeats" in bad.stderr and "must be >= 1" in bad.stderr


@pytest.mark.parametrize("flags, message", [
    (["--baseline-checkout", "."], "give --compare-training too"),
    (["--compare-training", "--baseline-checkout", "/nonexistent"],
     "--baseline-checkout /nonexistent: no hrmr_nodes/cli.py there"),
])
def test_bench_train_baseline_checkout_is_checked_first(flags, message) -> None:
    done = subprocess.run([sys.executable, "-m", "hrmr_nodes.cli", "bench", "train", *flags],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and message in done.stderr and "matmul" not in done.stdout


_REFAULTS = """
import resource
import torch
from policies.allocator import reuse_freed_blocks
applied = reuse_freed_blocks()
first = torch.empty(16 << 20)  # 64 MiB
first.fill_(1.0)
del first
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
second = torch.empty(8 << 20)  # 32 MiB
second.fill_(1.0)
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_freed_large_blocks_are_reused_without_page_faults() -> None:
    """A 32 MiB tensor after a freed 64 MiB one reuses its pages (a block of the same size
    need not fit again: torch asks for 64-byte alignment, and glibc wants room to align in);
    with glibc's defaults (the opt-out) it is a fresh mmap that faults in every page (8,192
    of 4 KiB)."""
    import os

    def refaults(extra_env: dict) -> tuple[str, int]:
        done = subprocess.run([sys.executable, "-c", _REFAULTS], capture_output=True, text=True,
                              timeout=120, env={**os.environ, **extra_env})
        assert done.returncode == 0, done.stderr
        applied, faults = done.stdout.split()
        return applied, int(faults)

    applied, faults = refaults({})
    assert applied == "True" and faults < 500
    applied, faults = refaults({"HRMR_GLIBC_MALLOC": "1"})
    assert applied == "False" and faults > 6000
