"""`hrmr bench ros` (issue 13): signed and insecure side by side, CPU by node."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_bench_ros_compares_auth_and_splits_cpu_by_node(tmp_path: Path, ros_domain: int) -> None:
    out = tmp_path / "ros.json"
    done = subprocess.run(
        [sys.executable, "-m", "hrmr_nodes.cli", "bench", "ros", "--robots", "2", "--processes",
         "--steps", "40", "--auth", "both", "--timeout", "120", "--json", str(out)],
        capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    figures = json.loads(out.read_text())
    runs = figures["runs"]
    assert sorted(r["auth"] for r in runs) == ["insecure", "signed"]
    for r in runs:
        assert r["steps"] >= 40 and r["steps_per_s"] > 0
        by_node = r["cpu_ms_per_step_by_role"]
        # every node process is found and charged: the simulator, the robots, the launcher
        assert {"simulator", "robots", "launcher"} <= set(by_node), by_node
        # (a short window can hold no CPU tick of one node: 10 ms ticks, 0.2 s samples)
        assert sum(by_node.values()) > 0
        assert sum(by_node.values()) == pytest.approx(r["cpu_ms_per_step"], rel=0.25, abs=5.0)
    signed = next(r for r in runs if r["auth"] == "signed")
    assert signed["auth_ms_per_step"] > 0
    assert "authentication cost, 2 robots processes" in done.stdout
    assert "CPU ms/step by node: " in done.stdout
