"""`hrmr bench msgs` really exchanges messages between two processes and reports figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def test_bench_msgs_reports_figures(tmp_path: Path, ros_domain: int) -> None:
    out = tmp_path / "bench.json"
    done = subprocess.run(
        [sys.executable, "-m", "hrmr_nodes.cli", "bench", "msgs", "--pings", "50",
         "--stream", "200", "--domain-id", str(ros_domain), "--json", str(out)],
        capture_output=True, text=True, timeout=90,
    )
    assert done.returncode == 0, done.stderr
    figures = json.loads(out.read_text())
    assert figures["round_trips"] + figures["round_trips_lost"] == 50
    assert figures["round_trips"] >= 45
    assert 0 < figures["rtt_p50_us"] <= figures["rtt_p99_us"]
    assert figures["messages_per_s"] > 0
    assert figures["machine"]["cores"] >= 1
    assert "round trip: p50" in done.stdout and "machine:" in done.stdout
