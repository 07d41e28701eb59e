"""The failure-analysis tools run on a shipped checkpoint and refuse what they cannot do."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).parents[1]
POLICY = "policies/checkpoints/hrmr-navi-v8.pt"


def _tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "tools/obstacle_hits.py", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_obstacle_hits_prints_the_attention_on_obstacles():
    done = _tool(POLICY, "--robots", "3", "--episodes", "3", "--attention")
    assert done.returncode == 0, done.stderr
    assert "robot-obstacle hits in 3 episodes" in done.stdout
    rows = [line for line in done.stdout.splitlines() if "robot-steps (" in line]
    assert rows, done.stdout
    shares = 0.0
    for line in rows:  # a weight is in [0, 1]; the bands' shares add up to all the steps
        mean = float(line.split("mean ")[1].split(",")[0])
        assert 0.0 <= mean <= 1.0
        shares += float(line.split("(")[1].split("%")[0])
    assert abs(shares - 100.0) < 0.5


def test_obstacle_hits_attention_needs_a_checkpoint():
    done = _tool("orca", "--robots", "3", "--episodes", "1", "--attention")
    assert done.returncode == 2 and "need a checkpoint" in done.stderr
